"""``simulate``: a robot that perceives, learns, re-costs and replans, against a static and an oracle map.

One mission, four drives on the same image, truth and profile:

* ``oracle``: the exact route on the **true** cost (the profile's weights on the truth classes, see
  :mod:`geonav.core.mission`); its true cost is the optimum every regret is measured against.
* ``static``: the exact route on the model's first cost map, driven to the end without any update.
* ``perceive_only``: the robot perceives the truth within ``sensor_m`` as it drives (every
  ``perceive_every_m``); perceived cells take their true cost (perceived hazards become impassable)
  and it replans **incrementally** (D* Lite, :mod:`geonav.core.dstar`): local changes, no learning.
* ``update``: as ``perceive_only``, and every ``cycle_m`` metres a *cycle*: the patterns perceived
  since the last cycle go into the memory (:mod:`geonav.core.memory`), the model is fine-tuned on them
  plus a balanced draw from the memory and recalibrated (:func:`geonav.pipeline.update.finetune_bundle`),
  and the route is planned afresh from where the robot stands (a model change alters every cost: a
  full search, not a local repair) on the new model's **lazy cost**
  (:class:`geonav.pipeline.recost.ModelCost`): only the blocks the replanned route needs are classified.

Every map is a lazy cost: a block is classified with a model only when a route needs it (ground the
robot has perceived needs no model). Each plan is settled (:func:`_settle`): plan on the map with
unclassified ground at the model's cost floor, classify the blocks the path crosses, give the planner
their costs, plan again, until the path crosses classified or perceived ground only: then it is the
least-cost path of the fully classified map (the argument of :mod:`geonav.core.lazy`).

Regret of a drive = (true cost of its track - optimal true cost) / optimal true cost. The search window
of a leg is the bounding box of the robot and the remaining waypoints grown by ``margin_m`` (the whole
image if no route exists inside it).
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from geonav.core.dstar import IncrementalPlanner
from geonav.core.chips import IGNORE as IGNORE_LABEL, NODATA as NODATA_LABEL
from geonav.core.lazy import path_cells
from geonav.core.memory import PatternMemory
from geonav.core.mission import advance, dedupe_track, sensor_cells, true_cost_map, truth_index
from geonav.errors import ClassNameError, ExtentError, GeonavError, InputError, NoRouteError, with_param_renamed
from geonav.grid import RasterGrid, Window
from geonav.io.atomic import ensure_folder
from geonav.ml.train import TrainConfig
from geonav.pipeline.update import bundle_fingerprint_for_memory

__all__ = ["SimulateConfig", "SimulationResult", "simulate_mission"]

log = logging.getLogger(__name__)
MODES = ("update", "perceive_only", "static", "oracle")


@dataclass(frozen=True)
class SimulateConfig:
    """Settings of a simulation (distances in metres).

    ``patterns_per_class``: most new patterns per class and cycle; ``per_class``: memory patterns per
    class drawn for each fine-tuning; ``train``: the fine-tuning settings (a few epochs).
    """

    sensor_m: float = 30.0
    cycle_m: float = 100.0
    perceive_every_m: float | None = None
    margin_m: float = 60.0
    max_cycles: int = 200
    patterns_per_class: int = 150
    per_class: int = 150
    short_per_class: int = 300
    long_per_class: int = 300
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=2, optimizer="adam", patience=1,
                                                                   augment="dihedral", photometric=0.0))
    seed: int = 0
    block_px: int = 256
    max_pixels: int = 16_000_000

    def __post_init__(self) -> None:
        for name in ("sensor_m", "cycle_m", "margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"`{name}` {v!r} must be a distance > 0 in metres", param=name)
        if self.perceive_every_m is not None and not self.perceive_every_m > 0:
            raise InputError(f"perceive_every_m = {self.perceive_every_m!r} must be > 0")
        if int(self.max_cycles) < 1 or int(self.patterns_per_class) < 1 or int(self.per_class) < 1:
            raise InputError("max_cycles, patterns_per_class and per_class must be >= 1")

    @property
    def step_m(self) -> float:
        return float(self.perceive_every_m) if self.perceive_every_m is not None else self.sensor_m / 3.0


@dataclass
class Drive:
    """One drive: its track (raster rows/cols), whether it reached the goal, and its per-cycle table."""

    mode: str
    rows: np.ndarray
    cols: np.ndarray
    reached: bool
    cycles: list[dict] = field(default_factory=list)
    hazards_after_perceived: int = 0
    known: np.ndarray | None = None
    stopped: str | None = None


@dataclass
class SimulationResult:
    """What :func:`simulate_mission` computed and wrote."""

    summary: dict
    drives: dict[str, Drive]
    grid: RasterGrid
    outputs: dict[str, str]


class _World:
    """The image, the truth and the profile of a mission (shared by all drives)."""

    def __init__(self, bundle, grid, pixels, valid, truth_idx, true_cost, hazard, prof, weights, cfg):
        self.bundle, self.grid, self.pixels, self.valid = bundle, grid, pixels, valid
        self.truth_idx, self.true_cost, self.hazard = truth_idx, true_cost, hazard
        self.prof, self.weights, self.cfg = prof, weights, cfg
        self.norm = None  # (mean, std) the image is normalised by (prepare_input); None: the model's own
        self.dx, self.dy = grid.search_step_lengths_m()
        d = float(min(self.dx.min(), self.dy.min()))
        self.margin_px = int(math.ceil(cfg.margin_m / d))
        self._stores: dict = {}

    def window_for(self, cells: Sequence[tuple[int, int]], *, whole: bool = False) -> Window:
        if whole:
            return self.grid.full_window()
        rs = [c[0] for c in cells]
        cs = [c[1] for c in cells]
        m = self.margin_px
        r0, c0 = max(min(rs) - m, 0), max(min(cs) - m, 0)
        r1, c1 = min(max(rs) + m + 1, self.grid.height), min(max(cs) + m + 1, self.grid.width)
        return Window(r0, c0, r1 - r0, c1 - c0)

    def model_cost(self, bundle):
        """A new lazy cost of the image under ``bundle`` (one per drive and model); the blocks a model has
        classified are kept (``store``) and shared by its maps, so no block is computed twice."""
        from geonav.pipeline.recost import ModelCost
        key = id(bundle)
        if key not in self._stores or self._stores[key][0] is not bundle:
            self._stores[key] = (bundle, {}, None)
        _, store, engine = self._stores[key]
        mc = ModelCost(bundle, self.pixels, self.valid, self.grid, weights=self.weights,
                       c_unknown=self.prof.cost.c_unknown, c_min=self.prof.cost.c_min, block_px=self.cfg.block_px,
                       device=self.cfg.train.device, norm=self.norm, engine=engine, store=store)
        self._stores[key] = (bundle, store, mc.engine)
        return mc

    def blocks_in(self, window: Window, block_px: int) -> int:
        """Processing blocks a window overlaps (what re-costing the whole window would classify)."""
        r0, c0 = window.row_off // block_px, window.col_off // block_px
        r1 = (window.row_off + window.height - 1) // block_px
        c1 = (window.col_off + window.width - 1) // block_px
        return (r1 - r0 + 1) * (c1 - c0 + 1)

    def track_cost(self, rows, cols) -> float:
        from geonav.core.route import measure_path
        rows, cols = dedupe_track(rows, cols)
        if rows.size < 2:
            return 0.0
        leg = measure_path(self.true_cost, rows, cols, dx_m=self.dx, dy_m=self.dy, mobility=self.prof.mobility,
                           c_unknown=self.prof.cost.c_unknown)
        return leg.cost

    def track_length(self, rows, cols) -> float:
        rows, cols = dedupe_track(rows, cols)
        path = np.stack([rows, cols], axis=1)
        return advance(path, 0, math.inf, self.dx, self.dy)[1] if rows.size > 1 else 0.0

    def hazard_pixels(self, rows, cols) -> int:
        cells = np.unique(np.stack([rows, cols], axis=1), axis=0) if rows.size else np.zeros((0, 2), int)
        return int(self.hazard[cells[:, 0], cells[:, 1]].sum())


def _search_legs(cost_full: np.ndarray | None, world: _World, cells: Sequence[tuple[int, int]], *,
                 window_cells: Sequence[tuple[int, int]], mc=None) -> tuple[np.ndarray, np.ndarray]:
    """Exact A* through ``cells`` on ``cost_full`` (or on the lazy map ``mc``, settled: see :func:`_settle`)
    restricted to the window (the whole image if needed)."""
    from geonav.core.astar import search
    from geonav.core.repair import RepairableSearch
    for whole in (False, True):
        win = world.window_for(window_cells, whole=whole)
        sl = (slice(win.row_off, win.row_off + win.height), slice(win.col_off, win.col_off + win.width))
        src = cost_full if mc is None else mc.lazy.cost
        c = np.where(np.isfinite(src[sl]), src[sl], np.inf).astype(np.float32)
        rows, cols = [cells[0][0]], [cells[0][1]]
        try:
            for a, b in zip(cells[:-1], cells[1:]):
                la, lb = (a[0] - win.row_off, a[1] - win.col_off), (b[0] - win.row_off, b[1] - win.col_off)
                if mc is None:
                    path = search(c, la, lb, dx_m=world.dx[sl[0]], dy_m=world.dy[sl[0]]).path + \
                        np.array([win.row_off, win.col_off])
                else:  # the map as it is now (the previous legs classified blocks too)
                    c = np.where(np.isfinite(mc.lazy.cost[sl]), mc.lazy.cost[sl], np.inf).astype(np.float32)
                    srch = RepairableSearch(c, la, lb, dx_m=world.dx[sl[0]], dy_m=world.dy[sl[0]], c_floor=mc.floor)

                    def refresh(blocks, srch=srch):
                        for bi, bj in blocks:
                            bw = mc.lazy.block_window(int(bi), int(bj)).intersection(win)
                            if bw is not None:
                                srch.set_costs(bw.row_off - win.row_off, bw.col_off - win.col_off, mc.lazy.cost[bw.slices])
                    path = _settle(lambda srch=srch: srch.run().path, refresh, mc, None, win)
                rows += list(path[1:, 0])
                cols += list(path[1:, 1])
            return np.array(rows, np.int64), np.array(cols, np.int64)
        except NoRouteError:
            if whole:
                raise
    raise AssertionError("unreachable")  # pragma: no cover


def _patterns(world: _World, rows: np.ndarray, cols: np.ndarray, rng: np.random.Generator):
    """Patches centred on perceived cells, at most ``patterns_per_class`` per truth class, inside the
    image and wholly valid; targets +1 for the truth class, -1 for the others."""
    from geonav.core.patches import cut_patches
    P = world.bundle.patch_px
    h = P // 2
    H, W = world.valid.shape
    idx = world.truth_idx[rows, cols]
    ok = (idx >= 0) & (rows >= h) & (cols >= h) & (rows < H - h) & (cols < W - h)
    rows, cols, idx = rows[ok], cols[ok], idx[ok]
    if rows.size:  # wholly valid patches only: an integral image of invalid pixels
        inv = np.pad((~world.valid).astype(np.int32).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        bad = (inv[rows + h + 1, cols + h + 1] - inv[rows - h, cols + h + 1] - inv[rows + h + 1, cols - h]
               + inv[rows - h, cols - h])
        rows, cols, idx = rows[bad == 0], cols[bad == 0], idx[bad == 0]
    pick = []
    for k in np.unique(idx):
        sel = np.flatnonzero(idx == k)
        pick.append(rng.choice(sel, size=min(sel.size, world.cfg.patterns_per_class), replace=False))
    K = world.bundle.n_classes
    if not pick:
        return np.zeros((0, world.pixels.shape[0], P, P), np.uint8), np.zeros((0, K), np.float32), rows[:0], cols[:0]
    sel = np.sort(np.concatenate(pick))
    t = -np.ones((sel.size, K), np.float32)
    t[np.arange(sel.size), idx[sel]] = 1.0
    return cut_patches(world.pixels, rows[sel], cols[sel], P), t, rows[sel], cols[sel]


def _map_rates(probs_full: np.ndarray, world: _World, rows, cols) -> dict | None:
    """Per-pixel rates of the current map on perceived cells: the class of highest probability (Method
    B) or probability > 0.5 per class (Method A) against the truth class."""
    idx = world.truth_idx[rows, cols]
    ok = idx >= 0
    rows, cols, idx = rows[ok], cols[ok], idx[ok]
    p = probs_full[:, rows, cols]
    fin = np.all(np.isfinite(p), axis=0)
    p, idx = p[:, fin], idx[fin]
    if idx.size == 0:
        return None
    names = world.bundle.class_names
    if world.bundle.method == "B":
        right = np.argmax(p, axis=0) == idx
        per = {n: float(right[idx == k].mean()) if np.any(idx == k) else None for k, n in enumerate(names)}
        return {"cells": int(idx.size), "rate": float(right.mean()), "per_class": per}
    truth = np.zeros_like(p, bool)
    truth[idx, np.arange(idx.size)] = True
    right = (p > 0.5) == truth
    return {"cells": int(idx.size), "rate": float(right.all(axis=0).mean()),
            "per_class": {n: float(right[k].mean()) for k, n in enumerate(names)}}


def _drive(world: _World, waypoints: list[tuple[int, int]], *, learn: bool, memory: PatternMemory | None,
           progress: Callable[[float, float], None] | None = None) -> tuple[Drive, object, PatternMemory | None]:
    """The perceiving robot (``learn``: with cycles of fine-tuning and re-costing)."""
    cfg, grid = world.cfg, world.grid
    H, W = grid.height, grid.width
    rng = np.random.default_rng(cfg.seed)
    bundle = world.bundle
    K = bundle.n_classes
    mc = world.model_cost(bundle)  # the map: classified on demand
    known = np.zeros((H, W), bool)
    override = np.where(world.hazard, np.float32(np.inf), world.true_cost).astype(np.float32)
    pos = waypoints[0]
    target = 1
    track_r, track_c = [pos[0]], [pos[1]]
    cycles: list[dict] = []
    hazards_known = 0
    new_r: list[np.ndarray] = []
    new_c: list[np.ndarray] = []

    def perceive(cell) -> tuple[np.ndarray, np.ndarray]:
        rr, cc = sensor_cells((H, W), cell, cfg.sensor_m, world.dx, world.dy)
        fresh = ~known[rr, cc]
        rr, cc = rr[fresh], cc[fresh]
        known[rr, cc] = True
        new_r.append(rr)
        new_c.append(cc)
        return rr, cc

    perceive(pos)
    distance = 0.0
    n_cycle = 0
    reached = False
    stuck = None
    try:
        while n_cycle < cfg.max_cycles:
            row = {"cycle": n_cycle + 1,
                   "blocks_window": world.blocks_in(world.window_for([pos] + waypoints[target:]), mc.block_px)}
            blocks0, cls0 = mc.blocks_loaded, mc.classify_s
            # --- plan from scratch on the current map (after a model change every cost moved) ------------
            t = time.perf_counter()
            planner, win, path = _new_planner(world, mc, known, override, pos, waypoints[target])
            full_s = time.perf_counter() - t
            i = 0
            incremental_s, n_incremental = 0.0, 0
            driven = 0.0
            hz_before = hazards_known
            while driven < cfg.cycle_m:
                j, m = advance(path, i, min(cfg.step_m, cfg.cycle_m - driven), world.dx, world.dy)
                for r, c in path[i + 1:j + 1]:
                    if known[r, c] and world.hazard[r, c]:
                        hazards_known += 1
                    track_r.append(int(r))
                    track_c.append(int(c))
                i, driven = j, driven + m
                pos = (int(path[i][0]), int(path[i][1]))
                if pos == tuple(waypoints[target]):
                    target += 1
                    if target == len(waypoints):
                        reached = True
                        break
                    perceive(pos)
                    planner, win, path = _new_planner(world, mc, known, override, pos, waypoints[target])
                    i = 0
                    continue
                rr, cc = perceive(pos)
                t = time.perf_counter()
                inside = ((rr >= win.row_off) & (rr < win.row_off + win.height) & (cc >= win.col_off)
                          & (cc < win.col_off + win.width) & ~((rr == pos[0]) & (cc == pos[1])))
                planner.update_costs(rr[inside] - win.row_off, cc[inside] - win.col_off, override[rr[inside], cc[inside]])
                planner.move_to((pos[0] - win.row_off, pos[1] - win.col_off))
                try:
                    path = _settle_dstar(planner, mc, known, win)
                except NoRouteError:  # the window is closed off: plan on the whole image
                    planner, win, path = _new_planner(world, mc, known, override, pos, waypoints[target], whole=True)
                incremental_s += time.perf_counter() - t
                n_incremental += 1
                i = 0
            distance += driven
            n_cycle += 1
            seen_r = np.concatenate(new_r) if new_r else np.zeros(0, np.int64)
            seen_c = np.concatenate(new_c) if new_c else np.zeros(0, np.int64)
            new_r.clear()
            new_c.clear()
            rate_blocks = mc.ensure_cells(seen_r, seen_c)  # the map's rates on the perceived ground need its blocks
            row.update({"distance_m": distance, "true_cost_so_far": world.track_cost(np.array(track_r), np.array(track_c)),
                        "full_replan_s": full_s, "incremental_replans": n_incremental, "incremental_replan_s": incremental_s,
                        "replan_s": full_s + incremental_s, "perceived_cells": int(seen_r.size),
                        "hazard_steps_on_perceived": hazards_known - hz_before,
                        "rate_before": _map_rates(mc.probs, world, seen_r, seen_c),
                        "blocks_classified": mc.blocks_loaded - blocks0 - rate_blocks,
                        "classify_s": mc.classify_s - cls0})
            if learn and not reached:
                t = time.perf_counter()
                context = _is_context(bundle)
                x, y = _chips_of_cells(world, seen_r, seen_c) if context else _patterns(world, seen_r, seen_c, rng)[:2]
                perceive_s = time.perf_counter() - t
                finish: dict = {}
                seen_idx = world.truth_idx[known]
                shares = np.bincount(seen_idx[seen_idx >= 0], minlength=K)[:K] / max(int((seen_idx >= 0).sum()), 1)
                prior = np.clip(shares, 0.01, 0.99)  # the class shares of all ground perceived so far
                learn_cycle = _learn_cycle_context if context else _learn_cycle
                row.update(learn_cycle(world, bundle, memory, x, y, rng, n_cycle, finish, prior))
                if "bundle" in finish:  # a new model: a new map, classified where the next plans need it
                    bundle = finish["bundle"]
                    mc = world.model_cost(bundle)
                t = time.perf_counter()
                mc.ensure_cells(seen_r, seen_c)
                row.update({"patterns_s": perceive_s, "recost_s": time.perf_counter() - t,
                            "rate_after": _map_rates(mc.probs, world, seen_r, seen_c)})
            else:
                row.update({"rate_after": row["rate_before"]})
            cycles.append(row)
            if progress is not None:
                progress(distance, distance + world.track_length(path[i:, 0], path[i:, 1]))
            if reached:
                break
    except NoRouteError as exc:  # perceived hazards closed every way: the robot stops
        stuck = str(exc)
        log.warning("%s robot stopped: %s", "learning" if learn else "perceiving", exc)
    # a cycle's blocks: those its plans classified (the re-costing of the map the robot drives on)
    for k, c in enumerate(cycles):
        c["blocks_reclassified"] = c.pop("blocks_classified")
        c["recost_s"] = c.pop("classify_s") + c.get("recost_s", 0.0)
    drive = Drive("update" if learn else "perceive_only", np.array(track_r), np.array(track_c), reached, cycles,
                  hazards_known, known, stuck)
    return drive, bundle, memory


def _is_context(bundle) -> bool:
    from geonav.pipeline.classify import is_context
    return is_context(bundle)


def _chips_of_cells(world: _World, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The context network's training data from perceived cells: the chips of the global chip grid that hold a
    perceived cell, their pixels standardised as the model reads the image
    (:func:`geonav.pipeline.update_context.standardise_chips`), labelled with the truth at the perceived
    cells only (every other pixel unlabelled)."""
    from geonav.pipeline.update_context import CHIP_MEMORY_PX, standardise_chips
    s = CHIP_MEMORY_PX
    H, W = world.valid.shape
    c = world.pixels.shape[0]
    idx = world.truth_idx[rows, cols]
    rows, cols, idx = rows[idx >= 0], cols[idx >= 0], idx[idx >= 0]
    if rows.size == 0:
        return np.zeros((0, c, s, s), np.uint8), np.zeros((0, s, s), np.uint8)
    lab = np.full((H, W), IGNORE_LABEL, np.uint8)
    lab[rows, cols] = idx.astype(np.uint8)
    lab[~world.valid] = NODATA_LABEL
    cells = sorted({(int(r) // s * s, int(q) // s * s) for r, q in zip(rows, cols)})
    px = np.zeros((len(cells), c, s, s), world.pixels.dtype)
    lb = np.full((len(cells), s, s), NODATA_LABEL, np.uint8)
    for n, (r0, c0) in enumerate(cells):
        h, w = min(s, H - r0), min(s, W - c0)
        px[n, :, :h, :w] = world.pixels[:, r0:r0 + h, c0:c0 + w]
        lb[n, :h, :w] = lab[r0:r0 + h, c0:c0 + w]
    mean, std = world.norm if world.norm is not None else (world.bundle.mean, world.bundle.std)
    n = len(cells)
    codes = standardise_chips(px, np.tile(np.asarray(mean, np.float64), (n, 1)), np.tile(np.asarray(std, np.float64), (n, 1)), lb)
    return codes, lb


def _learn_cycle_context(world: _World, bundle, memory: PatternMemory, codes, labels, rng, n_cycle: int, finish: dict,
                         prior: np.ndarray) -> dict:
    """:func:`_learn_cycle` for the context network: chips instead of patches (a quarter of them, at least one,
    held out for early stopping and, with a memory draw, for the recalibration)."""
    from geonav.pipeline.update_context import ContextUpdateConfig, finetune_context, pack_chips, unpack_chips
    out = {"patterns_added": int(codes.shape[0])}
    if codes.shape[0] < 2:
        out.update({"finetune_s": 0.0, "memory_patterns": len(memory), "notes": ["too few perceived chips to train"]})
        return out
    t = time.perf_counter()
    order = rng.permutation(codes.shape[0])
    n_hold = max(1, codes.shape[0] // 4)
    hold, train = order[:n_hold], order[n_hold:]
    cfg = ContextUpdateConfig(seed=world.cfg.seed, device=world.cfg.train.device, threads=world.cfg.train.threads,
                              epochs=world.cfg.train.epochs, steps_per_epoch=10)
    mx, _ = memory.balanced_sample(cfg.per_class, rng) if len(memory) else (None, None)
    mc, ml = unpack_chips(mx) if mx is not None and len(mx) else (codes[:0], labels[:0])
    pat, tgt = pack_chips(codes[train], labels[train], bundle.n_classes)
    memory.add(pat, tgt, cycle=n_cycle, rng=rng)
    cal_c, cal_l = np.concatenate([codes[hold], mc[: max(1, len(mc) // 2)]]), np.concatenate([labels[hold], ml[: max(1, len(ml) // 2)]])
    timings: dict = {}
    new, notes = finetune_context(bundle, (np.concatenate([codes[train], mc]), np.concatenate([labels[train], ml])),
                                  (codes[hold], labels[hold]), config=cfg, calib=(cal_c, cal_l), prior=prior,
                                  timings=timings)
    finish["bundle"] = new
    out.update({"finetune_s": time.perf_counter() - t, **timings, "memory_patterns": len(memory), "notes": notes,
                "train_patterns": int(len(train) + len(mc))})
    return out


def _learn_cycle(world: _World, bundle, memory: PatternMemory, x, y, rng, n_cycle: int, finish: dict,
                 prior: np.ndarray) -> dict:
    """Memory, fine-tuning and recalibration of one cycle; the new bundle goes to ``finish``.

    The calibration patterns are drawn balanced (per class), so their own class frequencies are no
    prior for a map: the Bayes prior is ``prior``, the class shares of all ground perceived so far."""
    from geonav.pipeline.update import finetune_bundle
    out = {"patterns_added": int(x.shape[0])}
    if x.shape[0] == 0:
        out.update({"finetune_s": 0.0, "memory_patterns": len(memory), "notes": ["no new patterns"]})
        return out
    t = time.perf_counter()
    order = rng.permutation(x.shape[0])
    n_hold = max(1, x.shape[0] // 4)
    hold, train = order[:n_hold], order[n_hold:]
    mx, mt = memory.balanced_sample(world.cfg.per_class, rng) if len(memory) else (x[:0], y[:0])
    memory.add(x[train], y[train], cycle=n_cycle, rng=rng)
    tx, tt = np.concatenate([x[train], mx]), np.concatenate([y[train], mt])
    cx, ct = memory.balanced_sample(max(20, world.cfg.per_class // 2), rng)
    cx, ct = np.concatenate([x[hold], cx]), np.concatenate([y[hold], ct])
    if tx.shape[0] == 0:
        out.update({"finetune_s": 0.0, "memory_patterns": len(memory), "notes": ["too few patterns to train"]})
        return out
    timings: dict = {}
    new, notes = finetune_bundle(bundle, tx, tt, x[hold], y[hold], config=world.cfg.train, calib_x=cx, calib_t=ct,
                                 timings=timings, prior=prior)
    finish["bundle"] = new
    out.update({"finetune_s": time.perf_counter() - t, **timings, "memory_patterns": len(memory), "notes": notes,
                "train_patterns": int(tx.shape[0])})
    return out


def _new_planner(world: _World, mc, known, override, pos, target, *, whole: bool = False):
    """A D* Lite planner from ``pos`` to ``target`` on the map (perceived cells at their true cost), its
    window and its settled path (image cells)."""
    win = world.window_for([pos, target], whole=whole)
    sl = (slice(win.row_off, win.row_off + win.height), slice(win.col_off, win.col_off + win.width))
    c = np.where(known[sl], override[sl], mc.lazy.cost[sl])
    c = np.where(np.isfinite(c), c, np.inf).astype(np.float32)
    lp = (pos[0] - win.row_off, pos[1] - win.col_off)
    if not np.isfinite(c[lp]):  # the robot stands where it now knows it should not be: it may leave
        c[lp] = world.true_cost[pos] if np.isfinite(world.true_cost[pos]) else world.prof.cost.c_unknown
    try:
        p = IncrementalPlanner(c, lp, (target[0] - win.row_off, target[1] - win.col_off), dx_m=world.dx[sl[0]],
                               dy_m=world.dy[sl[0]], c_floor=world.prof.cost.c_min)
        return p, win, _settle_dstar(p, mc, known, win)
    except NoRouteError:
        if whole:
            raise
        return _new_planner(world, mc, known, override, pos, target, whole=True)


def _settle(plan: Callable[[], np.ndarray], refresh: Callable[[np.ndarray], None], mc, known: np.ndarray | None,
            win: Window) -> np.ndarray:
    """Plan, classify the model blocks the path crosses on ground not perceived yet, ``refresh`` the
    planner with them, and again, until the path needs no unclassified block: the least-cost path of the
    fully classified map (unclassified ground was priced at the model's floor). Returns image cells."""
    while True:
        path = plan() + np.array([win.row_off, win.col_off])
        rr, cc = path_cells(path[:, 0], path[:, 1])
        if known is not None:
            need = ~known[rr, cc]
            rr, cc = rr[need], cc[need]
        missing = mc.lazy.unknown_blocks_of(rr, cc)
        if len(missing) == 0:
            return path
        mc.lazy.ensure(missing)
        refresh(missing)


def _block_cells(mc, blocks: np.ndarray, win: Window):
    """Image rows and cols of the blocks' cells inside ``win``."""
    rows, cols = [], []
    for bi, bj in blocks:
        bw = mc.lazy.block_window(int(bi), int(bj)).intersection(win)
        if bw is None:
            continue
        r, c = np.mgrid[bw.row_off:bw.row_off + bw.height, bw.col_off:bw.col_off + bw.width]
        rows.append(r.ravel())
        cols.append(c.ravel())
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(cols)


def _settle_dstar(planner: IncrementalPlanner, mc, known: np.ndarray, win: Window) -> np.ndarray:
    def refresh(blocks):
        rr, cc = _block_cells(mc, blocks, win)
        start = (planner.start[0] + win.row_off, planner.start[1] + win.col_off)
        v = mc.lazy.cost[rr, cc]
        keep = ~known[rr, cc] & ~(((rr == start[0]) & (cc == start[1])) & ~np.isfinite(v))
        planner.update_costs(rr[keep] - win.row_off, cc[keep] - win.col_off, v[keep])

    return _settle(lambda: planner.plan().path, refresh, mc, known, win)


def simulate_mission(model: str | os.PathLike, image: str | os.PathLike, truth: str | os.PathLike | None, opts, *,
                     profile, start: tuple[float, float], goal: tuple[float, float],
                     via: Sequence[tuple[float, float]] = (), crs: str = "EPSG:4326", out_dir: str | os.PathLike,
                     background: str | None = None, raster_crs: str | None = None,
                     config: SimulateConfig = SimulateConfig(),
                     progress: Callable[[float, float], None] | None = None) -> SimulationResult:
    """Run the four drives of a mission and write the outputs (see the module docstring).

    Parameters
    ----------
    model, image : path
        The starting model and the image the robot drives over.
    truth, opts : path, ClassOptions
        The truth labels with the class options of ``dataset`` (``opts.label_files`` instead of ``truth``).
    profile : path or MissionProfile
        Weights (true cost and the model's cost), ``c_unknown``, ``c_min``, ``high_cost_per_m`` (hazards).
    start, goal, via : (x, y) in ``crs``
    out_dir : path
        Created if missing; gets ``track.geojson``, ``cycles.csv``, ``cycles.json``, ``mission.png``,
        ``summary.json``, ``memory.npz`` and ``model_final.lrnav``.
    background : str, optional
        Truth class of pixels no label covers (as the ``background`` of a dataset).

    Raises
    ------
    ClassNameError
        Truth classes the model lacks.
    ExtentError, InputError
        Waypoints outside the image or on nodata or hazard ground.
    NoRouteError
        The goal cannot be reached even on the true cost.
    """
    from pyproj import CRS, Transformer

    from geonav.config import MissionProfile
    from geonav.io.profiles import load_profile
    from geonav.core.masks import burn_labels
    from geonav.ml.bundle import load_model
    from geonav.io.rasters import read_window
    from geonav.io.vectors import read_labels
    from geonav.pipeline.classify import open_image_for, prepare_input

    t_all = time.perf_counter()
    out_dir = os.fspath(out_dir)
    bundle = load_model(model)
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    weights = prof.cost.weights_for(bundle.class_names, source=os.fspath(model))
    if prof.cost.risk > 0 or prof.cost.hazards:
        log.warning("%s: simulate prices the expected cost; the profile's [cost] risk and [cost.hazards] are not "
                    "applied to the simulated robot's map", prof.source)
    # value range, a per-image model's statistics and the model's GSD as classify decides them
    try:
        plan = prepare_input(bundle, image, crs=raster_crs)
    except GeonavError as exc:  # the image's `crs` is this function's `raster_crs` (its `crs` is the waypoints')
        raise with_param_renamed(exc, "crs", "raster_crs") from None
    with open_image_for(bundle, image, crs=raster_crs, gsd_m=plan.gsd_m) as src:
        grid = src.grid
        if grid.height * grid.width > config.max_pixels:
            raise InputError(f"{image} is {grid.width}x{grid.height} px; simulate holds the image in memory and takes "
                             f"at most {config.max_pixels} px: clip it to the mission area first (gdal_translate -srcwin)")
        pixels, valid = read_window(src.dataset, grid.full_window(), bands=bundle.bands)
    labels = read_labels(grid, path=truth, class_field=opts.class_field, classes=opts.classes,
                         label_files=opts.label_files, buffer_m=opts.buffer_m, buffer_field=opts.buffer_field,
                         labels_crs=opts.labels_crs)
    extra = [n for n in labels.class_names if n not in bundle.class_names]
    if background is not None and background not in bundle.class_names:
        extra.append(background)
    if extra:
        raise ClassNameError(f"truth class(es) {extra} are not classes of {model} ({list(bundle.class_names)}); "
                             "name the truth classes as the model does")
    lm = burn_labels(labels, grid, all_touched=opts.all_touched, valid=valid)
    masks = np.zeros((bundle.n_classes, grid.height, grid.width), bool)
    for k, n in enumerate(lm.class_names):
        masks[bundle.class_names.index(n)] |= lm.masks[k]
    bg = bundle.class_names.index(background) if background is not None else None
    tidx = truth_index(masks, weights, bg, valid)
    tcost = true_cost_map(tidx, weights, prof.cost.c_unknown, prof.cost.c_min, valid)
    hazard = np.isfinite(tcost) & (tcost >= prof.mobility.high_cost_per_m)
    world = _World(bundle, grid, pixels, valid, tidx, tcost, hazard, prof, weights, config)
    world.norm = (plan.mean, plan.std)
    try:
        pts_crs = CRS.from_user_input(crs)
    except Exception:
        raise InputError(f"crs {crs!r} is not a CRS pyproj understands; use e.g. EPSG:4326") from None
    tr = Transformer.from_crs(pts_crs, grid.crs, always_xy=True)
    cells = []
    names = ["start"] + [f"via {i + 1}" for i in range(len(via))] + ["goal"]
    for (x, y), name in zip([start, *via, goal], names):
        gx, gy = tr.transform(x, y)
        r, c = (int(v) for v in grid.rowcol(gx, gy))
        if not (math.isfinite(gx) and math.isfinite(gy)) or not grid.contains_rowcol(r, c):
            raise ExtentError(f"{name} ({x}, {y}) is outside {image}; check the coordinates and their crs")
        if not valid[r, c]:
            raise InputError(f"{name} ({x}, {y}) is on nodata pixels of {image} (row {r}, col {c}); move it")
        if hazard[r, c]:
            raise InputError(f"{name} ({x}, {y}) is on hazard ground of the truth (row {r}, col {c}, true cost "
                             f"{tcost[r, c]:g} >= high_cost_per_m {prof.mobility.high_cost_per_m:g}); move it")
        cells.append((r, c))
    ensure_folder(out_dir)
    drives: dict[str, Drive] = {}
    # oracle: the optimum on the true cost, on the whole image
    orr, occ = _search_legs(tcost, world, cells, window_cells=cells)
    drives["oracle"] = Drive("oracle", orr, occ, True)
    # static: the first map, never updated
    srr, scc = _search_legs(None, world, cells, window_cells=cells, mc=world.model_cost(bundle))
    drives["static"] = Drive("static", srr, scc, True)
    drives["perceive_only"], _, _ = _drive(world, cells, learn=False, memory=None)
    if _is_context(bundle):  # a memory of chips (a few dozen per class group)
        from geonav.pipeline.update_context import empty_chip_memory
        mem = empty_chip_memory(bundle)
    else:
        mem = PatternMemory.empty(class_names=bundle.class_names, method=bundle.method,
                                  fingerprint=bundle_fingerprint_for_memory(bundle), channels=pixels.shape[0],
                                  patch_px=bundle.patch_px, short_per_class=config.short_per_class,
                                  long_per_class=config.long_per_class)
    drives["update"], final, mem = _drive(world, cells, learn=True, memory=mem, progress=progress)
    summary = _summary(world, drives, cells, names, model, image, prof, config, time.perf_counter() - t_all)
    outputs = _write_outputs(out_dir, world, drives, cells, summary, final, mem)
    return SimulationResult(summary, drives, grid, outputs)


def _summary(world: _World, drives: dict[str, Drive], cells, names, model, image, prof, cfg, seconds) -> dict:
    opt = world.track_cost(drives["oracle"].rows, drives["oracle"].cols)
    tc = {m: world.track_cost(d.rows, d.cols) for m, d in drives.items()}
    upd = drives["update"]
    timing_keys = ("full_replan_s", "incremental_replan_s", "replan_s", "patterns_s", "finetune_s", "train_s",
                   "calibrate_s", "recost_s")
    per_cycle = {k: float(np.mean([c.get(k, 0.0) for c in upd.cycles])) for k in timing_keys} if upd.cycles else {}
    return {
        "regret": {m: (tc[m] - opt) / opt if opt > 0 else 0.0 for m in MODES},
        "hazard_pixels": {m: world.hazard_pixels(d.rows, d.cols) for m, d in drives.items()},
        "hazard_steps_on_perceived_ground": {m: drives[m].hazards_after_perceived for m in ("update", "perceive_only")},
        "reached_goal": bool(upd.reached),
        "reached": {m: bool(d.reached) for m, d in drives.items()},
        "stopped": {m: d.stopped for m, d in drives.items() if d.stopped},
        "cycles": len(upd.cycles),
        "true_cost": tc, "optimal_true_cost": opt,
        "length_m": {m: world.track_length(d.rows, d.cols) for m, d in drives.items()},
        "mean_seconds_per_cycle": per_cycle,
        "seconds": seconds,
        "model": os.path.abspath(os.fspath(model)), "image": os.path.abspath(os.fspath(image)),
        "profile": prof.source, "waypoints": {n: [int(c[0]), int(c[1])] for n, c in zip(names, cells)},
        "settings": {"sensor_m": cfg.sensor_m, "cycle_m": cfg.cycle_m, "perceive_every_m": cfg.step_m,
                     "margin_m": cfg.margin_m, "epochs": cfg.train.epochs, "patterns_per_class": cfg.patterns_per_class,
                     "per_class": cfg.per_class, "seed": cfg.seed},
        "hazard_definition": f"true cost >= high_cost_per_m = {prof.mobility.high_cost_per_m:g}",
    }


def _write_outputs(out_dir: str, world: _World, drives, cells, summary, bundle, mem) -> dict[str, str]:
    from geonav.io.cycles import write_cycle_table, write_mission_figure, write_tracks
    from geonav.io.memoryfile import save_memory
    from geonav.ml.bundle import save_model
    from geonav.io.reports import write_json

    out = {k: os.path.join(out_dir, v) for k, v in (("track", "track.geojson"), ("cycles_csv", "cycles.csv"),
                                                     ("cycles_json", "cycles.json"), ("figure", "mission.png"),
                                                     ("summary", "summary.json"), ("memory", "memory.npz"),
                                                     ("model", "model_final.lrnav"))}
    props = {m: {"mode": m, "true_cost": summary["true_cost"][m], "regret": summary["regret"][m],
                 "hazard_pixels": summary["hazard_pixels"][m], "length_m": summary["length_m"][m],
                 "reached_goal": summary["reached"][m]} for m in drives}
    write_tracks(out["track"], world.grid, {m: (d.rows, d.cols) for m, d in drives.items()}, props)
    write_cycle_table(out["cycles_csv"], out["cycles_json"], drives["update"].cycles)
    write_mission_figure(out["figure"], world.pixels, world.valid, world.hazard, drives["update"].known,
                         {m: (d.rows, d.cols) for m, d in drives.items()}, cells,
                         title=f"regret update {summary['regret']['update']:.1%}, static {summary['regret']['static']:.1%}")
    save_memory(out["memory"], mem)
    save_model(out["model"], bundle)
    write_json(out["summary"], summary)
    return out
