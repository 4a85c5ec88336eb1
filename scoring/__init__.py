"""Pure functions of Takes: steps, alignment, time warping and the paper's measures (no I/O)."""
