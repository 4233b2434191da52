"""``PlanConfig``: everything ``coplan.plan`` needs, with units."""
from __future__ import annotations

from dataclasses import dataclass, field

from coplan.candidates import LatticeConfig
from coplan.errors import ConfigError
from planners.refine.casadi import NLPConfig
from planners.refine.problem import RefineConfig
from planners.scoring import ScoringConfig

REFINERS = ("osqp", "casadi", "none")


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
    deadline_ms:    anytime mode: when the budget is spent before refinement, the best
                    scored candidate is returned unrefined and ``solver.fallback_reason`` says so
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

    def __post_init__(self):
        if self.refine not in REFINERS:
            raise ConfigError(f"PlanConfig.refine must be one of {REFINERS}, got {self.refine!r}")
        if self.deadline_ms is not None and self.deadline_ms <= 0:
            raise ConfigError(f"PlanConfig.deadline_ms must be positive, got {self.deadline_ms}")
        if self.obstacle_top_k < 1:
            raise ConfigError(f"PlanConfig.obstacle_top_k must be >= 1, got {self.obstacle_top_k}")
        if not 0.0 <= self.obstacle_min_probability <= 1.0:
            raise ConfigError(f"PlanConfig.obstacle_min_probability must be in [0, 1], "
                              f"got {self.obstacle_min_probability}")
        for name, cls in (("lattice", LatticeConfig), ("scoring", ScoringConfig), ("refine_config", RefineConfig),
                          ("nlp_config", NLPConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"PlanConfig.{name} must be a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
