"""Review: QGIS-readiness of the outputs, read back the way gdalinfo / GDAL's COG validator would see them.

The cost and probability GeoTIFFs are checked at the byte level (the rules of GDAL's
``validate_cloud_optimized_geotiff.py``): the ghost header, every IFD before any image data, overview
data before full-resolution data (smallest first), tiled IFDs, and tiles in row-major order.
"""
import json
import struct

import numpy as np
import pytest
import rasterio

from classify_helpers import make_bundle, smooth_image, write_image
from conftest import MA_IMAGE, MA_LABELS
from geonav.core.calibration import Calibration
from geonav.ml.bundle import save_model

TAGS = {256: "width", 257: "height", 254: "subfile", 322: "tile_w", 323: "tile_h", 324: "offsets", 325: "counts",
        273: "strip_offsets"}
TYPES = {1: ("B", 1), 3: ("H", 2), 4: ("I", 4), 16: ("Q", 8), 2: ("c", 1), 5: ("II", 8), 7: ("B", 1),
         11: ("f", 4), 12: ("d", 8), 17: ("q", 8), 13: ("I", 4), 18: ("Q", 8)}


def read_ifds(path):
    """Parse the TIFF/BigTIFF IFD chain: list of dicts (offset of the IFD, and the tags in TAGS)."""
    with open(path, "rb") as f:
        buf = f.read()
    bo = "<" if buf[:2] == b"II" else ">"
    magic = struct.unpack(bo + "H", buf[2:4])[0]
    big = magic == 43
    first = struct.unpack(bo + "Q", buf[8:16])[0] if big else struct.unpack(bo + "I", buf[4:8])[0]
    header_end = 16 if big else 8
    ifds, off = [], first
    while off:
        n = struct.unpack(bo + ("Q" if big else "H"), buf[off:off + (8 if big else 2)])[0]
        p = off + (8 if big else 2)
        entry = 20 if big else 12
        tags = {"ifd_offset": off}
        for i in range(n):
            e = buf[p + i * entry:p + (i + 1) * entry]
            tag, typ = struct.unpack(bo + "HH", e[:4])
            cnt = struct.unpack(bo + ("Q" if big else "I"), e[4:12] if big else e[4:8])[0]
            if tag not in TAGS:
                continue
            fmt, size = TYPES[typ]
            inline = 8 if big else 4
            raw = e[12:] if big else e[8:]
            if cnt * size > inline:
                at = struct.unpack(bo + ("Q" if big else "I"), raw)[0]
                raw = buf[at:at + cnt * size]
            vals = struct.unpack(bo + fmt * cnt, raw[:cnt * size])
            tags[TAGS[tag]] = vals if tag in (324, 325, 273) else vals[0]
        ifds.append(tags)
        p += n * entry
        off = struct.unpack(bo + ("Q" if big else "I"), buf[p:p + (8 if big else 4)])[0]
    return buf, header_end, ifds


def assert_valid_cog(path):
    buf, header_end, ifds = read_ifds(path)
    assert buf[header_end:header_end + 30].startswith(b"GDAL_STRUCTURAL_METADATA_SIZE="), "no COG ghost header"
    assert b"LAYOUT=IFDS_BEFORE_DATA" in buf[header_end:header_end + 300]
    main, overviews = ifds[0], [d for d in ifds[1:] if d.get("subfile", 0) & 1]
    assert main["width"] > 512 or main["height"] > 512 or overviews
    if max(main["width"], main["height"]) > 512:
        assert overviews, "no overview IFD"
    for d in ifds:
        assert "tile_w" in d and "offsets" in d, "a strip-organised IFD"
        data = [o for o, c in zip(d["offsets"], d["counts"]) if c > 0]
        assert data == sorted(data), "tiles not in order"
    first_data = min(min(o for o, c in zip(d["offsets"], d["counts"]) if c) for d in ifds)
    assert max(d["ifd_offset"] for d in ifds) < first_data, "an IFD after image data"
    # overview data before full-resolution data, the smallest overview first
    starts = [min(o for o, c in zip(d["offsets"], d["counts"]) if c) for d in [main] + overviews]
    assert starts == sorted(starts, reverse=True), starts
    sizes = [(d["width"], d["height"]) for d in [main] + overviews]
    assert sizes == sorted(sizes, reverse=True)


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    from geonav_cli.main import cli
    d = tmp_path_factory.mktemp("out")
    bundle = make_bundle(0)
    bundle.calibration = Calibration(grid=np.linspace(-1.7159, 1.7159, 9),
                                     table=np.tile(np.linspace(0.02, 0.98, 9), (4, 1)),
                                     prior=np.full(4, 0.25), method="bayes", n_samples=100)
    save_model(d / "m.lrnav", bundle)
    img = write_image(d / "img.tif", smooth_image(700, 600, seed=1))
    for args in (["classify", d / "m.lrnav", img, "-o", d / "p.tif", "--cost", d / "c.tif", "--device", "cpu",
                  "--block", "256"],
                 ["rasterize", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building",
                  "-o", d / "masks.tif"]):
        try:
            cli([str(a) for a in args])
        except SystemExit as exc:
            assert not exc.code, args
    with rasterio.open(d / "c.tif") as ds:
        start, goal = ds.xy(100, 100), ds.xy(600, 500)
    try:
        cli(["route", str(d / "c.tif"), "--waypoints-crs", "EPSG:32633", "--start", "%f,%f" % start,
             "--goal", "%f,%f" % goal, "-o", str(d / "r.geojson")])
    except SystemExit as exc:
        assert not exc.code
    return d


@pytest.mark.parametrize("name", ["p.tif", "c.tif"])
def test_probability_and_cost_rasters_are_valid_cogs(outputs, name):
    assert_valid_cog(outputs / name)
    with rasterio.open(outputs / name) as ds:
        assert ds.crs.to_epsg() == 32633 and ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert np.isnan(ds.nodata) and all(ds.descriptions) and ds.profile["tiled"]
        assert ds.overviews(1) and ds.compression is not None
        # the overviews hold data (not empty IFDs): an overview mean matches the full-resolution mean
        full = ds.read(1, masked=True)
        ovr = ds.read(1, masked=True, out_shape=(ds.height // ds.overviews(1)[0], ds.width // ds.overviews(1)[0]))
        assert abs(float(ovr.mean()) - float(full.mean())) < 0.05 * abs(float(full.mean())) + 1e-3


def test_masks_have_grid_names_nodata_and_tiles(outputs):
    with rasterio.open(outputs / "masks.tif") as ds, rasterio.open(MA_IMAGE) as img:
        assert ds.crs == img.crs and ds.transform == img.transform and ds.shape == img.shape
        assert ds.descriptions == ("building", "labelled") and ds.nodata == 255 and ds.profile["tiled"]
        assert ds.compression is not None
        # overviews for QGIS, built by nearest neighbour so a coarse view still holds only 0/1/255
        # (a COG: the resampling is recorded in the default metadata domain, which the COG driver keeps)
        assert ds.overviews(1) and ds.tags()["OVERVIEW_RESAMPLING"] == "nearest"
        f = ds.overviews(1)[-1]
        assert set(np.unique(ds.read(out_shape=(ds.count, ds.height // f, ds.width // f)))) <= {0, 1, 255}


def test_route_geojson_is_plain_rfc7946_lon_lat(outputs):
    doc = json.loads((outputs / "r.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and "crs" not in doc
    from pyproj import Transformer
    with rasterio.open(outputs / "c.tif") as ds:
        to_ll = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True)
        b = ds.bounds
        lon0, lat0 = to_ll.transform(b.left, b.bottom)
        lon1, lat1 = to_ll.transform(b.right, b.top)
    for feat in doc["features"]:
        assert feat["geometry"]["type"] == "LineString" and "crs" not in feat
        xy = np.array(feat["geometry"]["coordinates"])
        assert xy.shape[1] == 2
        # UTM 33N near 6000 km north: lon ~ 15 E, lat ~ 54 N, so a swapped order would fail here
        assert (xy[:, 0] >= min(lon0, lon1) - 1e-4).all() and (xy[:, 0] <= max(lon0, lon1) + 1e-4).all()
        assert (xy[:, 1] >= min(lat0, lat1) - 1e-4).all() and (xy[:, 1] <= max(lat0, lat1) + 1e-4).all()
        for key in ("length_m", "cost", "time_s", "energy_kj"):
            assert key in feat["properties"]
