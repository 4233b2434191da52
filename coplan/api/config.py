"""``PlanConfig``: everything ``coplan.plan`` needs, with units."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from coplan.candidates import LatticeConfig
from coplan.errors import ConfigError
from planners.refine.casadi import NLPConfig
from planners.refine.problem import RefineConfig
from coplan.sim.sensors import VehicleSensorConfig
from planners.safety import SafetyConfig
from planners.scoring import ScoringConfig

REFINERS = ("osqp", "casadi", "none")


@dataclass(frozen=True)
class CreepConfig:
    """Creeping instead of holding when every candidate is gated (``coplan.api.creep``).

    enabled:  creep on (False: the emergency stop or the standstill holds the ego, as before)
    speed:    [m/s] top speed of a creep (about: the quintic stops peak at it from rest)
    distance: [m] a creep plan advances at most this far (towards its target), then stops
    trigger_progress: [m] an ego slower than ``speed`` whose chosen candidate gains less than this
              along the route (it would stand) is offered creeps too, as is the emergency fallback
    """

    enabled: bool = True
    speed: float = 2.0  # [m/s]
    distance: float = 10.0  # [m]
    trigger_progress: float = 0.5  # [m]

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"CreepConfig.enabled must be a bool, got {self.enabled!r}")
        if not (isinstance(self.speed, (int, float)) and 0.0 < self.speed <= 3.0):
            raise ConfigError(f"CreepConfig.speed must be in (0, 3] m/s (a creep is slow), got {self.speed!r}")
        for name in ("distance", "trigger_progress"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"CreepConfig.{name} must be a finite number > 0 [m], got {value!r}")


@dataclass(frozen=True)
class PlanConfig:
    """Everything ``plan`` needs, with units.

    lattice:        candidate lattice (terminal offsets x speeds x horizons, limits); the
                    candidate count C follows from it: ``LatticeConfig.compact()`` (C <= 31),
                    ``LatticeConfig.standard()`` (C <= 127), the default (~200-260)
    scoring:        gate thresholds and metric weights
    refine:         "osqp" (QP, warm-started), "casadi" (kinematic-bicycle NLP) or "none"
    refine_config:  the QP's weights, tolerances and limits (``refine="osqp"`` and the
                    differentiable path)
    nlp_config:     the NLP's weights, tolerances and limits (``refine="casadi"``)
    route_lookahead: [m] route length ahead of the ego
    obstacle_top_k: modes per predicted agent handed to the refiner as obstacles
    obstacle_min_probability: [-] modes less likely than this are not obstacles
    deadline_ms:    [ms] budget of the whole call: the prediction stage conditions fewer candidates,
                    then only the prior, when the predictor would not fit (``coplan.api.prediction``,
                    ``PlanResult.prediction_info.degraded``); when the budget is spent before
                    refinement, the best scored candidate is returned unrefined and
                    ``solver.fallback_reason`` says so
    refined_candidates: with a predictor that drafts (Co-MTP: its decoder without the refinement
                    CNN), every candidate is ranked on the draft and this many best are predicted
                    again in full before the choice; 0: every candidate in full
    conditioned_candidates: two-stage scoring for large lattices: None conditions the predictor on
                    every candidate; M ranks every candidate on the prior (constant velocity) and
                    conditions the predictor on the M best plus the emergency stop, the only ones
                    that can then be chosen
    safety:         the safety layer (``planners.safety``): kinematic envelope and occluded conflict
                    zones, default on; ``SafetyConfig.off()``: the prediction alone gates (the
                    following rule of ``ScoringConfig.following`` stays)
    sensor:         the ego's vehicle sensor (``coplan.sim.sensors.VehicleSensorConfig``: range,
                    mount height, visible fraction) that the safety layer's occluded conflict zones
                    are sighted with (``coplan.api.VehicleSight``)
    creep:          ``CreepConfig``: when every candidate is gated, creep slowly towards the stop
                    line / the edge of the conflict instead of holding (``coplan.api.creep``)
    hysteresis_margin: [-] with ``plan(..., previous=...)`` the candidate closest to the previous
                    plan's continuation is kept unless another's total score is higher by more than
                    this (totals are in [0, 1]); 0 always takes the best
    hysteresis_max_offset: [m] a previous plan whose position now is farther than this from the ego
                    (another episode, a jump) is ignored
    """

    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    refine: str = "osqp"
    refine_config: RefineConfig = field(default_factory=RefineConfig)
    nlp_config: NLPConfig = field(default_factory=NLPConfig)
    route_lookahead: float = 100.0  # [m]
    obstacle_top_k: int = 2
    obstacle_min_probability: float = 0.05  # [-]
    deadline_ms: float | None = None  # [ms]
    refined_candidates: int = 3
    conditioned_candidates: int | None = None
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sensor: VehicleSensorConfig = field(default_factory=VehicleSensorConfig)
    creep: CreepConfig = field(default_factory=CreepConfig)
    hysteresis_margin: float = 0.05  # [-]
    hysteresis_max_offset: float = 2.0  # [m]

    def __post_init__(self):
        if self.refine not in REFINERS:
            raise ConfigError(f"PlanConfig.refine must be one of {REFINERS}, got {self.refine!r}")
        if self.deadline_ms is not None and not (isinstance(self.deadline_ms, (int, float))
                                                 and math.isfinite(self.deadline_ms) and self.deadline_ms > 0):
            raise ConfigError(f"PlanConfig.deadline_ms must be a finite number > 0 [ms] or None, got {self.deadline_ms!r}")
        if isinstance(self.refined_candidates, bool) or not isinstance(self.refined_candidates, int) \
                or self.refined_candidates < 0:
            raise ConfigError(f"PlanConfig.refined_candidates must be an int >= 0, got {self.refined_candidates!r}")
        if self.conditioned_candidates is not None and (isinstance(self.conditioned_candidates, bool) or not
                                                        isinstance(self.conditioned_candidates, int)
                                                        or self.conditioned_candidates < 1):
            raise ConfigError(f"PlanConfig.conditioned_candidates must be None or an int >= 1, "
                              f"got {self.conditioned_candidates!r}")
        if self.obstacle_top_k < 1:
            raise ConfigError(f"PlanConfig.obstacle_top_k must be >= 1, got {self.obstacle_top_k}")
        if not 0.0 <= self.obstacle_min_probability <= 1.0:
            raise ConfigError(f"PlanConfig.obstacle_min_probability must be in [0, 1], "
                              f"got {self.obstacle_min_probability}")
        for name in ("hysteresis_margin", "hysteresis_max_offset"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"PlanConfig.{name} must be a finite number >= 0, got {value!r}")
        for name, cls in (("lattice", LatticeConfig), ("scoring", ScoringConfig), ("refine_config", RefineConfig),
                          ("nlp_config", NLPConfig), ("safety", SafetyConfig), ("sensor", VehicleSensorConfig),
                          ("creep", CreepConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"PlanConfig.{name} must be a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
