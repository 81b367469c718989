"""Training data: the clip format on disk, windowed datasets, the fixture generator."""
