"""Stage 3: the U-K law (slow + fast), its pseudo-inverse, and the stateful controller's estimator."""
