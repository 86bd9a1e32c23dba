"""GDAL block cache sizing (geonav.io.gdalenv)."""
import rasterio

from geonav.io.gdalenv import DEFAULT_GDAL_CACHE_MB, MIN_GDAL_CACHE_MB, block_row_cache_mb, bounded_gdal_cache


def _mb(width, tile_rows=256):
    return block_row_cache_mb(in_width=width, in_rows=540, in_tile_rows=tile_rows, in_bytes_px=3,
                              out_width=width // 4, out_rows=128, out_bytes_px=16)


def test_the_block_loop_cache_follows_the_image_width_within_its_bounds():
    # two rows of 256-px input tiles across a 10 000 px RGB image are 15.4 MB: with the blocks in flight
    # and a 25 % margin, 24 MB (the size measured to decode each tile once)
    assert _mb(10_000) == 24
    assert _mb(1_250) == MIN_GDAL_CACHE_MB                  # small images: the floor
    assert _mb(200_000) == DEFAULT_GDAL_CACHE_MB            # very wide ones: the cap
    assert _mb(10_000, tile_rows=512) > _mb(10_000)         # taller input tiles need more
    widths = [1_000, 5_000, 10_000, 20_000, 40_000, 80_000]
    assert [_mb(w) for w in widths] == sorted(_mb(w) for w in widths)


def test_bounded_gdal_cache_sets_gdals_cache_while_it_runs():
    with bounded_gdal_cache(24):
        assert rasterio.env.getenv()["GDAL_CACHEMAX"] == 24 * 1024 * 1024
