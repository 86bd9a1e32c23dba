"""Pure computation: arrays and a :class:`~geonav.grid.RasterGrid` in, arrays and dataclasses out.

Never opens a file, never imports torch, dask or click.
"""
