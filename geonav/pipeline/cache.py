"""The block cache of the classification engine: keys here, entries on disk in :mod:`geonav.io.blockcache`.

A key is a SHA-256 over the model fingerprint, the fingerprint of the block's input pixels and
validity mask (read fresh on every run, so an edited image never reuses stale blocks), the output
window, the mode, the compute tile size and the CNN's precision. classify, batch runs and routing with a model share it.
"""
from __future__ import annotations

import hashlib
import json

from geonav.grid import Window
from geonav.io.blockcache import DEFAULT_CACHE_LIMIT_BYTES, BlockCache, CacheStats

__all__ = ["BlockCache", "CacheStats", "block_key", "DEFAULT_CACHE_LIMIT_BYTES"]


def block_key(*, model_fp: str, input_fp: str, window: Window, mode: str, tile_px: int,
              precision: str = "fp32") -> str:
    """The cache key of one block (hex SHA-256). ``precision`` is what ran (``"fp32"`` or ``"bf16"``).

    ``v`` 2: compute tiles run on single-threaded kernels (:func:`geonav.ml.device.tile_pool`); blocks
    cached by earlier versions (whose fast-mode bytes depended on the thread count) are not reused."""
    doc = {"v": 2, "model": model_fp, "input": input_fp, "mode": mode, "tile_px": int(tile_px),
           "window": [window.row_off, window.col_off, window.height, window.width]}
    if precision != "fp32":
        doc["precision"] = precision
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
