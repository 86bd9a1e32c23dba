"""The statistics sample behind the value-range check and per-image normalisation (``io.rasters.sample_pixels``).

Large tiled rasters without overviews are sampled by whole storage blocks spread over the image instead
of a decimated read that decodes every block; the oracle is the same statistic over every pixel.
"""
import numpy as np
import pytest
import rasterio
from affine import Affine

from geonav.core.radiometry import value_range
from geonav.io.rasters import open_raster, sample_band_stats, sample_pixels, sample_value_range


def _write(path, data, *, nodata=None, block=256, overviews=False):
    c, h, w = data.shape
    with rasterio.open(path, "w", driver="GTiff", height=h, width=w, count=c, dtype=data.dtype.name,
                       crs="EPSG:32633", transform=Affine(1, 0, 500000, 0, -1, 6000000), tiled=True,
                       blockxsize=block, blockysize=block, compress="deflate", nodata=nodata) as ds:
        ds.write(data)
        if overviews:
            ds.build_overviews([2, 4, 8])


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    """3 x 2600 x 2900 uint16 (11-bit-like values with a gradient), nodata 0 in a corner band: 120 blocks."""
    rng = np.random.default_rng(3)
    h, w = 2600, 2900
    yy, xx = np.mgrid[0:h, 0:w]
    base = (300 + 1500 * (xx / w) + 200 * np.sin(yy / 97.0)).astype(np.float64)
    data = np.stack([base + rng.normal(0, 60, (h, w)) + 40 * b for b in range(3)])
    data = np.clip(data, 1, 4095).astype(np.uint16)
    data[:, :400, :700] = 0
    path = tmp_path_factory.mktemp("sample") / "big.tif"
    _write(path, data, nodata=0)
    return path, data


def test_a_large_raster_is_sampled_by_spread_blocks_and_matches_the_full_statistics(big):
    path, data = big
    with open_raster(path) as src:
        px, valid = sample_pixels(src)
        rng_sample = sample_value_range(src)
        mean, std = sample_band_stats(src)
    assert px.shape[1] == 1 and px.shape[2] <= 1.2 * 1024 ** 2  # the block sample, side by side
    truth_valid = (data != 0).any(axis=0)
    truth = value_range(data, truth_valid)
    span = truth[:, 1] - truth[:, 0]
    assert np.all(np.abs(rng_sample - truth) <= 0.03 * span[:, None])
    v = data[:, truth_valid].astype(np.float64)
    np.testing.assert_allclose(mean, v.mean(axis=1), rtol=0.03)
    np.testing.assert_allclose(std, v.std(axis=1), rtol=0.05)
    assert not px[:, 0][:, ~valid[0]].any()  # nodata pixels are exactly the zeros, never counted as valid
    assert valid.mean() == pytest.approx(truth_valid.mean(), abs=0.05)


def test_small_or_overviewed_rasters_keep_the_decimated_whole_view(tmp_path, big):
    _, data = big
    small = data[:, :1024, :1024]
    _write(tmp_path / "small.tif", small, nodata=0)
    with open_raster(tmp_path / "small.tif") as src:
        px, valid = sample_pixels(src)
    assert px.shape == small.shape and np.array_equal(px, small) and np.array_equal(valid, (small != 0).any(axis=0))
    _write(tmp_path / "ovr.tif", data, nodata=0, overviews=True)
    with open_raster(tmp_path / "ovr.tif") as src:
        px, _ = sample_pixels(src)
    assert px.shape[1:] == (2600 // 3, 2900 // 3)  # read through the overviews: a map, not a block sample


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int16", "float32"])
def test_value_range_equals_float64_percentiles(dtype):
    """The percentiles of integer bands, taken without a float64 copy, equal numpy's float64 ones exactly
    (int16 spans beyond its range when differenced: -32768..32767 is in the data)."""
    from geonav.core.radiometry import PERCENTILES, value_range
    rng = np.random.default_rng(3)
    if dtype == "float32":
        px = rng.normal(0.2, 0.1, (3, 301, 257)).astype(np.float32)
    else:
        info = np.iinfo(dtype)
        px = rng.integers(info.min, info.max, (3, 301, 257), endpoint=True).astype(dtype)
    valid = rng.random((301, 257)) > 0.3
    got = value_range(px, valid)
    want = np.array([np.percentile(px[b][valid].astype(np.float64), PERCENTILES) for b in range(3)])
    assert np.array_equal(got, want)
