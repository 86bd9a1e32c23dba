"""Batch plans that scale to 10^5 tiles, checked by what they do rather than how long they take.

* headers read fast equal what rasterio reads of each file (GeoTIFF, VRT tile, VRT mosaic, no CRS, damaged);
* the tiles under a window (:class:`TileIndex`) are those a scan of every tile finds (random irregular
  tilings), and keying every tile of a large plan costs a bounded number of window tests per tile (the
  planner is no longer quadratic);
* a grid of one-source VRT tiles is one group and gives the bytes GeoTIFF tiles give;
* a rerun opens no unchanged input and fingerprints none, redoing only a changed tile and the neighbours
  whose halo it is under (against a brute-force halo test);
* the manifest is appended to, never rewritten; a line cut short by a kill is cut off;
* outputs copied without their modification times are checked by SHA-256 (a changed byte is redone);
* tiles.gpkg: one footprint per tile (its bounds, as rasterio reads them) with status, seconds, error;
  mixed CRSs in EPSG:4326 with ``src_srs``;
* ``--overview-cog``: a valid COG of the mosaic at 1/f, listed as the VRTs' overview, equal to the mean of
  the full-resolution pixels under each coarse pixel;
* bad input: an output folder that is a file, a list naming a missing file (one line, exit 1, nothing written).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.windows import Window as RioWindow

from classify_helpers import write_calibrated_model
from conftest import MA_IMAGE, NB1
from test_batch import PROFILE, cut_tiles, read_bits, tile_hashes

from geonav.core.blocks import ModeGeometry
from geonav.grid import Window
from geonav.pipeline.batch import run_batch


def _grid_tiles(folder: Path, rows: int, cols: int, *, as_vrt: bool = False) -> tuple[str, list[str]]:
    """A 3-band crop of the real tile cut into ``rows x cols`` tiles: GeoTIFFs, or one-source VRTs of windows
    of the merged GeoTIFF. Returns (merged, tiles)."""
    folder.mkdir(parents=True, exist_ok=True)
    with rasterio.open(MA_IMAGE) as src:
        win = RioWindow(100, 100, 480, 420)
        data, t, prof = src.read(window=win), src.window_transform(win), src.profile
    prof.update(height=data.shape[1], width=data.shape[2], transform=t, tiled=False, nodata=255)
    for k in ("blockxsize", "blockysize", "compress"):
        prof.pop(k, None)
    merged = folder / "merged.tif"
    with rasterio.open(merged, "w", **prof) as dst:
        dst.write(data)
    h, w = data.shape[1:]
    out = []
    for i in range(rows):
        for j in range(cols):
            r0, r1, c0, c1 = i * h // rows, (i + 1) * h // rows, j * w // cols, (j + 1) * w // cols
            tw = RioWindow(c0, r0, c1 - c0, r1 - r0)
            if as_vrt:
                p = folder / f"t{i}{j}.vrt"
                with rasterio.open(merged) as src:
                    crs = src.crs.to_wkt()
                tt = rasterio.windows.transform(tw, t)
                bands = "".join(
                    f'<VRTRasterBand dataType="Byte" band="{b}"><NoDataValue>255</NoDataValue><SimpleSource>'
                    f'<SourceFilename relativeToVRT="1">merged.tif</SourceFilename><SourceBand>{b}</SourceBand>'
                    f'<SrcRect xOff="{c0}" yOff="{r0}" xSize="{c1 - c0}" ySize="{r1 - r0}"/>'
                    f'<DstRect xOff="0" yOff="0" xSize="{c1 - c0}" ySize="{r1 - r0}"/></SimpleSource></VRTRasterBand>'
                    for b in (1, 2, 3))
                from xml.sax.saxutils import escape
                p.write_text(f'<VRTDataset rasterXSize="{c1 - c0}" rasterYSize="{r1 - r0}"><SRS>{escape(crs)}</SRS>'
                             f"<GeoTransform>{tt.c!r}, {tt.a!r}, 0.0, {tt.f!r}, 0.0, {tt.e!r}</GeoTransform>"
                             f"{bands}</VRTDataset>")
            else:
                p = folder / f"t{i}{j}.tif"
                with rasterio.open(p, "w", **dict(prof, height=r1 - r0, width=c1 - c0,
                                                  transform=rasterio.windows.transform(tw, t))) as dst:
                    dst.write(data[:, r0:r1, c0:c1])
            out.append(str(p))
    return str(merged), out


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return str(write_calibrated_model(tmp_path_factory.mktemp("scale") / "model.lrnav"))


# --- headers and the tile index ----------------------------------------------------------------------
def test_fast_headers_are_what_rasterio_reads(tmp_path, make_geotiff):
    from geonav.io.headers import HeaderError, read_headers
    merged, tiles = _grid_tiles(tmp_path / "g", 1, 2)
    _, vrts = _grid_tiles(tmp_path / "v", 1, 2, as_vrt=True)
    nocrs = str(make_geotiff(np.full((3, 40, 40), 7, np.uint8), crs=None, name="nocrs.tif"))
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"II*\x00" + os.urandom(500))
    from geonav.io.vrt import VrtSource, write_vrt
    from geonav.io.rasters import open_raster
    with open_raster(merged) as src:
        grid = src.grid
    mosaic = write_vrt(tmp_path / "m.vrt", grid, [VrtSource(tiles[0], Window(0, 0, 420, 240)),
                                                  VrtSource(tiles[1], Window(0, 240, 420, 240))], count=3,
                       dtype="uint8", nodata=255)
    paths = [tiles[0], vrts[0], mosaic, nocrs, str(bad)]
    heads = read_headers(paths, threads=2)
    for p, h in zip(paths[:4], heads[:4]):
        with rasterio.open(p) as ds:
            t = ds.transform
            assert (h.height, h.width, h.count, h.dtype) == (ds.height, ds.width, ds.count, ds.dtypes[0])
            assert h.transform == (t.a, t.b, t.c, t.d, t.e, t.f)
            assert h.crs_wkt == (ds.crs.to_wkt() if ds.crs else None)
            assert h.nodata == ds.nodata and h.stat == (os.stat(p).st_size, os.stat(p).st_mtime_ns)
    assert (heads[0].vrt_sources, heads[1].vrt_sources, heads[2].vrt_sources) == (0, 1, 2)
    assert heads[1].source_files == (str(tmp_path / "v" / "merged.tif"),) and heads[2].is_mosaic
    assert isinstance(heads[4], HeaderError) and "bad.tif" in heads[4].message


def _gdal_header(path):
    """A file's header as GDAL gives it (rasterio), the oracle of the XML reader."""
    with rasterio.open(path) as ds:
        t = ds.transform
        return dict(shape=(ds.height, ds.width), transform=(t.a, t.b, t.c, t.d, t.e, t.f), crs=ds.crs.to_wkt(),
                    count=ds.count, dtype=ds.dtypes[0], nodata=repr(ds.nodatavals[0]),
                    band_nodata=len({repr(v) for v in ds.nodatavals}),
                    ci=tuple(c.name.capitalize() for c in ds.colorinterp),
                    files=tuple(os.path.abspath(f) for f in ds.files[1:]))


def test_vrt_headers_read_from_their_xml_are_the_headers_gdal_reads(tmp_path, monkeypatch):
    """The VRT tiles' headers come from their XML (no GDAL open, past the first of each SRS): for VRTs of
    many kinds (ours with a mask band, colour names, per-band nodata, NaN, absolute, relative and
    missing sources, ``../`` names) they are what GDAL reads; a sidecar .aux.xml goes through GDAL."""
    import geonav.io.headers as hd
    from xml.sax.saxutils import escape
    from geonav.io.rasters import open_raster
    from geonav.io.vrt import VrtSource, write_vrt
    merged, tiles = _grid_tiles(tmp_path / "g", 1, 2)
    with open_raster(merged) as src:
        grid = src.grid
    with rasterio.open(merged) as ds:
        wkt = ds.crs.to_wkt()
    sub = tmp_path / "sub"
    sub.mkdir()
    paths = [write_vrt(tmp_path / "ours_mask.vrt", grid, [VrtSource(tiles[0], Window(0, 0, 420, 240))], count=3,
                       dtype="uint8", mask_from_sources=True, color_interp=["Red", "Green", "Blue"]),
             write_vrt(tmp_path / "ours_nan.vrt", grid, [VrtSource("g/t00.tif", Window(0, 0, 420, 240), relative=True)],
                       count=3, dtype="float32", nodata=float("nan"), band_names=["a", "b", "c"])]

    def tile(name, body_per_band, *, count=3, dtype="Byte", gt=None, srs=escape(wkt), folder=tmp_path):
        gt = gt or "236000.5, 1.0, 0.0, 900000.25, 0.0, -1.0"
        bands = "".join(f'<VRTRasterBand dataType="{dtype}" band="{b}">{body_per_band(b)}</VRTRasterBand>'
                        for b in range(1, count + 1))
        p = folder / name
        p.write_text(f'<VRTDataset rasterXSize="64" rasterYSize="48"><SRS>{srs}</SRS>'
                     f"<GeoTransform>{gt}</GeoTransform>{bands}</VRTDataset>\n")
        return str(p)

    def src(fname, rel, b):
        return (f'<SimpleSource><SourceFilename relativeToVRT="{rel}">{fname}</SourceFilename><SourceBand>{b}'
                f'</SourceBand><SrcRect xOff="0" yOff="0" xSize="64" ySize="48"/><DstRect xOff="0" yOff="0" '
                f'xSize="64" ySize="48"/></SimpleSource>')
    paths += [
        tile("rel.vrt", lambda b: "<NoDataValue>255</NoDataValue>" + src("g/merged.tif", 1, b)),
        tile("rel2.vrt", lambda b: "<NoDataValue>255</NoDataValue>" + src("g/merged.tif", 1, b)),
        tile("abs.vrt", lambda b: src(tiles[1], 0, b) + "<ColorInterp>gray</ColorInterp>", count=1),
        tile("missing.vrt", lambda b: f"<NoDataValue>{b}</NoDataValue>" + src("nothere.tif", 1, b)),
        tile("up.vrt", lambda b: src("../g/t01.tif", 1, b) + src("../g/t00.tif", 1, b), folder=sub),
        tile("u16.vrt", lambda b: f"<NoDataValue>{-9999 if b == 1 else 65535}</NoDataValue><ColorInterp>Alpha</ColorInterp>"
             + src("g/merged.tif", 1, b), dtype="UInt16", count=2),
        tile("i16.vrt", lambda b: f"<NoDataValue>{-9999 - b}</NoDataValue>" + src("g/merged.tif", 1, b), dtype="Int16"),
        tile("epsg.vrt", lambda b: src("g/merged.tif", 1, b), srs="EPSG:26986",
             gt="236000.5,1.0,0.0,900000.25,0.0,-1.0"),
        tile("epsg2.vrt", lambda b: src("g/merged.tif", 1, b), srs="EPSG:26986",
             gt="236010.5,1.0,0.0,900000.25,0.0,-1.0"),
    ]
    side = tile("sidecar.vrt", lambda b: "<NoDataValue>255</NoDataValue>" + src("g/merged.tif", 1, b))
    (tmp_path / "sidecar.vrt.aux.xml").write_text(
        '<PAMDataset><PAMRasterBand band="1"><NoDataValue>7</NoDataValue></PAMRasterBand></PAMDataset>')
    paths.append(side)
    hd._SRS_WKT.clear()
    first = hd.read_headers(paths, threads=1)  # the first VRT of each SRS through GDAL, the others from XML
    opened = []
    real_open = rasterio.open

    def counted(p, *a, **k):
        opened.append(os.path.basename(str(p)))
        return real_open(p, *a, **k)
    monkeypatch.setattr(rasterio, "open", counted)
    again = hd.read_headers(paths, threads=1)  # every SRS known now: only the sidecar's VRT and a nodata
    monkeypatch.undo()                           # its band type cannot hold (-9999 in UInt16) open in GDAL
    assert opened == ["u16.vrt", "sidecar.vrt"]
    for p, a, b in zip(paths, first, again):
        want = _gdal_header(p)
        for h in (a, b):
            got = dict(shape=(h.height, h.width), transform=h.transform, crs=h.crs_wkt, count=h.count, dtype=h.dtype,
                       nodata=repr(h.nodata), band_nodata=h.band_nodata, ci=h.color_interp, files=h.source_files)
            assert got == want, p
        assert a.vrt_sources == b.vrt_sources and a.stat == b.stat == (os.stat(p).st_size, os.stat(p).st_mtime_ns)
    assert [h.vrt_sources for h in again[:4]] == [1, 1, 1, 1] and again[paths.index(str(sub / "up.vrt"))].is_mosaic


def test_real_paths_of_many_files_are_what_os_realpath_says(tmp_path):
    """RealPaths resolves a folder once and a file only when it is a link (learnt from one listing past
    64 files): for plain files, links to files elsewhere, links to links, a linked folder and missing
    files it gives what os.path.realpath gives."""
    from geonav.io.manifest import RealPaths
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "target.tif").write_bytes(b"x")
    many = tmp_path / "many"
    many.mkdir()
    for k in range(150):
        (many / f"t{k:03d}.tif").write_bytes(b"x")
    for k in (3, 70, 149):
        (many / f"t{k:03d}.tif").unlink()
        (many / f"t{k:03d}.tif").symlink_to(other / "target.tif")
    (many / "chain.tif").symlink_to(many / "t070.tif")
    (tmp_path / "linked").symlink_to(many, target_is_directory=True)
    paths = [str(many / f"t{k:03d}.tif") for k in range(150)] + [str(many / "chain.tif"), str(many / "nothere.tif")]
    paths += [str(tmp_path / "linked" / f"t{k:03d}.tif") for k in range(0, 150, 7)] + ["/", str(tmp_path)]
    real = RealPaths()
    assert [real(p) for p in paths] == [os.path.realpath(p) for p in paths]
    assert real.folders[str(many)][2] == {"t003.tif", "t070.tif", "t149.tif", "chain.tif"}  # listed once


def test_the_tiles_under_a_window_are_those_a_scan_finds():
    from geonav.pipeline.batch_plan import TileIndex, _overlaps
    rng = np.random.default_rng(0)
    for trial in range(5):  # irregular: random sizes, overlaps, gaps, a few empty windows
        wins = [Window(int(rng.integers(0, 2000)), int(rng.integers(0, 2000)), int(rng.integers(0, 300)),
                       int(rng.integers(0, 300))) for _ in range(400)]
        idx = TileIndex(wins)
        for _ in range(200):
            q = Window(int(rng.integers(-100, 2100)), int(rng.integers(-100, 2100)), int(rng.integers(0, 700)),
                       int(rng.integers(0, 700)))
            assert idx.overlapping(q) == [i for i, w in enumerate(wins) if _overlaps(w, q)]
    # a few small tiles beside one far larger one, listed first (its cells outnumber the tiles): still found
    wins = [Window(0, 5000, 2703, 3546)] + [Window(0, 236 * k, 901, 236) for k in range(5)]
    idx = TileIndex(wins)
    for q in (Window(-50, 4950, 2803, 3646), Window(0, 5000, 10, 10), Window(0, 0, 901, 1180), Window(0, 0, 3000, 9000)):
        assert idx.overlapping(q) == [i for i, w in enumerate(wins) if _overlaps(w, q)]


def test_keying_every_tile_of_a_large_plan_tests_a_bounded_number_of_windows_per_tile(tmp_path, monkeypatch):
    """2500 VRT tiles of one grid: one group; the dependencies of every tile are found with a few window
    tests each (the previous planner tested every pair: 6 250 000 tests)."""
    import geonav.pipeline.batch_plan as bp
    from geonav.io.manifest import expand_inputs
    folder = tmp_path / "many"
    folder.mkdir()
    with rasterio.open(MA_IMAGE) as src:
        crs, t0 = src.crs.to_wkt(), src.transform
    base = folder / "base.tif"
    with rasterio.open(base, "w", driver="GTiff", height=64, width=64, count=3, dtype="uint8", crs=crs, transform=t0,
                       nodata=255) as dst:
        dst.write(np.full((3, 64, 64), 100, np.uint8))
    from xml.sax.saxutils import escape
    lines = []
    for i in range(50):
        for j in range(50):
            x0, y0 = t0.c + j * 64 * t0.a, t0.f + i * 64 * t0.e
            bands = "".join(f'<VRTRasterBand dataType="Byte" band="{b}"><NoDataValue>255</NoDataValue><SimpleSource>'
                            f'<SourceFilename relativeToVRT="1">base.tif</SourceFilename><SourceBand>{b}</SourceBand>'
                            f'<SrcRect xOff="0" yOff="0" xSize="64" ySize="64"/><DstRect xOff="0" yOff="0" xSize="64" '
                            f'ySize="64"/></SimpleSource></VRTRasterBand>' for b in (1, 2, 3))
            (folder / f"r{i:02d}c{j:02d}.vrt").write_text(
                f'<VRTDataset rasterXSize="64" rasterYSize="64"><SRS>{escape(crs)}</SRS><GeoTransform>{x0!r}, '
                f'{t0.a!r}, 0.0, {y0!r}, 0.0, {t0.e!r}</GeoTransform>{bands}</VRTDataset>')
            lines.append(f"r{i:02d}c{j:02d}.vrt")
    (folder / "list.txt").write_text("\n".join(lines) + "\n")
    paths = expand_inputs([f"@{folder / 'list.txt'}"])
    geometry = ModeGeometry("fast", 29, 64)
    groups, bad = bp.plan_groups(paths, geometry)
    assert len(groups) == 1 and not bad and len(groups[0].tiles) == 2500
    g = groups[0]
    assert g.grid.shape == (3200, 3200) and g.tiles[51].window == Window(64, 64, 64, 64)
    calls = [0]
    real = bp._overlaps

    def counted(a, b):
        calls[0] += 1
        return real(a, b)
    monkeypatch.setattr(bp, "_overlaps", counted)
    keys = {t.name: g.inputs_key(t, geometry) for t in g.tiles}
    assert len(set(keys.values())) == 2500 and calls[0] <= 25 * 2500
    # the key is the SHA-256 of this document's JSON (hashed in parts): a brute-force halo scan as its deps
    import hashlib
    for t in g.tiles[::97] + g.tiles[-1:]:
        need = g.need_window(t, geometry)
        doc = {"deps": sorted((u.name, g.fingerprint(u.name)) for u in g.tiles if real(u.window, need)),
               "out_window": [t.out_window.row_off, t.out_window.col_off, t.out_window.height, t.out_window.width],
               "out_transform": list(g.out_grid.transform)[:6], "out_shape": list(g.out_grid.shape),
               "crs": g.grid.crs.to_wkt(), "mosaic": None, "geometry": ["fast", 29, 64]}
        assert keys[t.name] == hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
    # each tile's dependencies: exactly the tiles under its halo (a brute-force scan as the oracle)
    t = g.tiles[51]
    need = g.need_window(t, geometry)
    assert [g.tiles[i].name for i in g.index.overlapping(need)] == [u.name for u in g.tiles if real(u.window, need)]
    assert len(g.sources_for(t, geometry)) == 9


def test_a_grid_of_one_source_vrt_tiles_is_one_group_with_the_bytes_of_geotiff_tiles(model, tmp_path):
    _, tifs = _grid_tiles(tmp_path / "tif", 2, 3)
    _, vrts = _grid_tiles(tmp_path / "vrt", 2, 3, as_vrt=True)
    outs = {}
    for kind, tiles in (("tif", tifs), ("vrt", vrts)):
        res = run_batch(model, tiles, tmp_path / f"out_{kind}", profile=PROFILE, mode="fast", dtype="uint8",
                        precision="fp32", in_process=True)
        assert res.ok and len(res.done) == 6 and len(res.groups) == 1, res.groups
        outs[kind] = tmp_path / f"out_{kind}"
    for name in ("probs.vrt", "cost.vrt"):
        a, ta, _ = read_bits(outs["tif"] / name)
        b, tb, _ = read_bits(outs["vrt"] / name)
        assert ta == tb
        np.testing.assert_array_equal(a, b)


# --- resume ----------------------------------------------------------------------------------------------
def test_a_rerun_opens_no_unchanged_input_and_redoes_a_changed_tile_and_the_tiles_whose_halo_it_is_under(
        model, tmp_path, monkeypatch):
    import geonav.io.headers as headers
    from geonav.io.manifest import FingerprintCache
    _, tiles = _grid_tiles(tmp_path / "in", 3, 3)
    d = tmp_path / "out"
    res = run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert res.ok and len(res.done) == 9
    opened, hashed = [], [0]
    real_read, real_get = headers._read_one, FingerprintCache.get

    def read(path):
        opened.append(path)
        return real_read(path)

    def get(self, path, stat=None):
        before = self.computed
        out = real_get(self, path, stat)
        hashed[0] += self.computed - before
        return out
    monkeypatch.setattr(headers, "_read_one", read)
    monkeypatch.setattr(FingerprintCache, "get", get)
    res = run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert res.ok and len(res.skipped) == 9 and not res.done
    assert opened == [] and hashed[0] == 0  # nothing opened, nothing fingerprinted
    # a corner tile changes (same size, other pixels): it and the tiles whose halo reaches into it are redone
    # (the fast mode's halo reaches every neighbour of the centre tile of 160 x 140 px, so the corner is the test)
    corner = tiles[0]
    with rasterio.open(corner, "r+") as ds:
        a = ds.read()
        ds.write(np.ascontiguousarray(a[:, ::-1, ::-1]))
    time.sleep(0.01)
    os.utime(corner)
    res = run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert opened == [corner]
    from geonav.pipeline.batch_plan import plan_groups
    g = plan_groups(tiles, ModeGeometry("fast", 29, 64))[0][0]
    cw = g.tiles[0].window
    halo_over = sorted(t.name for t in g.tiles if g.need_window(t, ModeGeometry("fast", 29, 64)).intersection(cw).height
                       and g.need_window(t, ModeGeometry("fast", 29, 64)).intersection(cw).width)
    assert sorted(res.done) == halo_over and "t11" in halo_over and len(halo_over) < 9


def test_the_manifest_is_appended_never_rewritten_and_a_line_cut_short_is_cut_off(model, tmp_path):
    from geonav.io.manifest import read_manifest
    _, tiles = _grid_tiles(tmp_path / "in", 1, 2)
    d = tmp_path / "out"
    run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    first = (d / "manifest.jsonl").read_bytes()
    run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    second = (d / "manifest.jsonl").read_bytes()
    assert second.startswith(first) and len(second) > len(first)
    with open(d / "manifest.jsonl", "ab") as f:  # a kill in the middle of writing a record
        f.write(b'{"kind": "tile", "name": "t00", "sta')
    header, recs = read_manifest(d / "manifest.jsonl")  # read: the cut line is ignored
    assert recs["t00"]["status"] == "ok"
    res = run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert res.ok and len(res.skipped) == 2
    third = (d / "manifest.jsonl").read_bytes()
    assert third.startswith(second) and b'"sta\n' not in third and b'"sta{' not in third
    assert all(json.loads(x) for x in third.splitlines())


def test_the_manifest_read_in_pieces_is_what_reading_it_line_by_line_gives(tmp_path, monkeypatch):
    """read_manifest parses a few MB of lines at a time as one JSON array; with pieces of 1000 bytes it
    gives, for whole files, torn last lines (with and without a newline), blank lines, CRLF, and a bad
    line or a non-record in the middle (the error names that line), what a line-by-line reader gives."""
    import geonav.io.manifest as man
    from geonav.errors import InputError

    def by_lines(text: bytes):
        header, tiles, runs = None, {}, []
        lines = text.split(b"\n")
        last = max([k for k, ln in enumerate(lines) if ln.strip()], default=-1)
        for k, ln in enumerate(lines):
            if not ln.strip():
                continue
            try:
                rec = json.loads(ln)
            except json.JSONDecodeError:
                if k == last:
                    continue
                return ("error", k + 1)
            if not isinstance(rec, dict):
                return ("error", k + 1)
            if rec.get("kind") == "tile":
                tiles[rec["name"]] = rec
            elif rec.get("kind") == "batch":
                header = rec
            elif rec.get("kind") == "run":
                runs.append(rec)
        return (header, tiles, runs)
    recs = [{"kind": "batch", "model": "m"}] + [
        {"kind": "tile", "name": f"t{i % 2500}", "status": "ok" if i % 7 else "failed", "model": "m", "norm": "",
         "normalisation": {"mean": [1.0], "std": [2.0]}, "seconds": i / 3} for i in range(3000)] + [
        {"kind": "run", "event": "end"}]
    lines = [json.dumps(r) for r in recs]
    cases = {"whole": "\n".join(lines) + "\n", "no final newline": "\n".join(lines),
             "torn": "\n".join(lines) + '\n{"kind": "tile", "na', "torn + newline": "\n".join(lines) + '\n{"kind": "ti\n',
             "blank lines": "\n".join(lines[:50]) + "\n\n\n" + "\n".join(lines[50:]) + "\n\n",
             "crlf": "\r\n".join(lines) + "\r\n",
             "bad line": "\n".join(lines[:700]) + "\nnot json\n" + "\n".join(lines[700:]) + "\n",
             "not a record": "\n".join(lines[:1200]) + "\n[1]\n" + "\n".join(lines[1200:]) + "\n"}
    monkeypatch.setattr(man, "_PIECE_BYTES", 1000)
    path = tmp_path / "manifest.jsonl"
    for name, text in cases.items():
        path.write_bytes(text.encode())
        want = by_lines(text.encode())
        runs = []
        try:
            header, tiles = man.read_manifest(path, runs=runs)
            got = (header, tiles, runs)
        except InputError as exc:
            got = ("error", int(str(exc).split(": line ")[1].split()[0]))
        assert got == want, name
    assert [want[0] == "error" for want in map(by_lines, (t.encode() for t in cases.values()))] == [False] * 6 + [True] * 2


def test_outputs_copied_without_their_times_are_checked_by_sha256(model, tmp_path):
    _, tiles = _grid_tiles(tmp_path / "in", 1, 2)
    d = tmp_path / "out"
    run_batch(model, tiles, d, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    c = tmp_path / "copy"
    shutil.copytree(d, c, copy_function=shutil.copyfile)  # new modification times
    res = run_batch(model, tiles, c, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert sorted(res.skipped) == ["t00", "t01"] and not res.done
    p = c / "tiles" / "t01.cost.tif"  # one byte changed, same size, another time: not the recorded file
    blob = bytearray(p.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    p.write_bytes(bytes(blob))
    res = run_batch(model, tiles, c, profile=PROFILE, mode="fast", dtype="uint8", precision="fp32", in_process=True)
    assert res.cost_only == ["t01"] and sorted(res.skipped) == ["t00"]
    assert tile_hashes(c) == tile_hashes(d)


# --- outputs a country needs --------------------------------------------------------------------------
def test_tiles_gpkg_indexes_every_tile_with_its_footprint_status_seconds_and_error(model, tmp_path, run_cli):
    import pyogrio
    _, tiles = _grid_tiles(tmp_path / "in", 1, 2)
    bad = tmp_path / "in" / "broken.tif"
    bad.write_bytes(b"II*\x00" + os.urandom(3000))
    other = tmp_path / "in" / "other.tif"  # another area, another CRS: its own group
    with rasterio.open(NB1) as nb:
        prof = nb.profile
        prof.update(height=200, width=200, transform=nb.window_transform(RioWindow(0, 0, 200, 200)))
        with rasterio.open(other, "w", **prof) as dst:
            dst.write(nb.read(window=RioWindow(0, 0, 200, 200)))
    d = tmp_path / "out"
    code, out, err = run_cli("batch", model, *tiles, bad, other, "-o", d, "--mode", "fast", "--precision", "fp32")
    assert code == 1 and "failed: broken:" in err, out + err
    df = pyogrio.read_dataframe(d / "tiles.gpkg")
    info = pyogrio.read_info(d / "tiles.gpkg")
    assert info["crs"] == "EPSG:4326" and "src_srs" in df.columns  # two CRSs: footprints in lon/lat
    rows = {r["name"]: r for _, r in df.iterrows()}
    assert {n: r["status"] for n, r in rows.items()} == {"t00": "ok", "t01": "ok", "other": "ok", "broken": "failed"}
    g = rows["broken"].geometry  # a null geometry reads back as None or NaN, depending on the readers' versions
    assert g is None or (isinstance(g, float) and np.isnan(g)) or g.is_empty
    assert "GDAL cannot" in rows["broken"]["error"] and np.isnan(rows["broken"]["seconds"])
    assert rows["t00"]["seconds"] > 0 and rows["t00"]["probs"] == "tiles/t00.probs.tif"
    assert rows["other"]["src_srs"] == "EPSG:2953" and rows["t00"]["src_srs"] == "EPSG:26986"
    from pyproj import Transformer
    for name in ("t00", "other"):  # the footprint is the tile's bounds (reprojected)
        with rasterio.open(rows[name]["location"]) as ds:
            b = ds.bounds
            tr = Transformer.from_crs(ds.crs.to_wkt(), "EPSG:4326", always_xy=True)
        x, y = tr.transform([b.left, b.right, b.left, b.right], [b.bottom, b.bottom, b.top, b.top])
        gx0, gy0, gx1, gy1 = rows[name].geometry.bounds
        assert (gx0, gy0, gx1, gy1) == pytest.approx((min(x), min(y), max(x), max(y)), abs=1e-7)
    # one CRS: footprints in it, exactly the bounds
    d2 = tmp_path / "out2"
    run_batch(model, tiles, d2, profile=PROFILE, mode="fast", precision="fp32", in_process=True)
    df2 = pyogrio.read_dataframe(d2 / "tiles.gpkg")
    assert pyogrio.read_info(d2 / "tiles.gpkg")["crs"] == "EPSG:26986" and "src_srs" not in df2.columns
    for _, r in df2.iterrows():
        with rasterio.open(r["location"]) as ds:
            assert r.geometry.bounds == pytest.approx(tuple(ds.bounds), abs=1e-6)


def test_overview_cog_is_a_valid_cog_listed_by_the_vrts_and_the_mean_of_the_pixels_under_it(model, tmp_path, run_cli):
    from rio_cogeo.cogeo import cog_validate
    merged, tiles = _grid_tiles(tmp_path / "in", 2, 2)
    d = tmp_path / "out"
    code, out, err = run_cli("batch", model, *tiles, "-o", d, "--overview-cog", "--precision", "fp32")
    assert code == 0, out + err
    for kind in ("probs", "cost"):
        ovr = d / f"{kind}.overview.tif"
        valid, errors, _ = cog_validate(str(ovr))
        assert valid, errors
        with rasterio.open(d / f"{kind}.vrt") as v, rasterio.open(ovr) as o:
            f = int(o.tags()["lrnav_overview_factor"])
            assert v.overviews(1) == [f] and o.crs == v.crs and o.descriptions == v.descriptions
            assert o.transform == v.transform * Affine.scale(f)
            full = v.read().astype(np.float64)
            coarse = o.read().astype(np.float64)
        k, h, w = full.shape
        H, W = h // f, w // f  # whole coarse cells
        blocks = full[:, :H * f, :W * f].reshape(k, H, f, W, f)
        whole = np.isfinite(blocks).all(axis=(2, 4))
        mean = blocks.mean(axis=(2, 4))
        assert whole.sum() > 100
        np.testing.assert_allclose(coarse[:, :H, :W][whole], mean[whole], rtol=1e-5, atol=1e-5)
    # without the option again: the overviews go, and the VRTs no longer list them
    code, out, err = run_cli("batch", model, *tiles, "-o", d, "--precision", "fp32")
    assert code == 0 and not (d / "probs.overview.tif").exists()
    with rasterio.open(d / "probs.vrt") as v:
        assert v.overviews(1) == []


# --- the dry-run estimate ----------------------------------------------------------------------------------
def test_the_dry_run_estimate_says_what_it_rests_on(model, tmp_path, run_cli):
    """--dry-run times a part of one tile here with the batch's model, mode and precision and says so: the
    rate in s/km², the mode, the precision and this machine's CPU model (as /proc/cpuinfo names it) and
    cores; the estimate is that rate times the area to do plus the planning. With finished tiles of the
    batch in the manifest, their median rate is used instead (and named)."""
    import re
    _, tiles = _grid_tiles(tmp_path / "in", 1, 2)
    d = tmp_path / "out"
    code, out, err = run_cli("batch", model, *tiles, "-o", d, "--mode", "fast", "--dry-run", "--precision", "fp32")
    assert code == 0 and not d.exists(), out + err
    line = [ln for ln in out.splitlines() if ln.startswith("dry run:")][0]
    m = re.search(r"estimated ([0-9.]+) (s|min|h) \(([0-9.,]+) s/km² in fast mode at fp32 on (.+), (\d+) core\(s\), "
                  r"from a [0-9.]+ Mpx part of tile t00 timed here now; planning took ([0-9.]+) s\)", line)
    assert m, line
    cpu = "unknown CPU"
    if os.path.exists("/proc/cpuinfo"):
        names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")]
        cpu = " ".join(names[0].split()) if names else cpu
    assert m.group(4) == cpu and int(m.group(5)) == len(os.sched_getaffinity(0))
    km2 = float(re.search(r"([0-9.]+) of [0-9.]+ km² to do", line).group(1))
    est = float(m.group(1)) * {"s": 1, "min": 60, "h": 3600}[m.group(2)]
    rate, plan_s = float(m.group(3).replace(",", "")), float(m.group(6))
    work = rate * km2 + plan_s  # from the printed figures, rounded; plus at most 1 s for the mosaics
    assert work * 0.94 - 0.11 <= est <= work * 1.06 + 0.11 + 1.0
    # after a run, the manifest's tiles are the basis
    assert run_cli("batch", model, *tiles, "-o", d, "--mode", "fast", "--precision", "fp32")[0] == 0
    (d / "tiles" / "t01.cost.tif").unlink()
    with rasterio.open(tiles[1], "r+") as ds:  # a changed input: t01 (and t00, under its halo) to do again
        ds.write(np.ascontiguousarray(ds.read()[:, ::-1]))
    code, out, err = run_cli("batch", model, *tiles, "-o", d, "--mode", "fast", "--dry-run", "--precision", "fp32")
    line = [ln for ln in out.splitlines() if ln.startswith("dry run:")][0]
    assert code == 0 and "s/km² in fast mode at fp32" in line and "from the median of 2 tile(s) this batch finished" \
        in line, line


# --- bad input ------------------------------------------------------------------------------------------
def test_an_output_folder_that_is_a_file_and_a_list_naming_a_missing_file_are_one_line(model, tmp_path, run_cli):
    _, tiles = _grid_tiles(tmp_path / "in", 1, 2)
    f = tmp_path / "out.txt"
    f.write_text("keep me")
    code, _, err = run_cli("batch", model, *tiles, "-o", f)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "is a file" in err and "-o" in err, err
    assert f.read_text() == "keep me"
    lst = tmp_path / "list.txt"
    lst.write_text(f"{tiles[0]}\n# a comment\nmissing/tile.tif\n")
    d = tmp_path / "out"
    code, _, err = run_cli("batch", model, f"@{lst}", "-o", d)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert f"{lst} line 3: missing/tile.tif: no such file" in lines[0] and not d.exists()
