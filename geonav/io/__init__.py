"""File I/O: the only layer that opens files (rasters, vectors, model and dataset files)."""
