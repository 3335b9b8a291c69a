"""Stage 7: gain design: sweeps and Monte-Carlo over the loop engine, and the tuner."""
