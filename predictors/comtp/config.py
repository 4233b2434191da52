"""Configuration of the Co-MTP predictor: sizes, graph rules, loss weights and ablation variants.

Everything is a frozen dataclass; derive a changed copy with ``dataclasses.replace``.
Sizes of the time axes come from ``coplan.config.TimeConfig`` (16 history / 25 future steps
at 0.2 s); nothing else in ``predictors.comtp`` hard-codes them.

Presets::

    CoMTPConfig.paper()                      # hidden 256, 6 CTCA layers, 8 heads, 5 refinement stages
    CoMTPConfig.small()                      # hidden 64, 2 layers, 4 heads, 1 stage, 16 edges, plan in the
                                             # decoder: trains on 2 CPU cores
    CoMTPConfig.variant("vehicle_only")      # one row of the paper's ablation (small size by default)
    CoMTPConfig.variant("full", base="paper")
    cfg.variant                              # on an instance: the variant's name ("full", ...)

Ablation variants (paper, Table II), see ``VARIANTS``:

    =================== ============== =========== ======== =============
    name                agent view     raw infra   ego plan others' future
    =================== ============== =========== ======== =============
    vehicle_only        vehicle        no          no       no
    infra_only          infrastructure no          no       no
    stitch              fused          no          no       no
    stitch_full_infra   fused          yes         no       no
    ego_plan            fused          yes         yes      no
    others_future       fused          yes         no       yes
    full (Co-MTP)       fused          yes         yes      yes
    co_http             fused          no          yes      yes
    =================== ============== =========== ======== =============
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from enum import Enum

from coplan.config import TimeConfig
from coplan.errors import ConfigError


class AgentView(str, Enum):
    """Which history the ``agent`` nodes carry (one row per fused track, always).

    FUSED:          the stitched tracks (vehicle rows, gaps filled by the infrastructure).
    VEHICLE:        the fused tracks with every step the infrastructure filled masked out,
                    i.e. exactly what the vehicle saw itself (provenance VEHICLE or BOTH).
    INFRASTRUCTURE: each fused track's stitched infrastructure partner (raw infrastructure
                    states); tracks without a partner are unobserved.

    An agent the view never saw has no history tokens and is no edge source; if it is a
    target it is still predicted, in a frame at its *fused* current pose (the one leak of the
    view-restricted ablations; ``GraphBatch.observed_agent`` marks these rows so an evaluation
    can leave them out).
    """

    FUSED = "fused"
    VEHICLE = "vehicle"
    INFRASTRUCTURE = "infrastructure"


@dataclass(frozen=True)
class GraphConfig:
    """How the heterogeneous graph is built (``predictors.comtp.graph``).

    The distance gate follows the reference code: a destination agent of type ``t`` moving at
    speed ``v`` receives edges from sources within ``v * gate_horizon + gate_radius[t]``; of
    those, the ``max_in_edges`` nearest are kept per edge type.
    """

    max_in_edges: int = 32  # per destination node and edge type
    gate_horizon: float = 5.0  # [s] speed x this is added to the radius
    gate_vehicle: float = 30.0  # [m] base radius of a vehicle destination
    gate_bicycle: float = 20.0  # [m]
    gate_pedestrian: float = 10.0  # [m]
    gate_max: float = 100.0  # [m] cap on the speed-dependent radius
    future_mode: str = "top"  # others' future node from the "top" mode or the probability-weighted "mean"
    lane_gate: float = 0.0  # [m] extra radius for lane/polygon sources (0: same gate as agents)
    remaining_scale: float = 10.0  # [s] traffic-light remaining time is divided by this

    def __post_init__(self):
        if self.max_in_edges < 1:
            raise ConfigError(f"max_in_edges must be >= 1, got {self.max_in_edges}")
        if min(self.gate_vehicle, self.gate_bicycle, self.gate_pedestrian) <= 0 or self.gate_horizon < 0:
            raise ConfigError("gate radii must be > 0 m and gate_horizon >= 0 s")
        if self.gate_max < max(self.gate_vehicle, self.gate_bicycle, self.gate_pedestrian):
            raise ConfigError(f"gate_max={self.gate_max} m is below a base gate radius")
        if self.future_mode not in ("top", "mean"):
            raise ConfigError(f"future_mode must be 'top' or 'mean', got {self.future_mode!r}")
        if self.remaining_scale <= 0:
            raise ConfigError("remaining_scale must be > 0 s")


# name -> (agent_view, use_infra_nodes, use_ego_plan, use_others_future)
VARIANTS: dict[str, tuple[AgentView, bool, bool, bool]] = {
    "vehicle_only": (AgentView.VEHICLE, False, False, False),
    "infra_only": (AgentView.INFRASTRUCTURE, False, False, False),
    "stitch": (AgentView.FUSED, False, False, False),
    "stitch_full_infra": (AgentView.FUSED, True, False, False),
    "ego_plan": (AgentView.FUSED, True, True, False),
    "others_future": (AgentView.FUSED, True, False, True),
    "full": (AgentView.FUSED, True, True, True),
    "co_http": (AgentView.FUSED, False, True, True),
}
PLAN_FUSIONS = ("graph", "decoder")
# Fields added after checkpoint format 1 with the value every older config implicitly had: the
# fingerprint leaves them out at that value, so checkpoints saved before them still verify.
_IMPLICIT_BEFORE_FIELD = {"plan_fusion": "graph", "plan_patch": 1}
VARIANT_ALIASES = {"co_mtp": "full", "comtp": "full", "infrastructure_only": "infra_only"}


@dataclass(frozen=True)
class CoMTPConfig:
    """Sizes and switches of one Co-MTP model.

    Model sizes:
        hidden            node/edge feature width D
        num_layers        CTCA fusion layers
        num_heads         heads of every multi-head attention (hidden must divide)
        temporal_layers   masked self-attention layers of the temporal encoders (paper: 2)
        num_modes         K
        decoder_layers    cross-attention layers of the decoder (paper/reference: 2)
        mode_attention_repeats  times the (shared-weight) mode self-attention is applied (2)
        refine_stages     CNN refinement stages after the initial regression (reference: 5)
        refine_channels   channels of the refinement CNN
        refine_dilations  one dilated residual block per entry (reference: (1, 2, 5, 1))
        dropout           in attention/FFN outputs (0 in the small preset)
        map_point_stride  the map PointNet reads every s-th of the W points (both ends kept when
                          (W-1) % s == 0); the per-point work dominates the CPU cost of training,
                          and 2 m spacing on 20 m segments loses little (small: 2, paper: 1)
    Switches (set by ``variant``):
        agent_view, use_infra_nodes, use_ego_plan, use_others_future
        use_agent2lane    lanes also receive agent edges; makes lanes candidate-dependent, so
                          conditioned prediction must rerun the lane updates per candidate
        use_lights        fold GRU-encoded traffic-light sequences into lane features
        plan_fusion       where the ego plan enters (with ``use_ego_plan``):
                          "graph"   (paper) a future node with plan2agent edges into the CTCA
                                    layers, so every candidate reruns the agents' fusion;
                          "decoder" the plan's F states, expressed in each target's frame, are
                                    tokens the decoder's mode queries cross-attend to; the CTCA
                                    layers run once for all candidates and only targets the plan
                                    passes near (the plan2agent gate) are decoded per candidate
        plan_patch        plan_fusion="decoder": p consecutive plan states make one token, so a
                          candidate is F/p tokens (5: five 1 s patches of 5 states each)
    Loss:
        cls_weight, reg_weight  0.1 and 10 (paper)
        wta_metric        how the winner mode is picked on the last stage: "smooth_l1" (the
                          paper's k_n: mean smooth-L1 over valid steps), "ade" or "fde"
    """

    hidden: int = 64
    num_layers: int = 2
    num_heads: int = 4
    temporal_layers: int = 2
    num_modes: int = 6
    decoder_layers: int = 2
    mode_attention_repeats: int = 2
    refine_stages: int = 1
    refine_channels: int = 32
    refine_dilations: tuple[int, ...] = (1, 2)
    dropout: float = 0.0
    map_point_stride: int = 2
    variant: str = "full"
    agent_view: AgentView = AgentView.FUSED
    use_infra_nodes: bool = True
    use_ego_plan: bool = True
    use_others_future: bool = True
    use_agent2lane: bool = False
    use_lights: bool = True
    plan_fusion: str = "graph"
    plan_patch: int = 1
    cls_weight: float = 0.1
    reg_weight: float = 10.0
    wta_metric: str = "smooth_l1"
    time: TimeConfig = field(default_factory=TimeConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)

    def __post_init__(self):
        if self.hidden < 8 or self.hidden % self.num_heads:
            raise ConfigError(f"hidden={self.hidden} must be >= 8 and divisible by num_heads={self.num_heads}")
        for name in ("num_layers", "temporal_layers", "num_modes", "decoder_layers", "mode_attention_repeats"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.refine_stages < 0:
            raise ConfigError(f"refine_stages must be >= 0, got {self.refine_stages}")
        if self.refine_stages and (self.refine_channels < 4 or not self.refine_dilations
                                   or min(self.refine_dilations) < 1):
            raise ConfigError("refinement needs refine_channels >= 4 and positive refine_dilations")
        if self.map_point_stride < 1:
            raise ConfigError(f"map_point_stride must be >= 1, got {self.map_point_stride}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.wta_metric not in ("smooth_l1", "ade", "fde"):
            raise ConfigError(f"wta_metric must be 'smooth_l1', 'ade' or 'fde', got {self.wta_metric!r}")
        if self.plan_fusion not in PLAN_FUSIONS:
            raise ConfigError(f"plan_fusion must be one of {PLAN_FUSIONS}, got {self.plan_fusion!r}")
        if (not isinstance(self.plan_patch, int) or isinstance(self.plan_patch, bool) or self.plan_patch < 1
                or self.future_steps % self.plan_patch):
            raise ConfigError(f"plan_patch must be an int >= 1 that divides future_steps={self.future_steps}, "
                              f"got {self.plan_patch!r}")
        if not isinstance(self.agent_view, AgentView):
            object.__setattr__(self, "agent_view", AgentView(self.agent_view))
        object.__setattr__(self, "refine_dilations", tuple(int(d) for d in self.refine_dilations))

    # ------------------------------------------------------------------ derived sizes
    @property
    def history_steps(self) -> int:
        return self.time.history_steps

    @property
    def future_steps(self) -> int:
        return self.time.future_steps

    @property
    def dt(self) -> float:
        return self.time.dt

    @property
    def plan_in_decoder(self) -> bool:
        """The ego plan is read by the decoder (``plan_fusion="decoder"``), not a graph node."""
        return self.use_ego_plan and self.plan_fusion == "decoder"

    @property
    def plan_tokens(self) -> int:
        """Decoder tokens per candidate plan: ``future_steps / plan_patch`` (small preset: 25 / 5 = 5)."""
        return self.future_steps // self.plan_patch

    # ------------------------------------------------------------------------ presets
    @classmethod
    def small(cls, **overrides) -> "CoMTPConfig":
        """hidden 64, 2 layers, 4 heads, 1 refinement stage of 2 dilated blocks, map points at stride 2,
        at most 16 in-edges per node and edge type, the plan read by the decoder (CPU).

        The in-edges dominate the cost on SUMO intersections (~36 agents and ~270 lane segments
        per scene): 32 -> 16 halves a training step (2.25 -> 1.14 s for 16 four-way scenes on one
        core), and the 16 nearest sources of each type still cover a vehicle's surroundings.
        ``plan_fusion="decoder"``: a planner conditions on tens to hundreds of candidates per call, and
        with the plan in the graph each one reruns the agents' CTCA layers.
        """
        return dataclasses.replace(cls(graph=GraphConfig(max_in_edges=16), plan_fusion="decoder"), **overrides)

    @classmethod
    def paper(cls, **overrides) -> "CoMTPConfig":
        """The paper's size: hidden 256, 6 layers, 8 heads, 5 refinement stages of 4 blocks (1, 2, 5, 1)."""
        base = cls(hidden=256, num_layers=6, num_heads=8, refine_stages=5, refine_channels=128,
                   refine_dilations=(1, 2, 5, 1), dropout=0.1, use_agent2lane=True, map_point_stride=1)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def _preset_variant(cls, name: str, base: "CoMTPConfig | str" = "small", **overrides) -> "CoMTPConfig":
        name = VARIANT_ALIASES.get(name, name)
        if name not in VARIANTS:
            raise ConfigError(f"unknown Co-MTP variant {name!r}; expected one of {sorted(VARIANTS)}")
        if isinstance(base, str):
            if base not in ("small", "paper"):
                raise ConfigError(f"base must be 'small', 'paper' or a CoMTPConfig, got {base!r}")
            base = getattr(cls, base)()
        view, infra, plan, future = VARIANTS[name]
        return dataclasses.replace(base, variant=name, agent_view=view, use_infra_nodes=infra,
                                   use_ego_plan=plan, use_others_future=future, **overrides)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-ready dict (enums as their values); ``from_dict`` inverts it."""
        d = dataclasses.asdict(self)
        d["agent_view"] = self.agent_view.value
        d["refine_dilations"] = list(self.refine_dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CoMTPConfig":
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown CoMTPConfig fields {unknown}")
        if "time" in d and isinstance(d["time"], dict):
            d["time"] = TimeConfig(**d["time"])
        if "graph" in d and isinstance(d["graph"], dict):
            d["graph"] = GraphConfig(**d["graph"])
        if "refine_dilations" in d:
            d["refine_dilations"] = tuple(d["refine_dilations"])
        return cls(**d)

    def fingerprint(self) -> str:
        """Stable 16-hex-digit hash of every field (for checkpoint compatibility checks)."""
        d = {k: v for k, v in self.to_dict().items() if _IMPLICIT_BEFORE_FIELD.get(k, object()) != v}
        blob = json.dumps(d, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


class _VariantAccessor:
    """``CoMTPConfig.variant(name, base="small", **overrides)`` on the class, the name on an instance.

    The dataclass field ``variant`` (a str) lives in each instance's ``__dict__``, which shadows
    this non-data descriptor on instance access; on the class the preset factory is returned.
    """

    def __get__(self, obj, owner):
        if obj is not None:  # only reached if the field is missing from the instance dict
            return obj.__dict__.get("variant", "full")
        return owner._preset_variant


# Installed after the dataclass is built, so the field's default ("full") is already captured
# by the generated __init__.
CoMTPConfig.variant = _VariantAccessor()
