"""Every raster output is a valid Cloud-Optimized GeoTIFF by a peer's validator (rio-cogeo's
``cog_validate``), overviews included: masks (rasterize), probabilities in both dtypes and cost
(classify), cost (costmap)."""
import numpy as np
import rasterio
from rio_cogeo.cogeo import cog_validate

from classify_helpers import smooth_image, write_calibrated_model, write_image
from conftest import NB1, NB_CLASSES, NB_LABELS


def assert_cog(path, *, overviews: bool):
    valid, errors, warnings = cog_validate(str(path), strict=True)
    assert valid and not errors and not warnings, (path, errors, warnings)
    with rasterio.open(path) as ds:
        assert ds.block_shapes[0] != (1, ds.width)  # tiled, not stripped
        assert bool(ds.overviews(1)) == overviews


def test_masks_are_a_valid_cog_with_overviews(tmp_path, run_cli):
    out = tmp_path / "masks.tif"
    code, _, err = run_cli("rasterize", NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", NB_CLASSES,
                           "-o", out)
    assert code == 0, err
    assert_cog(out, overviews=True)
    with rasterio.open(out) as ds:  # the overview of 0/1 masks holds only 0/1/255 (nearest, no blending)
        ov = ds.read(1, out_shape=(ds.height // 2, ds.width // 2))
    assert set(np.unique(ov)) <= {0, 1, 255}


def test_probabilities_and_cost_are_valid_cogs(tmp_path, run_cli):
    # uint8 probabilities here; the float32 cost rasters cover the float writer
    model = write_calibrated_model(tmp_path / "m.lrnav")
    image = write_image(tmp_path / "img.tif", smooth_image(300, 280))
    probs, cost, cost2 = tmp_path / "p.tif", tmp_path / "c.tif", tmp_path / "c2.tif"
    code, _, err = run_cli("classify", model, image, "-o", probs, "--cost", cost, "--dtype", "uint8")
    assert code == 0, err
    for path in (probs, cost):
        assert_cog(path, overviews=True)
    code, _, err = run_cli("costmap", probs, "-o", cost2)
    assert code == 0, err
    assert_cog(cost2, overviews=True)


def test_batch_tiles_are_valid_cogs(tmp_path, run_cli):
    from geonav_cli.main import COMMANDS
    if "batch" not in COMMANDS:
        import pytest
        pytest.skip("this build has no 'lrnav-geo batch' command (issue 10)")
    model = write_calibrated_model(tmp_path / "m.lrnav")
    data = smooth_image(300, 560)
    tiles = [write_image(tmp_path / f"t{i}.tif", np.ascontiguousarray(data[:, :, i * 280:(i + 1) * 280]))
             for i in range(2)]
    # the second tile's origin: 280 px to the east (0.8 m pixels)
    with rasterio.open(tiles[1], "r+") as ds:
        t = ds.transform
        ds.transform = t * t.translation(280, 0)
    code, _, err = run_cli("batch", model, *tiles, "-o", tmp_path / "out", "--workers", "1", "--no-quicklook")
    assert code == 0, err
    written = sorted((tmp_path / "out" / "tiles").glob("*.tif"))
    assert len(written) == 4, written  # probs and cost per tile
    for path in written:
        assert_cog(path, overviews=True)
