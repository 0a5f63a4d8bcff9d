"""Models with the input/output contracts of DESIGN §3: RGB float32 in [0,1], NCHW, normalised inside."""
