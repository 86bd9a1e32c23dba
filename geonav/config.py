"""Mission profiles: frozen, self-validating configuration (read from TOML by :func:`geonav.io.profiles.load_profile`).

A profile holds everything a mission planner tunes without re-classifying: class weights, the cost of
unknown ground, the cost floor, and the robot's mobility (speed and energy per metre as functions of
cost, battery capacity and reserve).

Example ``mission.toml``::

    [cost]
    c_unknown = 30.0
    c_min = 1.0
    risk = 0.0               # λ: cost + λ·σ[cost] (risk-averse; 0 = the expected cost)
    [cost.weights]
    building = 30.0
    road = -30.0
    grass = -20.0
    debris = 20.0
    [cost.hazards]           # impassable where the class's probability is >= its limit
    building = 0.35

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

import dataclasses

import logging
import math
import os
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from geonav.errors import ConfigError

__all__ = ["CostProfile", "MobilityProfile", "MissionProfile", "THESIS_URBAN_WEIGHTS", "THESIS_FEN_WEIGHTS",
           "check_risk", "DEFAULT_CLASS_WEIGHTS"]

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
    """Cost = max(E[c] + risk * sd[c] + c_unknown, c_min) per metre, E[c] = sum_k p_k * w_k; impassable
    where a hazard class's probability is at or above its limit (see :mod:`geonav.core.cost`).

    ``risk`` (λ >= 0, default 0: today's expected cost) and ``hazards`` (class name -> probability limit
    in (0, 1], default none) are optional."""

    weights: Mapping[str, float]
    c_unknown: float = 30.0
    c_min: float = 1.0
    risk: float = 0.0
    hazards: Mapping[str, float] = field(default_factory=dict)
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
        check_risk(self.risk, what="profile [cost] risk")
        if not isinstance(self.hazards, Mapping):
            raise ConfigError(f"profile [cost.hazards] must be a table of class = probability limit, got "
                              f"{self.hazards!r}; e.g. building = 0.35")
        for k, v in self.hazards.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v <= 1):
                raise ConfigError(f"profile [cost.hazards] limit for class {k!r} is {v!r}; use a probability "
                                  "in (0, 1], e.g. 0.35 (pixels at or above it are impassable)")
        object.__setattr__(self, "weights", dict(self.weights))
        object.__setattr__(self, "hazards", {str(k): float(v) for k, v in self.hazards.items()})
        object.__setattr__(self, "risk", float(self.risk))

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
        return CostProfile({c: float(v) for c, v in zip(class_names, w)}, self.c_unknown, self.c_min, self.risk,
                           dict(self.hazards))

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

    def hazard_limits_for(self, class_names: list[str] | tuple[str, ...], *, source: str = "the model") -> np.ndarray:
        """Probability limit per class in the order of ``class_names`` (``inf``: not a hazard); refuse a
        hazard class that ``class_names`` lacks."""
        unknown = [c for c in self.hazards if c not in class_names]
        if unknown:
            raise ConfigError(f"profile [cost.hazards] names class(es) {unknown} that {source} does not have "
                              f"(it has {list(class_names)}); remove or rename them", param="hazards")
        return np.array([self.hazards.get(c, math.inf) for c in class_names], dtype=np.float64)

    def with_risk(self, risk: float | None) -> "CostProfile":
        """This profile with another risk λ (None: unchanged)."""
        if risk is None:
            return self
        check_risk(risk, what="`risk`", error=ConfigError)
        return dataclasses.replace(self, risk=float(risk), hazards=dict(self.hazards))


def check_risk(risk, *, what: str = "`risk`", error=None) -> float:
    """Refuse a risk λ that is not a finite number >= 0 (``error``: the exception class, default ConfigError)."""
    err = error or ConfigError
    if isinstance(risk, bool) or not isinstance(risk, (int, float)) or not math.isfinite(risk) or risk < 0:
        raise err(f"{what} = {risk!r}; use a number >= 0 (0: the expected cost; 1: add one standard deviation "
                  "of the cost)", param="risk")
    return float(risk)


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
        _reject_unknown(cost, {"weights", "c_unknown", "c_min", "risk", "hazards"}, source, "[cost]")
        mob = dict(data.get("mobility", {}))
        _reject_unknown(mob, {f.name for f in fields(MobilityProfile)}, source, "[mobility]")
        try:
            for k, v in cost.items():
                if k not in ("weights", "hazards") and (isinstance(v, bool) or not isinstance(v, (int, float))):
                    raise ConfigError(f"profile [cost] {k} = {v!r}; use a number")
            cp = CostProfile(weights=cost.get("weights", dict(THESIS_URBAN_WEIGHTS)),
                             hazards=cost.get("hazards", {}),
                             **{k: float(v) for k, v in cost.items() if k not in ("weights", "hazards")},
                             from_classes="weights" not in cost)
            mp = MobilityProfile(**mob)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: invalid value ({exc}); see docs/profiles.md") from None
        return cls(cost=cp, mobility=mp, source=source)

    def with_weights(self, weights: Mapping[str, float]) -> "MissionProfile":
        return MissionProfile(cost=CostProfile(weights, self.cost.c_unknown, self.cost.c_min, self.cost.risk,
                                               dict(self.cost.hazards)),
                              mobility=self.mobility, source=self.source)


def _reject_unknown(d: Mapping[str, Any], allowed: set[str], source: str, where: str) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")
