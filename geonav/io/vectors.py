"""Reading vector labels (Shapefile, GeoPackage, GeoJSON, ...) into a :class:`LabelSet` on a grid's CRS.

API
---
``read_labels(grid, *, path=None, class_field=None, classes=None, label_files=(), buffer_m=None,
buffer_field=None, labels_crs=None) -> LabelSet``

Two ways to say classes (they may be combined; class order = order given):

(a) one file + ``class_field`` + ``classes`` (``"1=forest,2=water"`` or ``[("1", "forest"), ...]``).
    Values match as text *and* as numbers: ``"1"``, ``1`` and ``1.0`` are the same value. Several values
    may map to one name (``1=veg,5=veg``). Features whose value is not in the map are skipped.
(b) one file per class: ``label_files=["building=buildings.gpkg", ...]`` or ``[("building", path)]``.

Lines and points are buffered to polygons of total width ``buffer_m`` metres, or of the width in the
attribute ``buffer_field`` (metres); polygons are kept as they are. Buffering happens in a metric CRS (the
raster's when projected, else a local azimuthal equidistant one). Labels are reprojected to ``grid.crs``
with pyproj unless their CRS is equivalent (an ESRI-style WKT of the same CRS is recognised: no
reprojection, no warning). The returned geometries are in ``grid.crs``; burn them with
:func:`geonav.core.masks.burn_labels`.

Raises :class:`~geonav.errors.VectorReadError` (unreadable file), :class:`~geonav.errors.MissingCRS`
(layer without CRS: pass ``labels_crs``), :class:`~geonav.errors.ClassNameError` (unknown field or value;
the message lists what exists), :class:`~geonav.errors.ExtentError` (labels do not overlap the raster;
both bounds printed), :class:`~geonav.errors.InputError` (bad class map, missing buffer width).
"""
from __future__ import annotations

import logging
import math
import os
from typing import Iterable, Sequence

import numpy as np
import shapely
from pyproj import CRS, Transformer

from geonav.core.masks import LabelSet
from geonav.errors import ClassNameError, ExtentError, InputError, MissingCRS, VectorReadError
from geonav.grid import RasterGrid

log = logging.getLogger(__name__)

__all__ = ["LabelSet", "read_labels", "parse_class_map", "parse_label_files", "same_crs", "read_layer"]

_POLYGONAL = {shapely.GeometryType.POLYGON, shapely.GeometryType.MULTIPOLYGON}


def parse_class_map(text: str | Sequence[tuple[object, str]] | None) -> list[tuple[str, str]]:
    """``"1=forest,2=water"`` -> ``[("1", "forest"), ("2", "water")]`` (order kept).

    Raises
    ------
    InputError
        An item is not ``VALUE=NAME``.
    """
    if text is None:
        return []
    if not isinstance(text, str):
        return [(str(v), str(n)) for v, n in text]
    pairs = []
    for item in (p.strip() for p in text.split(",")):
        if not item:
            continue
        value, sep, name = item.partition("=")
        if not sep or not value.strip() or not name.strip():
            raise InputError(f"`classes` item {item!r} is not VALUE=NAME; use e.g. `classes` 1=forest,2=water")
        pairs.append((value.strip(), name.strip()))
    if not pairs:
        raise InputError(f"`classes` {text!r} is empty; use e.g. `classes` 1=forest,2=water")
    names_of: dict[str, str] = {}
    for value, name in pairs:
        key = _value_key(value)
        if key in names_of and names_of[key] != name:
            raise InputError(f"`classes` {text!r} gives value {value!r} two names ({names_of[key]!r} and "
                             f"{name!r}); give each value one class (several values may share a name)")
        names_of[key] = name
    return pairs


def parse_label_files(items: Iterable[str | tuple[str, str | os.PathLike]]) -> list[tuple[str, str]]:
    """``["building=b.gpkg"]`` -> ``[("building", "b.gpkg")]``.

    Raises
    ------
    InputError
        An item is not ``NAME=FILE``.
    """
    out = []
    for item in items:
        if isinstance(item, str):
            name, sep, path = item.partition("=")
            if not sep or not name.strip() or not path.strip():
                raise InputError(f"`label` {item!r} is not NAME=FILE; use e.g. `label` building=buildings.gpkg")
            out.append((name.strip(), path.strip()))
        else:
            out.append((str(item[0]), os.fspath(item[1])))
    return out


def same_crs(a: CRS, b: CRS) -> bool:
    """True when two CRSs describe the same system (ESRI vs OGC WKT, axis order ignored)."""
    if a == b:
        return True
    try:
        if a.equals(b, ignore_axis_order=True):
            return True
    except TypeError:  # very old pyproj
        pass
    ea, eb = a.to_epsg(), b.to_epsg()
    return ea is not None and ea == eb


def read_layer(path: str | os.PathLike, *, columns: Sequence[str] | None = None, labels_crs=None,
               crs_param: str = "labels_crs"):
    """Read one vector layer: ``(geometries ndarray, attribute DataFrame, CRS, field names)``.

    ``labels_crs`` is the CRS to assume for a layer without one. It also replaces a geographic CRS
    whose coordinates are plainly not longitude/latitude (a GeoJSON without a ``crs`` member is lon/lat
    by definition, RFC 7946, so projected coordinates written into one come back "in EPSG:4326").
    ``crs_param`` is the parameter named in the messages (``labels_crs`` or ``zones_crs``).

    Raises
    ------
    VectorReadError, MissingCRS, InputError
        Unreadable file, no CRS, or projected coordinates in a lon/lat layer without ``labels_crs``.
    """
    import pyogrio
    path = os.fspath(path)
    if not os.path.exists(path) and "://" not in path and not path.startswith("/vsi"):
        raise VectorReadError(f"{path}: no such file; check the path")
    try:
        layers = pyogrio.list_layers(path)
        layer = str(layers[0][0]) if len(layers) else None
        if len(layers) > 1:
            log.warning("%s holds %d layers (%s); reading the first, %r", path, len(layers),
                        ", ".join(str(x[0]) for x in layers), layer)
        info = pyogrio.read_info(path, layer=layer)
        df = pyogrio.read_dataframe(path, layer=layer, columns=list(columns) if columns is not None else None)
    except Exception as exc:  # pyogrio raises DataSourceError and friends
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VectorReadError(f"{path}: cannot read it as a vector layer ({msg}); check that ogrinfo {path} works") from None
    fields = [str(f) for f in info["fields"]]
    file_crs = df.crs
    geoms = np.asarray(df.geometry.values, dtype=object) if "geometry" in df else np.empty(0, dtype=object)
    if file_crs is None:
        if labels_crs is None:
            raise MissingCRS(f"{path} has no CRS; pass `{crs_param}` EPSG:xxxx or fix the file", param=crs_param)
        crs = _parse_crs(labels_crs, crs_param)
    else:
        crs = CRS.from_user_input(file_crs)
        lonlat_box = _outside_lonlat(geoms) if crs.is_geographic else None
        if lonlat_box is not None:
            if labels_crs is None:
                raise InputError(
                    f"{path}: coordinates {lonlat_box} are not longitude/latitude, yet the file says "
                    f"{crs.name} (a GeoJSON without a 'crs' member is read as lon/lat); pass `{crs_param}` "
                    f"EPSG:xxxx to give their real CRS, or save the layer as GeoPackage with its CRS", param=crs_param)
            log.warning("%s: coordinates are not lon/lat although the file says %s; using `%s` %s",
                        path, crs.name, crs_param, labels_crs)
            crs = _parse_crs(labels_crs, crs_param)
        elif labels_crs is not None and not same_crs(crs, _parse_crs(labels_crs, crs_param)):
            log.warning("%s declares its own CRS (%s); `%s` %s is ignored", path, crs.name, crs_param, labels_crs)
    attrs = df.drop(columns="geometry") if "geometry" in df else df
    return geoms, attrs, crs, fields


def read_labels(grid: RasterGrid, *, path: str | os.PathLike | None = None, class_field: str | None = None,
                classes: str | Sequence[tuple[object, str]] | None = None,
                label_files: Iterable[str | tuple[str, str | os.PathLike]] = (),
                buffer_m: float | None = None, buffer_field: str | None = None,
                labels_crs: str | CRS | None = None, require_overlap: bool = True) -> LabelSet:
    """Read vector labels into a :class:`LabelSet` in ``grid.crs`` (see the module docstring).

    Parameters
    ----------
    grid : RasterGrid
        The raster the labels belong to; its CRS is the output CRS, its bounds the overlap check.
    path, class_field, classes
        Way (a): one file, the attribute holding class values, and the value->name map.
    label_files
        Way (b): ``NAME=FILE`` items, one file per class.
    buffer_m : float, optional
        Total width in metres for line and point features.
    buffer_field : str, optional
        Attribute holding the total width in metres per feature (overrides ``buffer_m`` where set).
    labels_crs : CRS-like, optional
        CRS to assume for a layer that has none.
    require_overlap : bool
        Raise :class:`ExtentError` when no label overlaps the raster.

    Returns
    -------
    LabelSet
        Classes in the order given; geometries in ``grid.crs``.

    Raises
    ------
    VectorReadError, MissingCRS, ClassNameError, ExtentError, InputError

    Examples
    --------
    >>> from geonav import open_raster, read_labels
    >>> from geonav.io.samples import sample_path
    >>> with open_raster(sample_path("massachusetts-buildings", "22978945_15.tif")) as src:
    ...     labels = read_labels(src.grid, path=sample_path("massachusetts-buildings", "buildings_22978945_15.gpkg"),
    ...                          class_field="class", classes="1=building")
    >>> labels.class_names, labels.counts[0] > 100
    (('building',), True)
    """
    if buffer_m is not None and (not math.isfinite(buffer_m) or buffer_m <= 0):
        raise InputError(f"`buffer_m` {buffer_m} must be a positive width in metres")
    pairs = parse_class_map(classes)
    files = parse_label_files(label_files)
    if path is None and not files:
        raise InputError("no labels given; pass a LABELS file with `class_field`/`classes`, or `label` NAME=FILE")
    if path is not None and (class_field is None or not pairs):
        raise InputError(f"{path}: say which attribute holds the classes and what they mean, "
                         f"e.g. `class_field` Cinqclasses `classes` 1=forest,2=water")
    if path is None and (class_field is not None or pairs):
        raise InputError("`class_field`/`classes` need a LABELS file; or use `label` NAME=FILE per class")
    per_class: dict[str, list[np.ndarray]] = {}
    sources: dict[str, list[str]] = {}
    if path is not None:
        for name, geoms, src in _read_by_field(path, class_field, pairs, grid, buffer_m=buffer_m,
                                               buffer_field=buffer_field, labels_crs=labels_crs):
            per_class.setdefault(name, []).append(geoms)
            sources.setdefault(name, []).append(src)
    for name, fpath in files:
        geoms, attrs, crs, fields = read_layer(fpath, labels_crs=labels_crs)
        widths = _widths(fpath, attrs, fields, len(geoms), buffer_m, buffer_field)
        per_class.setdefault(name, []).append(_to_grid_polygons(geoms, widths, crs, grid, fpath))
        sources.setdefault(name, []).append(os.fspath(fpath))
    names = tuple(per_class)
    label_set = LabelSet(class_names=names,
                         geometries=tuple(np.concatenate(per_class[n]) if per_class[n] else np.empty(0, object)
                                          for n in names),
                         crs=grid.crs, sources=tuple("; ".join(sources[n]) for n in names))
    for n, c in zip(names, label_set.counts):
        log.info("class %s: %d polygon(s) from %s", n, c, "; ".join(sources[n]))
    if require_overlap:
        _check_overlap(label_set, grid, [os.fspath(path)] if path is not None else [p for _, p in files])
    return label_set


# --- internals ------------------------------------------------------------------------------------
def _outside_lonlat(geoms: np.ndarray) -> str | None:
    """The bounds of ``geoms`` as text if they cannot be lon/lat degrees, else ``None``."""
    ok = geoms[~(shapely.is_missing(geoms) | shapely.is_empty(geoms))] if geoms.size else geoms
    if not ok.size:
        return None
    x0, y0, x1, y1 = shapely.total_bounds(ok)
    if min(x0, y0) >= -360.0 and x1 <= 360.0 and max(abs(y0), abs(y1)) <= 90.5:
        return None
    return f"({x0:.1f}, {y0:.1f}, {x1:.1f}, {y1:.1f})"


def missing_field_message(path, field: str, fields, fix: str) -> str:
    """``PATH has no field F; its fields are ...`` — or, for a shapefile whose ``.dbf`` is missing (so it
    has no fields at all), says so."""
    path = os.fspath(path)
    stem, ext = os.path.splitext(path)
    if not list(fields) and ext.lower() == ".shp" and not any(os.path.exists(stem + e) for e in (".dbf", ".DBF")):
        return (f"{path} has no attribute table: its {os.path.basename(stem)}.dbf is missing (a shapefile is "
                f"several files: .shp, .shx, .dbf, .prj); copy the .dbf beside it, so field {field!r} can be read")
    if not list(fields):
        return f"{path} has no attribute fields at all, so no field {field!r}; give a layer with that field"
    return f"{path} has no field {field!r}; its fields are {', '.join(map(str, fields))}; {fix}"


def _read_by_field(path, class_field, pairs, grid, *, buffer_m, buffer_field, labels_crs):
    geoms, attrs, crs, fields = read_layer(path, labels_crs=labels_crs)
    if not len(geoms):
        raise ClassNameError(f"{path} holds no features (an empty layer); give a label file with polygons")
    if class_field not in attrs.columns:
        raise ClassNameError(missing_field_message(path, class_field, fields, "pass one of them to `class_field`"),
                             param="class_field")
    keys = np.array([_value_key(v) for v in attrs[class_field].tolist()], dtype=object)
    found = sorted({k for k in keys if k is not None}, key=_sort_key)
    widths = _widths(path, attrs, fields, len(geoms), buffer_m, buffer_field)
    polys = _to_grid_polygons(geoms, widths, crs, grid, path, per_feature=True)
    wanted = {}
    for value, name in pairs:
        key = _value_key(value)
        if key not in found:
            raise ClassNameError(f"{path} field {class_field!r} has no value {value!r}; values found: "
                                 f"{', '.join(found)}; fix `classes`")
        wanted[key] = name
    skipped = int(sum(1 for k in keys if k not in wanted))
    if skipped:
        log.info("%s: %d feature(s) with %s values not in `classes` are skipped", path, skipped, class_field)
    for value, name in pairs:
        sel = polys[(keys == _value_key(value))]
        sel = sel[~(shapely.is_missing(sel) | shapely.is_empty(sel))] if sel.size else sel
        yield name, sel, f"{os.fspath(path)} {class_field}={value}"


def _value_key(v) -> str | None:
    """Canonical text of a class value: "1", 1 and 1.0 all give "1"; other text is stripped."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    s = str(v).strip()
    try:
        f = float(s)
    except ValueError:
        return s
    if math.isfinite(f) and f == int(f):
        return str(int(f))
    return repr(f)


def _sort_key(k: str):
    try:
        return (0, float(k), k)
    except ValueError:
        return (1, 0.0, k)


def _widths(path, attrs, fields, n, buffer_m, buffer_field) -> np.ndarray:
    """Per-feature total buffer width in metres (NaN where none is given)."""
    widths = np.full(n, np.nan if buffer_m is None else float(buffer_m))
    if buffer_field is not None:
        if buffer_field not in attrs.columns:
            raise InputError(missing_field_message(path, buffer_field, fields, "pass one of them to `buffer_field`"),
                             param="buffer_field")
        try:
            w = np.asarray(attrs[buffer_field].astype("float64").to_numpy(na_value=np.nan), dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{path} field {buffer_field!r} is not numeric; `buffer_field` needs widths in metres") from None
        widths = np.where(np.isfinite(w), w, widths)
    return widths


def _to_grid_polygons(geoms: np.ndarray, widths_m: np.ndarray, crs: CRS, grid: RasterGrid, path,
                      *, per_feature: bool = False) -> np.ndarray:
    """Reproject to ``grid.crs`` and buffer lines/points; keeps one entry per feature if ``per_feature``."""
    geoms = np.asarray(geoms, dtype=object)
    if not same_crs(crs, grid.crs):
        log.info("%s: reprojecting labels from %s to %s", path, crs.name, grid.crs.name)
        tr = Transformer.from_crs(crs, grid.crs, always_xy=True)
        geoms = _transform(geoms, tr)
    types = shapely.get_type_id(geoms)
    ok = ~(shapely.is_missing(geoms) | shapely.is_empty(geoms))
    needs = ok & ~np.isin(types, [int(t) for t in _POLYGONAL])
    if needs.any():
        w = widths_m[needs]
        bad = ~(np.isfinite(w) & (w > 0))
        if bad.any():
            raise InputError(f"{path} has {int(needs.sum())} line/point feature(s) ({int(bad.sum())} without a "
                             f"positive width); pass `buffer_m` WIDTH or `buffer_field` FIELD (metres)")
        geoms = geoms.copy()
        geoms[needs] = _buffer_m(geoms[needs], w / 2.0, grid.crs)
    # keep only the polygonal parts (a buffered collection may hold polygons and lines)
    invalid = ok & ~shapely.is_valid(geoms)
    if invalid.any():
        log.warning("%s: %d invalid polygon(s) repaired with make_valid", path, int(invalid.sum()))
        geoms = geoms.copy()
        with np.errstate(invalid="ignore"):  # GEOS NaN warnings would reach the user's terminal
            geoms[invalid] = shapely.make_valid(geoms[invalid])
    if per_feature:
        return geoms
    return geoms[ok]


def _transform(geoms: np.ndarray, tr: Transformer) -> np.ndarray:
    def f(xy: np.ndarray) -> np.ndarray:
        x, y = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([x, y])
    return shapely.transform(geoms, f)


def _buffer_m(geoms: np.ndarray, radius_m: np.ndarray, crs: CRS) -> np.ndarray:
    """Buffer geometries in ``crs`` by ``radius_m`` metres, via a local metric CRS if needed."""
    if crs.is_projected:
        # ground metres: divide by the projection's scale at each feature (Web Mercator: 1/cos φ)
        from geonav.grid import ground_scale
        c = shapely.centroid(geoms)
        mx, my = ground_scale(crs, shapely.get_x(c), shapely.get_y(c))
        return shapely.buffer(geoms, radius_m / ((mx + my) / 2))
    b = shapely.bounds(geoms)
    lon0 = float(np.nanmean((b[:, 0] + b[:, 2]) / 2)); lat0 = float(np.nanmean((b[:, 1] + b[:, 3]) / 2))
    local = CRS.from_proj4(f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m")
    fwd = Transformer.from_crs(crs, local, always_xy=True)
    back = Transformer.from_crs(local, crs, always_xy=True)
    return _transform(shapely.buffer(_transform(geoms, fwd), radius_m), back)


def _parse_crs(value, param: str) -> CRS:
    try:
        return CRS.from_user_input(value)
    except Exception:
        raise InputError(f"`{param}` {value!r} is not a CRS pyproj understands; use e.g. `{param}` EPSG:2953",
                         param=param) from None


def _check_overlap(labels: LabelSet, grid: RasterGrid, paths: list[str]) -> None:
    lb = labels.bounds
    gb = grid.bounds
    fmt = lambda b: "(" + ", ".join(f"{v:.1f}" for v in b) + ")"  # noqa: E731
    if any(math.isnan(v) for v in lb):
        raise ExtentError(f"{', '.join(paths)}: no label polygons for the requested classes; check `classes` / the files")
    overlap = lb[0] < gb[2] and lb[2] > gb[0] and lb[1] < gb[3] and lb[3] > gb[1]
    if not overlap:
        raise ExtentError(f"{', '.join(paths)}: labels do not overlap the raster; label bounds {fmt(lb)}, raster "
                          f"bounds {fmt(gb)} (both in the raster CRS {grid.crs.name}); check the files or `labels_crs`")
