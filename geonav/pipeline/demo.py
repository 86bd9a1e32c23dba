"""The whole pipeline on the bundled sample tiles (``lrnav-geo demo`` / ``make demo``).

Massachusetts tile (1 m, EPSG:26986, buildings from a GIS layer only — the thesis's GIS-database
situation): rasterize → a chips set (buildings vs. ``other`` on every pixel, top/bottom halves) → train the
context network (a time budget of 1.5 min) with Bayesian calibration → dense probability and cost GeoTIFFs →
route through three waypoints (lon/lat) around an exclusion zone (a pond, given in EPSG:4326) →
time/energy estimate → a quicklook PNG of image, cost map and route.

Every step writes atomically into one folder and is skipped on a rerun when its output is already
there (``force=True`` redoes everything), so an interrupted demo resumes where it stopped.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from geonav.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["DemoPlan", "DemoResult", "run_demo", "default_samples_dir"]

#: (step name, done, total) progress callback
StepProgress = Callable[[str], Callable[[float, float], None] | None]


def default_samples_dir() -> Path:
    """The demo's data: the sample tiles installed with the package, or a checkout's ``sample_tiles/``."""
    from geonav.io.samples import sample_tiles_dir
    return sample_tiles_dir()


@dataclass(frozen=True)
class DemoPlan:
    """The demo's fixed inputs (relative to ``samples_dir``) and settings."""

    image: str = "massachusetts-buildings/22978945_15.tif"
    labels: str = "massachusetts-buildings/buildings_22978945_15.gpkg"
    profile: str = "demo/mission.toml"
    exclusion: str = "demo/exclusion.geojson"
    # waypoints in EPSG:4326 (lon, lat): south-west of the tile, west of the pond, east of the pond
    start: tuple[float, float] = (-71.146279, 42.296395)
    via: tuple[tuple[float, float], ...] = ((-71.13887, 42.29952),)
    goal: tuple[float, float] = (-71.134145, 42.299505)
    chip_px: int = 128
    epochs: int = 25
    minutes: float = 1.5  # the context network's training time budget (the best epoch so far is kept)
    seed: int = 0


@dataclass
class DemoResult:
    out_dir: str
    files: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    route: dict = field(default_factory=dict)
    legs: list[dict] = field(default_factory=list)


def run_demo(out_dir: str | os.PathLike, *, samples_dir: str | os.PathLike | None = None,
             plan: DemoPlan = DemoPlan(), force: bool = False, device: str = "auto",
             progress: StepProgress | None = None,
             on_step: Callable[[str, str], None] | None = None) -> DemoResult:
    """Run the whole pipeline on the sample tiles into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Folder for every output (created).
    samples_dir : path-like, optional
        The ``sample_tiles/`` folder (default: the checkout's).
    plan : DemoPlan
        Inputs and settings.
    force : bool
        Redo steps whose outputs already exist.
    progress : callable(step) -> progress callback or None
        Gives a ``(done, total)`` callback for each long step.
    on_step : callable(step, message)
        Told when a step starts (``"run"``) or is skipped (``"skip"``).

    Raises
    ------
    InputError
        Sample data missing.
    """
    from geonav.io.atomic import ensure_folder
    from geonav.io.profiles import load_profile
    from geonav.ml.bundle import load_model
    from geonav.ml.train_chips import ChipTrainConfig
    from geonav.pipeline.chips import ChipsConfig, make_chips
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.dataset import ClassOptions, ImagePair
    from geonav.pipeline.rasterize import rasterize_labels
    from geonav.pipeline.route import route_on_raster
    from geonav.pipeline.train_context import train_context_model
    from geonav.core.splits import SplitSpec

    samples = Path(samples_dir) if samples_dir else default_samples_dir()
    image, labels = samples / plan.image, samples / plan.labels
    profile_path, exclusion = samples / plan.profile, samples / plan.exclusion
    for p in (image, labels, profile_path, exclusion):
        if not p.exists():
            raise InputError(f"demo input {p} is missing; reinstall lrnav-geo or pass `samples_dir` DIR",
                             param="samples_dir")
    out = Path(out_dir)
    ensure_folder(out)
    res = DemoResult(out_dir=str(out))
    f = {k: str(out / v) for k, v in dict(
        masks="masks.tif", masks_png="masks.png", dataset="train.lrchips", dataset_png="train.png",
        model="model.lrnav", probs="probs.tif", cost="cost.tif", route="route.geojson",
        route_gpkg="route.gpkg", figure="demo.png").items()}
    res.files = f
    prof = load_profile(profile_path)

    def step(name: str, output: str, fn: Callable[[], object]):
        if os.path.exists(output) and not force:
            res.skipped.append(name)
            if on_step:
                on_step(name, "skip")
            return None
        if on_step:
            on_step(name, "run")
        t0 = time.perf_counter()
        value = fn()
        res.seconds[name] = time.perf_counter() - t0
        return value

    cb = (lambda name: progress(name) if progress else None)

    step("rasterize", f["masks"], lambda: rasterize_labels(
        image, f["masks"], labels_path=labels, class_field="class", classes="1=building",
        quicklook_path=f["masks_png"], progress=cb("rasterize")))
    step("dataset", f["dataset"], lambda: make_chips(
        [ImagePair(str(image), f["masks"])], ClassOptions(),
        ChipsConfig(chip_px=plan.chip_px, background="other", split=SplitSpec("halves"), seed=plan.seed),
        f["dataset"], quicklook=f["dataset_png"], progress=cb("dataset")))
    step("train", f["model"], lambda: train_context_model(
        f["dataset"], f["model"], config=ChipTrainConfig(epochs=plan.epochs, seed=plan.seed, device=device,
                                                         time_budget_s=60.0 * plan.minutes),
        progress=cb("train")))
    bundle = load_model(f["model"])
    res.metrics = dict((bundle.meta.get("training") or {}).get("test") or {})
    step("classify", f["cost"], lambda: classify_image(
        bundle, image, f["probs"], mode="dense", cost_path=f["cost"], cost_profile=prof.cost, device=device,
        progress=cb("classify")))
    summary = None

    def _route():
        return route_on_raster(f["cost"], start=plan.start, via=list(plan.via), goal=plan.goal, crs="EPSG:4326",
                               exclude=[str(exclusion)], profile=prof, out=f["route"], gpkg=f["route_gpkg"],
                               progress=cb("route"))

    summary = step("route", f["route"], _route)
    if summary is None:  # skipped: measure the written route again (cheap) for the summary and figure
        from geonav.pipeline.route import estimate_route
        summary = estimate_route(f["route"], f["cost"], profile=prof)
    route = summary.route
    res.route = route.properties()
    res.legs = [lg.properties() for lg in route.legs]
    res.route["battery_ok"] = bool(route.battery_ok)
    res.route["usable_kj"] = float(route.usable_kj)
    res.route["battery_kj"] = float(route.battery_kj)
    t0 = time.perf_counter()
    write_demo_figure(f["figure"], image, f["cost"], summary, exclusion)
    res.seconds["figure"] = time.perf_counter() - t0
    return res


def write_demo_figure(path: str, image: str | os.PathLike, cost_path: str, summary, exclusion: str | os.PathLike) -> None:
    """Side by side: the orthophoto with the route, and the cost map (dark = cheap) with route and exclusion zone."""
    from geonav.io.quicklook import colorize, read_preview, save_quicklook
    from geonav.io.rasters import open_raster
    from geonav.io.zonefile import read_zones
    from geonav.core.zones import rasterize_zones

    with open_raster(image) as src:
        rgb, valid, step = read_preview(src, max_side_px=1200)
    with open_raster(cost_path) as csrc:
        cost, cvalid = csrc.read()
        grid = csrc.grid
    cost = cost[0, ::step, ::step].astype(np.float32)
    cvalid = cvalid[::step, ::step]
    lo, hi = np.nanpercentile(cost[cvalid], [1, 99]) if cvalid.any() else (0.0, 1.0)
    cost_rgb = colorize(cost, vmin=float(lo), vmax=float(hi), cmap="gray", valid=cvalid)
    zones = rasterize_zones(grid, exclude=list(read_zones(exclusion, grid)))
    excl = zones.excluded[::step, ::step]
    rows = summary.route.rows / step
    cols = summary.route.cols / step
    h, w = rgb.shape[1:]
    gap = np.full((3, h, 8), 255, np.uint8)
    both = np.concatenate([rgb, gap, cost_rgb[:, :h, :w]], axis=2)
    over = np.zeros(both.shape[1:], bool)
    over[:, w + 8:] = excl[:h, :w]
    hazard = np.zeros(both.shape[1:], bool)   # +inf: a hazard class at or above its limit (the profile's [cost.hazards])
    hazard[:, w + 8:] = np.isposinf(cost)[:h, :w]
    wps = [(lg.rows[0] / step, lg.cols[0] / step) for lg in summary.route.legs]
    wps.append((summary.route.legs[-1].rows[-1] / step, summary.route.legs[-1].cols[-1] / step))
    pts = wps + [(r, c + w + 8) for r, c in wps]
    layers = [(over, (255, 60, 60), 0.45)] + ([(hazard, (150, 20, 160), 0.6)] if hazard.any() else [])
    legend = [("route", (255, 40, 40)), ("exclusion zone", (255, 60, 60))] + (
        [("hazard (impassable)", (150, 20, 160))] if hazard.any() else [])
    save_quicklook(path, both, layers,
                   lines=[(rows, cols, (255, 40, 40), 3), (rows, cols + w + 8, (255, 40, 40), 3)],
                   points=pts, legend=legend,
                   title="lrnav-geo demo: orthophoto | cost per metre (dark = cheap) with route and exclusion zone")
