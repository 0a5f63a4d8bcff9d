"""Readers of the simulator's on-disk format and the geometry built on its ground truth."""
