"""changedet model toolkit: simulator reader, models, training and ONNX export.

Everything here exists to produce the ONNX files under ``models/`` with the contracts of DESIGN §3; the
Rust service never imports it.
"""
