"""Mission profiles: frozen, self-validating configuration (read from TOML by :func:`geonav.io.profiles.load_profile`).

A profile holds everything a mission planner tunes without re-classifying: class weights, the cost of
unknown ground, the cost floor, and the robot's mobility (speed and energy per metre as functions of
cost, battery capacity and reserve).

Example ``mission.toml``::

    [cost]
    c_unknown = 30.0
    c_min = 1.0
    [cost.weights]
    building = 30.0
    road = -30.0
    grass = -20.0
    debris = 20.0

    [mobility]
    # piecewise-linear tables over cost per metre
    speed_cost = [1.0, 30.0, 60.0]
    speed_m_s  = [2.0, 1.0, 0.3]
    energy_cost = [1.0, 60.0]
    energy_kj_per_m = [0.2, 1.0]
    battery_kwh = 2.0
    reserve = 0.2
    unknown_band = 0.1       # low-confidence ground: cost within ±10 % of c_unknown
    high_cost_per_m = 45.0   # high-cost ground: cost per metre >= 45
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from geonav.errors import ConfigError

__all__ = ["CostProfile", "MobilityProfile", "MissionProfile", "THESIS_URBAN_WEIGHTS", "THESIS_FEN_WEIGHTS",
           "DEFAULT_CLASS_WEIGHTS"]

log = logging.getLogger(__name__)

#: The thesis's urban weights (cost per metre contributions).
THESIS_URBAN_WEIGHTS = {"building": 30.0, "road": -30.0, "grass": -20.0, "debris": 20.0}
#: The thesis's fen weights.
THESIS_FEN_WEIGHTS = {"water": 30.0, "track": -30.0, "trees": 20.0}
#: The weight of each class name known without a profile (the thesis's urban and fen weights, and the demo's
#: ``other`` = everything unlabelled): a profile without [cost.weights] takes the model's classes from here.
DEFAULT_CLASS_WEIGHTS = {**THESIS_URBAN_WEIGHTS, **THESIS_FEN_WEIGHTS, "other": -25.0}
_noted: set[tuple[str, ...]] = set()


@dataclass(frozen=True)
class CostProfile:
    """Cost = max(sum_k p_k * w_k + c_unknown, c_min), per metre."""

    weights: Mapping[str, float]
    c_unknown: float = 30.0
    c_min: float = 1.0
    #: True where no weights were given (no profile, or one without [cost.weights]): :meth:`weights_for` then
    #: takes each class's weight from :data:`DEFAULT_CLASS_WEIGHTS` and says so once.
    from_classes: bool = field(default=False, kw_only=True)

    def __post_init__(self) -> None:
        if not self.weights:
            raise ConfigError("profile [cost.weights] is empty; give a weight per class, e.g. building = 30")
        if not isinstance(self.weights, Mapping):
            raise ConfigError(f"profile [cost.weights] must be a table of class = weight, got {self.weights!r}")
        for k, v in self.weights.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"profile weight for class {k!r} is {v!r}; use a finite number")
        if not (self.c_min > 0 and math.isfinite(self.c_min)):
            raise ConfigError(f"profile c_min = {self.c_min!r}; it must be > 0 (A* needs a positive cost floor)")
        if not math.isfinite(self.c_unknown):
            raise ConfigError(f"profile c_unknown = {self.c_unknown!r}; use a finite number")
        object.__setattr__(self, "weights", dict(self.weights))

    def weights_for(self, class_names: list[str] | tuple[str, ...], *, source: str = "the model") -> np.ndarray:
        """Weights in the order of ``class_names``; refuse missing or unknown classes.

        A profile without weights (``from_classes``) takes them from :data:`DEFAULT_CLASS_WEIGHTS` by class name,
        with one logged note, and refuses class names that table lacks, naming them and the fix.
        """
        if self.from_classes:
            return self._default_weights_for(tuple(class_names), source)
        missing = [c for c in class_names if c not in self.weights]
        unknown = [c for c in self.weights if c not in class_names]
        if missing:
            raise ConfigError(f"profile has no weight for class(es) {missing} of {source}; add them under [cost.weights]")
        if unknown:
            raise ConfigError(f"profile weights name class(es) {unknown} that {source} does not have "
                              f"(it has {list(class_names)}); remove or rename them")
        return np.array([self.weights[c] for c in class_names], dtype=np.float32)

    def resolved_for(self, class_names: list[str] | tuple[str, ...], *, source: str = "the model") -> "CostProfile":
        """This profile with a weight for exactly ``class_names`` (the default weights filled in where none were given)."""
        w = self.weights_for(class_names, source=source)
        if not self.from_classes:
            return self
        return CostProfile({c: float(v) for c, v in zip(class_names, w)}, self.c_unknown, self.c_min)

    def _default_weights_for(self, class_names: tuple[str, ...], source: str) -> np.ndarray:
        missing = [c for c in class_names if c not in DEFAULT_CLASS_WEIGHTS]
        if missing:
            lines = ", ".join(f"{c} = ..." for c in class_names)
            raise ConfigError(f"no cost weights for class(es) {missing} of {source}: without a `profile` only the "
                              f"classes {sorted(DEFAULT_CLASS_WEIGHTS)} have default weights; give a profile TOML "
                              f"with [cost.weights] {lines} (see docs/profiles.md)", param="profile")
        if class_names not in _noted:
            _noted.add(class_names)
            chosen = ", ".join(f"{c} {DEFAULT_CLASS_WEIGHTS[c]:g}" for c in class_names)
            log.warning(f"no cost weights in the `profile`: the default weights of the model's classes ({chosen}; "
                        f"c_unknown {self.c_unknown:g}, c_min {self.c_min:g}; see docs/profiles.md)")
        return np.array([DEFAULT_CLASS_WEIGHTS[c] for c in class_names], dtype=np.float32)


@dataclass(frozen=True)
class MobilityProfile:
    """Speed and energy as piecewise-linear functions of cost per metre; battery and reserve."""

    speed_cost: tuple[float, ...] = (1.0, 30.0, 60.0)
    speed_m_s: tuple[float, ...] = (2.0, 1.0, 0.3)
    energy_cost: tuple[float, ...] = (1.0, 60.0)
    energy_kj_per_m: tuple[float, ...] = (0.2, 1.0)
    battery_kwh: float = 2.0
    reserve: float = 0.2
    #: route share "over low-confidence ground": mean step cost within ±unknown_band × c_unknown of c_unknown
    unknown_band: float = 0.1
    #: route share "over high-cost ground": mean step cost >= high_cost_per_m
    high_cost_per_m: float = 45.0

    def __post_init__(self) -> None:
        for f in fields(self):  # NaN/inf/booleans/text fail every comparison below in their own way: refuse first
            v = getattr(self, f.name)
            if isinstance(f.default, tuple) and not isinstance(v, (tuple, list)):
                raise ConfigError(f"profile [mobility] {f.name} = {v!r}; use a list of numbers, e.g. {list(f.default)}")
            for x in (v if isinstance(v, (tuple, list)) else [v]):
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ConfigError(f"profile [mobility] {f.name} = {v!r}; use finite numbers")
        if not (0 <= self.unknown_band < 1):
            raise ConfigError(f"profile [mobility] unknown_band = {self.unknown_band}; use a share in [0, 1)")
        if not (self.high_cost_per_m > 0 and math.isfinite(self.high_cost_per_m)):
            raise ConfigError(f"profile [mobility] high_cost_per_m = {self.high_cost_per_m}; use a cost > 0")
        for xs, ys, name in ((self.speed_cost, self.speed_m_s, "speed"),
                             (self.energy_cost, self.energy_kj_per_m, "energy")):
            object.__setattr__(self, f"{name}_cost", tuple(float(x) for x in xs))
            if len(xs) != len(ys) or len(xs) < 1:
                raise ConfigError(f"profile [mobility] {name}_cost and its values differ in length ({len(xs)} vs {len(ys)})")
            if any(b <= a for a, b in zip(xs, xs[1:])):
                raise ConfigError(f"profile [mobility] {name}_cost must be strictly increasing, got {list(xs)}")
        object.__setattr__(self, "speed_m_s", tuple(float(v) for v in self.speed_m_s))
        object.__setattr__(self, "energy_kj_per_m", tuple(float(v) for v in self.energy_kj_per_m))
        if any(v <= 0 for v in self.speed_m_s):
            raise ConfigError(f"profile [mobility] speed_m_s must be > 0, got {list(self.speed_m_s)}")
        if any(v < 0 for v in self.energy_kj_per_m):
            raise ConfigError(f"profile [mobility] energy_kj_per_m must be >= 0, got {list(self.energy_kj_per_m)}")
        if not self.battery_kwh > 0:
            raise ConfigError(f"profile [mobility] battery_kwh = {self.battery_kwh}; it must be > 0")
        if not 0 <= self.reserve < 1:
            raise ConfigError(f"profile [mobility] reserve = {self.reserve}; use a share in [0, 1)")

    def speed_at(self, cost: np.ndarray) -> np.ndarray:
        return np.interp(cost, self.speed_cost, self.speed_m_s)

    def energy_per_m_at(self, cost: np.ndarray) -> np.ndarray:
        return np.interp(cost, self.energy_cost, self.energy_kj_per_m)


@dataclass(frozen=True)
class MissionProfile:
    cost: CostProfile = field(default_factory=lambda: CostProfile(weights=dict(THESIS_URBAN_WEIGHTS), from_classes=True))
    mobility: MobilityProfile = field(default_factory=MobilityProfile)
    source: str = "<defaults>"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<dict>") -> "MissionProfile":
        _reject_unknown(data, {"cost", "mobility"}, source, "top level")
        for key in ("cost", "mobility"):
            if not isinstance(data.get(key, {}), Mapping):
                raise ConfigError(f"{source}: {key} must be a table ([{key}]), got {data[key]!r}; see docs/profiles.md")
        cost = dict(data.get("cost", {}))
        _reject_unknown(cost, {"weights", "c_unknown", "c_min"}, source, "[cost]")
        mob = dict(data.get("mobility", {}))
        _reject_unknown(mob, {f.name for f in fields(MobilityProfile)}, source, "[mobility]")
        try:
            for k, v in cost.items():
                if k != "weights" and (isinstance(v, bool) or not isinstance(v, (int, float))):
                    raise ConfigError(f"profile [cost] {k} = {v!r}; use a number")
            cp = CostProfile(weights=cost.get("weights", dict(THESIS_URBAN_WEIGHTS)),
                             **{k: float(v) for k, v in cost.items() if k != "weights"},
                             from_classes="weights" not in cost)
            mp = MobilityProfile(**mob)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: invalid value ({exc}); see docs/profiles.md") from None
        return cls(cost=cp, mobility=mp, source=source)

    def with_weights(self, weights: Mapping[str, float]) -> "MissionProfile":
        return MissionProfile(cost=CostProfile(weights, self.cost.c_unknown, self.cost.c_min),
                              mobility=self.mobility, source=self.source)


def _reject_unknown(d: Mapping[str, Any], allowed: set[str], source: str, where: str) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")
