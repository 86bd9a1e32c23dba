"""geonav.io.quicklook: stretch, colour map, previews and PNG overlays."""
import numpy as np
import pytest
from PIL import Image

from conftest import MA_IMAGE
from geonav.errors import InputError
from geonav.io.quicklook import class_colors, colorize, read_preview, save_quicklook, stretch_to_uint8
from geonav.io.rasters import open_raster


def test_stretch_maps_percentiles_to_0_and_255_and_ignores_invalid():
    data = np.linspace(0, 1000, 100, dtype=np.float32).reshape(1, 10, 10)
    data[0, 0, 0] = np.nan
    valid = np.ones((10, 10), bool)
    valid[9, 9] = False
    out = stretch_to_uint8(data, valid, percentiles=(0, 100))
    assert out.dtype == np.uint8 and out.shape == (1, 10, 10)
    assert out[0, 0, 0] == 0 and out[0, 9, 9] == 0     # NaN and invalid
    assert out[0, 9, 8] == 255 and out[0, 0, 1] == 0    # max of the valid pixels, min of the valid pixels
    assert (np.diff(out[0, 1]) >= 0).all()
    assert stretch_to_uint8(np.full((4, 4), 7.0)).shape == (4, 4)  # flat 2-D raster: no division by zero


def test_colorize_ends_of_the_map_and_invalid_grey():
    v = np.array([[0.0, 1.0], [np.nan, 0.5]])
    rgb = colorize(v, vmin=0, vmax=1)
    assert rgb.shape == (3, 2, 2) and rgb.dtype == np.uint8
    assert tuple(rgb[:, 0, 0]) == (68, 1, 84) and tuple(rgb[:, 0, 1]) == (253, 231, 37)  # viridis ends
    assert tuple(rgb[:, 1, 0]) == (128, 128, 128)
    with pytest.raises(InputError, match="colour map"):
        colorize(v, cmap="jet")


def test_class_colors_are_distinct_and_named():
    cols = class_colors(["forest", "water", "road", "building", "x", "y"])
    assert cols[0] == (34, 139, 34) and cols[1] == (30, 110, 255)
    assert len(set(cols)) == 6


def test_save_quicklook_blends_overlays_and_writes_png(tmp_path):
    rgb = np.zeros((3, 20, 30), np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[5:10, 18:23] = True
    p = tmp_path / "q.png"
    save_quicklook(p, rgb, [(mask, (200, 0, 0), 0.5)], points=[(15, 25)], legend=[("a", (200, 0, 0))],
                   lines=[(np.array([0, 19]), np.array([29, 29]), (0, 0, 255), 1)])
    img = np.asarray(Image.open(p))
    assert img.shape == (20, 30, 3)
    assert tuple(img[7, 20]) == (100, 0, 0) and tuple(img[12, 2]) == (0, 0, 0)
    assert tuple(img[8, 8]) == (200, 0, 0)  # legend swatch
    assert img[15, 25, 0] == 255 and img[15, 25, 1] == 255  # yellow waypoint
    assert img[10, 29, 2] == 255                           # blue line along the last column
    save_quicklook(p, rgb, title="title")
    assert np.asarray(Image.open(p)).shape == (38, 30, 3)
    with pytest.raises(InputError):
        save_quicklook(p, rgb, [(np.zeros((5, 5), bool), (1, 2, 3), 1.0)])
    with pytest.raises(InputError):
        save_quicklook(p, rgb.astype(np.float32))


def test_read_preview_decimates_to_the_requested_size():
    with open_raster(MA_IMAGE) as src:
        rgb, valid, step = read_preview(src, max_side_px=300)
        full, _ = src.read()
    assert step == 4 and rgb.shape == (3, 226, 296) and valid.shape == (226, 296)
    np.testing.assert_array_equal(rgb, full[:, ::4, ::4])
