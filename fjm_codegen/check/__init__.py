"""Stage 5: the independent NumPy reference and the verification of generated C against it."""
