"""Data: cameras, files, sequences, tracks, evaluation (NumPy and OpenCV, no JAX)."""
