"""SUMO traffic runs: demand, per-driver behaviour, in-process simulation, ground truth, scenes.

A run writes one SUMO routes file (every road user with its own sampled vType), starts
SUMO in-process through ``libsumo``, steps it at 0.1 s and records every vehicle and person
into a ``coplan.sim.truth.GroundTruth``; ``cut_scenes`` then cuts the long run into 10 s
scenes, each with its own AV and a TARGET_AGENT whose path conflicts with the AV's::

    import numpy as np
    from coplan.sim.networks import resolve_network
    from coplan.sim.traffic import DemandConfig, cut_scenes, run_traffic

    net = resolve_network("signalised_4way", "out/nets")
    truth = run_traffic(net, 600.0, demand=DemandConfig(vehicle_rate=450.0), seed=7, warmup=60.0)
    scenes = cut_scenes(truth, 10.0, rng=np.random.default_rng(7), min_agents=5)
    scenes[0].truth, scenes[0].ego_id, scenes[0].target_id, scenes[0].tags

**Demand** (``DemandConfig``). Every *arm* of the net (a fringe node where the road ends,
with the edges up to the first intersection) gets its own Poisson arrivals of vehicles
(class drawn from the car/van/truck/bus mix), bicycles and pedestrians. Vehicle routes are
SUMO shortest paths from the arm's entry edge to an exit edge of another arm: in "random"
mode the exit is uniform over the reachable ones (left, straight and right turns alike);
in "flow" mode it is drawn with the given (left, straight, right) turning ratios,
renormalised over the turns an arm has. The turn of a route is its heading change from the
entry edge to the exit edge (> 45 deg left, < -45 deg right, else straight; U-turns are
never generated). Pedestrians walk from a random spot on a sidewalk of their arm to a
random spot on a sidewalk of another arm; SUMO routes them over the walking areas and
crossings. Bicycles use bicycle lanes where the net has them, else the road.

**Drivers** (``DriverConfig``). Every generated road user gets its own vType in the routes
file (id ``t_{agent id}``) holding parameters sampled from truncated normal distributions
with the run's seeded numpy generator: IDM car following (accel, decel, tau, minGap,
delta), speedFactor (with ``speedDev=0``, so SUMO does not draw a second one),
impatience, and the junction-model gap parameters (jmTimegapMinor, jmCrossingGap,
jmDriveAfterRedTime, jmIgnoreFoeProb/jmIgnoreFoeSpeed). ``accel``, ``decel`` and
``minGap`` are the passenger-car values; vans, trucks, buses and bicycles scale them with
the class factors of ``AGENT_CLASSES``. IDM has no dawdling, so ``sigma`` and
``jmSigmaMinor`` are written only with ``car_follow_model="Krauss"``. Writing vTypes into
the file (rather than ``vehicletype.copy`` + setters after departure) keeps a run a pure
function of (net, config, seed), costs nothing per step, and makes the state saved by
``libsumo.simulation.saveState`` complete.

**Recording.** After each 0.1 s step the new vehicles/persons are subscribed
(``vehicle.subscribe`` / ``person.subscribe``: 3-D position, angle, speed) and one
``getAllSubscriptionResults`` call per domain gives every state; the per-step Python work
is one tuple per road user. SUMO reports the *front-bumper centre* of a vehicle (and the
front of a person) and an angle in degrees clockwise from north; the ground truth holds
the *box centre* ``front - (cos h, sin h) * length / 2`` with the heading
``h = wrap(pi/2 - radians(angle))`` [rad, counter-clockwise from east] and the velocity
``speed * (cos h, sin h)``; ``z`` is the box-centre height (ground elevation + height/2).
SUMO's vehicle angle is the direction from the back to the front bumper, so the centre is
exactly the middle of the two (on the polyline lanes inside a junction the centre's motion
and that chord differ by a few degrees). Lane changes last
``SumoConfig.lanechange_duration`` so that tracks do not jump sideways by a lane width in
one step (a car changing lanes while nearly stopped is drawn at an angle to its lane, as
SUMO draws it). Collisions are SUMO's (``simulation.getCollisions``, physical overlaps
only, junctions included); each is recorded once, at its first frame.

**SUMO options** (``SumoConfig``): 0.1 s steps, no jam teleports (``--time-to-teleport
-1``, tracks stay continuous) but ``--ignore-junction-blocker 20`` so that the rare
junction deadlock dissolves, the striping pedestrian model, ``--collision.action warn``,
all routes loaded at the start (``--route-steps -1``) and SUMO's warnings routed to the
debug log.

**One simulation per process.** libsumo holds a single global simulation; ``SumoSession``
(a context manager) is the only way this module starts one, refuses to start a second one
while the first runs, and always calls ``libsumo.close()``, also after an error. Run
parallel simulations in worker processes.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import tempfile
import xml.sax.saxutils as saxutils
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplan.data.checks import check_seed, check_time, is_finite_number
from coplan.errors import ConfigError, CoplanError
from coplan.geometry import points_in_polygon, wrap_angle
from coplan.sim.networks import NETWORKS, NetworkFiles, resolve_network
from coplan.sim.truth import GroundTruth
from coplan.types import AgentType, LightColor, SubType, Tag

log = logging.getLogger(__name__)

__all__ = [
    "SUMO_INSTALL_HINT", "import_libsumo", "TruncNormal", "AgentClass", "AGENT_CLASSES",
    "DemandConfig", "DriverConfig", "SumoConfig", "NetInfo", "net_info", "EgoSpec", "DemandEntry",
    "build_demand", "write_routes", "scripted_vtype", "LightStates", "TrafficRecord", "SumoSession",
    "prepare_run", "record_traffic", "run_traffic", "ConflictConfig", "in_junction", "path_conflict",
    "find_conflicts", "SceneCut", "cut_scenes",
]

SUMO_INSTALL_HINT = "pip install eclipse-sumo libsumo"


def import_libsumo():
    """The ``libsumo`` module; CoplanError naming the packages to install when it is missing."""
    try:
        import libsumo
    except ImportError as exc:
        raise CoplanError(f"SUMO's in-process API libsumo cannot be imported ({exc}); "
                          f"{SUMO_INSTALL_HINT}") from exc
    return libsumo


def _import_sumolib():
    try:
        import sumolib
    except ImportError as exc:
        raise CoplanError(f"sumolib cannot be imported ({exc}); {SUMO_INSTALL_HINT} sumolib") from exc
    return sumolib


# ------------------------------------------------------------------ distributions
@dataclass(frozen=True)
class TruncNormal:
    """Normal distribution N(mean, std^2) truncated to [low, high] (by rejection).

    ``std = 0`` gives the constant ``mean`` (which must then lie in [low, high]).
    """

    mean: float
    std: float = 0.0
    low: float = -math.inf
    high: float = math.inf

    def __post_init__(self):
        if not is_finite_number(self.mean) or not is_finite_number(self.std) or self.std < 0:
            raise ConfigError(f"TruncNormal: expected a finite mean and std >= 0, got mean={self.mean!r}, "
                              f"std={self.std!r}")
        if not (isinstance(self.low, (int, float)) and isinstance(self.high, (int, float))) \
                or math.isnan(self.low) or math.isnan(self.high) or self.low > self.high:
            raise ConfigError(f"TruncNormal: expected low <= high, got low={self.low!r}, high={self.high!r}")
        if not self.low <= self.mean <= self.high:
            raise ConfigError(f"TruncNormal: mean {self.mean} lies outside [{self.low}, {self.high}]")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """[n] float64 draws."""
        if self.std == 0.0 or self.low == self.high:
            return np.full(n, float(self.mean))
        out = rng.normal(self.mean, self.std, n)
        for _ in range(100):
            bad = (out < self.low) | (out > self.high)
            if not bad.any():
                return out
            out[bad] = rng.normal(self.mean, self.std, int(bad.sum()))
        return np.clip(out, self.low, self.high)  # only for a window far in a tail

    def check(self, owner: str, name: str, low: float, high: float = math.inf,
              low_open: bool = False) -> None:
        """ConfigError unless every value this distribution can take lies in the range."""
        ok_low = self.low > low if low_open else self.low >= low
        if not (ok_low and self.high <= high) and not (self.std == 0 and
                                                       (self.mean > low if low_open else self.mean >= low)
                                                       and self.mean <= high):
            bracket = "(" if low_open else "["
            raise ConfigError(f"{owner}.{name}: expected values in {bracket}{low:g}, {high:g}], got "
                              f"{self}")


# ---------------------------------------------------------------- agent classes
@dataclass(frozen=True)
class AgentClass:
    """A road-user class: SUMO vClass, box size and how its driver parameters scale.

    ``accel_scale``, ``decel_scale`` and ``min_gap_scale`` multiply the passenger-car
    values sampled from ``DriverConfig``.
    """

    name: str
    vclass: str
    length: float  # [m]
    width: float  # [m]
    height: float  # [m]
    max_speed: float  # [m/s] vehicle limit (the road limit times speedFactor usually binds first)
    agent_type: AgentType
    sub_type: SubType
    accel_scale: float = 1.0
    decel_scale: float = 1.0
    min_gap_scale: float = 1.0
    gui_shape: str = "passenger"


AGENT_CLASSES: dict[str, AgentClass] = {
    # a mid-size car (about a VW Golf / Toyota Corolla)
    "car": AgentClass("car", "passenger", 4.6, 1.85, 1.5, 50.0, AgentType.VEHICLE, SubType.CAR),
    # a panel van (about a Mercedes Sprinter)
    "van": AgentClass("van", "delivery", 5.9, 2.0, 2.5, 40.0, AgentType.VEHICLE, SubType.VAN,
                      accel_scale=0.75, decel_scale=0.9, gui_shape="delivery"),
    # a rigid two-axle lorry
    "truck": AgentClass("truck", "truck", 9.0, 2.5, 3.5, 25.0, AgentType.VEHICLE, SubType.TRUCK,
                        accel_scale=0.45, decel_scale=0.8, min_gap_scale=1.1, gui_shape="truck"),
    # a 12 m city bus
    "bus": AgentClass("bus", "bus", 12.0, 2.55, 3.2, 25.0, AgentType.VEHICLE, SubType.BUS,
                      accel_scale=0.45, decel_scale=0.8, min_gap_scale=1.1, gui_shape="bus"),
    "bicycle": AgentClass("bicycle", "bicycle", 1.8, 0.65, 1.7, 8.0, AgentType.BICYCLE, SubType.CYCLIST,
                          accel_scale=0.45, decel_scale=0.75, min_gap_scale=0.4, gui_shape="bicycle"),
    "pedestrian": AgentClass("pedestrian", "pedestrian", 0.3, 0.5, 1.75, 2.5, AgentType.PEDESTRIAN,
                             SubType.PEDESTRIAN, gui_shape="pedestrian"),
}
_VEHICLE_KINDS = ("car", "van", "truck", "bus")

# SUMO vClass -> (type, sub_type) for road users that were not generated here
_VCLASS_TYPES: dict[str, tuple[AgentType, SubType]] = {
    "passenger": (AgentType.VEHICLE, SubType.CAR), "private": (AgentType.VEHICLE, SubType.CAR),
    "taxi": (AgentType.VEHICLE, SubType.CAR), "evehicle": (AgentType.VEHICLE, SubType.CAR),
    "emergency": (AgentType.VEHICLE, SubType.CAR), "authority": (AgentType.VEHICLE, SubType.CAR),
    "delivery": (AgentType.VEHICLE, SubType.VAN),
    "truck": (AgentType.VEHICLE, SubType.TRUCK), "trailer": (AgentType.VEHICLE, SubType.TRUCK),
    "bus": (AgentType.VEHICLE, SubType.BUS), "coach": (AgentType.VEHICLE, SubType.BUS),
    "bicycle": (AgentType.BICYCLE, SubType.CYCLIST), "moped": (AgentType.BICYCLE, SubType.MOTORCYCLIST),
    "motorcycle": (AgentType.BICYCLE, SubType.MOTORCYCLIST),
    "pedestrian": (AgentType.PEDESTRIAN, SubType.PEDESTRIAN),
}


# ----------------------------------------------------------------------- configs
_ROUTE_MODES = ("random", "flow")


@dataclass(frozen=True)
class DemandConfig:
    """Who enters the net, and where they go (rates are per arm: per fringe node of the net).

    The class shares are relative weights (normalised); ``turning_ratios`` is
    (left, straight, right), used in "flow" mode only. ``seed`` None samples the demand
    from the run's seed; an int fixes the demand whatever the run's seed (which then
    varies only the drivers and SUMO's own randomness).
    """

    vehicle_rate: float = 450.0  # [veh/h] motor vehicles entering per arm
    car_share: float = 0.80  # [-]
    van_share: float = 0.10  # [-]
    truck_share: float = 0.05  # [-]
    bus_share: float = 0.05  # [-]
    bicycle_rate: float = 40.0  # [bicycles/h] per arm
    pedestrian_rate: float = 80.0  # [persons/h] starting per arm
    walking_speed: TruncNormal = TruncNormal(1.35, 0.2, 0.8, 1.9)  # [m/s] desired walking speed
    cycling_speed: TruncNormal = TruncNormal(5.0, 0.8, 3.0, 7.5)  # [m/s] desired cycling speed
    route_mode: str = "random"  # "random" | "flow"
    turning_ratios: tuple[float, float, float] = (0.25, 0.5, 0.25)  # [-] left, straight, right
    seed: int | None = None
    arm_vehicle_scale: tuple[tuple[str, float], ...] = ()  # (fringe node id, factor): that arm's vehicles
    #   enter at vehicle_rate x factor (e.g. (("N_end", 0.2), ("S_end", 0.2)): a busy major road)

    def __post_init__(self):
        for name in ("vehicle_rate", "bicycle_rate", "pedestrian_rate"):
            v = getattr(self, name)
            if not is_finite_number(v) or v < 0 or v > 20000:
                raise ConfigError(f"DemandConfig.{name}: expected a rate in [0, 20000] per hour, got {v!r}")
        shares = self.class_shares
        if any(not is_finite_number(s) or s < 0 for s in shares.values()) or sum(shares.values()) <= 0:
            raise ConfigError(f"DemandConfig: class shares must be >= 0 and not all 0, got {shares}")
        if self.route_mode not in _ROUTE_MODES:
            raise ConfigError(f"DemandConfig.route_mode: expected one of {_ROUTE_MODES}, got {self.route_mode!r}")
        tr = tuple(self.turning_ratios)
        if len(tr) != 3 or any(not is_finite_number(r) or r < 0 for r in tr) or sum(tr) <= 0:
            raise ConfigError(f"DemandConfig.turning_ratios: expected 3 ratios (left, straight, right) "
                              f">= 0, not all 0, got {self.turning_ratios!r}")
        for name in ("walking_speed", "cycling_speed"):
            d = getattr(self, name)
            if not isinstance(d, TruncNormal):
                raise ConfigError(f"DemandConfig.{name}: expected a TruncNormal, got {type(d).__name__}")
        self.walking_speed.check("DemandConfig", "walking_speed", 0.1, 5.0)
        self.cycling_speed.check("DemandConfig", "cycling_speed", 0.5, 15.0)
        if self.seed is not None and (not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0):
            raise ConfigError(f"DemandConfig.seed: expected None or an int >= 0, got {self.seed!r}")
        scale = tuple(tuple(x) for x in self.arm_vehicle_scale)
        if any(len(x) != 2 or not isinstance(x[0], str) or not is_finite_number(x[1]) or x[1] < 0 for x in scale):
            raise ConfigError(f"DemandConfig.arm_vehicle_scale: expected (fringe node id, factor >= 0) pairs, "
                              f"got {self.arm_vehicle_scale!r}")
        object.__setattr__(self, "arm_vehicle_scale", scale)

    @property
    def class_shares(self) -> dict[str, float]:
        return {"car": self.car_share, "van": self.van_share, "truck": self.truck_share, "bus": self.bus_share}


_CF_MODELS = ("IDM", "Krauss")


@dataclass(frozen=True)
class DriverConfig:
    """Distributions of the per-driver parameters (one draw per road user; see the module doc).

    accel/decel/min_gap are passenger-car values, scaled per class by ``AGENT_CLASSES``.
    """

    car_follow_model: str = "IDM"  # "IDM" | "Krauss"
    accel: TruncNormal = TruncNormal(2.6, 0.4, 1.5, 3.6)  # [m/s^2] maximum acceleration
    decel: TruncNormal = TruncNormal(4.0, 0.5, 2.5, 5.0)  # [m/s^2] comfortable deceleration
    tau: TruncNormal = TruncNormal(1.2, 0.25, 0.6, 2.0)  # [s] desired time headway
    min_gap: TruncNormal = TruncNormal(2.5, 0.5, 1.0, 4.0)  # [m] standstill gap
    delta: TruncNormal = TruncNormal(4.0, 0.3, 3.0, 5.0)  # [-] IDM acceleration exponent
    speed_factor: TruncNormal = TruncNormal(1.0, 0.1, 0.8, 1.25)  # [-] desired speed / speed limit
    impatience: TruncNormal = TruncNormal(0.2, 0.2, 0.0, 0.8)  # [-] willingness to impede priority traffic
    jm_timegap_minor: TruncNormal = TruncNormal(1.0, 0.3, 0.4, 2.0)  # [s] gap ahead of priority traffic
    jm_crossing_gap: TruncNormal = TruncNormal(10.0, 2.0, 5.0, 15.0)  # [m] to pedestrians at crossings
    jm_drive_after_red_time: TruncNormal = TruncNormal(0.0, 0.3, 0.0, 1.0)  # [s] red-light running
    jm_ignore_foe_prob: TruncNormal = TruncNormal(0.0, 0.005, 0.0, 0.01)  # [-] per step
    jm_ignore_foe_speed: float = 1.0  # [m/s] only foes slower than this may be ignored
    sigma: TruncNormal = TruncNormal(0.3, 0.1, 0.0, 0.6)  # [-] Krauss dawdling (not used by IDM)
    jm_sigma_minor: TruncNormal = TruncNormal(0.3, 0.1, 0.0, 0.6)  # [-] Krauss, on minor links
    emergency_decel: float = 9.0  # [m/s^2]

    def __post_init__(self):
        if self.car_follow_model not in _CF_MODELS:
            raise ConfigError(f"DriverConfig.car_follow_model: expected one of {_CF_MODELS}, "
                              f"got {self.car_follow_model!r}")
        ranges = {"accel": (0.0, 10.0, True), "decel": (0.0, 12.0, True), "tau": (0.0, 10.0, True),
                  "min_gap": (0.0, 20.0, False), "delta": (0.0, 10.0, True),
                  "speed_factor": (0.0, 3.0, True), "impatience": (0.0, 1.0, False),
                  "jm_timegap_minor": (0.0, 10.0, False), "jm_crossing_gap": (0.0, 50.0, False),
                  "jm_drive_after_red_time": (0.0, 10.0, False), "jm_ignore_foe_prob": (0.0, 1.0, False),
                  "sigma": (0.0, 1.0, False), "jm_sigma_minor": (0.0, 1.0, False)}
        for name, (lo, hi, open_) in ranges.items():
            d = getattr(self, name)
            if not isinstance(d, TruncNormal):
                raise ConfigError(f"DriverConfig.{name}: expected a TruncNormal, got {type(d).__name__}")
            d.check("DriverConfig", name, lo, hi, low_open=open_)
        for name in ("jm_ignore_foe_speed", "emergency_decel"):
            v = getattr(self, name)
            if not is_finite_number(v) or v < 0:
                raise ConfigError(f"DriverConfig.{name}: expected a finite number >= 0, got {v!r}")
        if self.emergency_decel < self.decel.mean:
            raise ConfigError(f"DriverConfig.emergency_decel: expected >= the mean decel "
                              f"{self.decel.mean} m/s^2, got {self.emergency_decel}")


_COLLISION_ACTIONS = ("warn", "none", "teleport", "remove")


@dataclass(frozen=True)
class SumoConfig:
    """How SUMO runs (the simulation options; the traffic itself is in the other configs)."""

    step_length: float = 0.1  # [s] SUMO step
    record_dt: float = 0.1  # [s] ground-truth frame period; a whole multiple of step_length
    collision_action: str = "warn"  # SUMO --collision.action; collisions are recorded in any case
    collision_check_junctions: bool = True  # also detect overlaps inside junctions
    time_to_teleport: float = -1.0  # [s] SUMO's jam teleport; -1 never (tracks stay continuous)
    lanechange_duration: float = 2.0  # [s] lateral motion of a lane change (0: instantaneous)
    junction_blocker_timeout: float = 20.0  # [s] SUMO --ignore-junction-blocker; -1 never (gridlocks stay)
    pedestrian_model: str = "striping"

    def __post_init__(self):
        if not is_finite_number(self.step_length) or not 0.0 < self.step_length <= 1.0:
            raise ConfigError(f"SumoConfig.step_length: expected a step in (0, 1] s, got {self.step_length!r}")
        if not is_finite_number(self.record_dt) or self.record_dt <= 0:
            raise ConfigError(f"SumoConfig.record_dt: expected a period > 0 s, got {self.record_dt!r}")
        ratio = self.record_dt / self.step_length
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"SumoConfig.record_dt={self.record_dt} must be a whole multiple of "
                              f"step_length={self.step_length}")
        if self.collision_action not in _COLLISION_ACTIONS:
            raise ConfigError(f"SumoConfig.collision_action: expected one of {_COLLISION_ACTIONS}, "
                              f"got {self.collision_action!r}")
        if not is_finite_number(self.time_to_teleport) or (self.time_to_teleport < 0 and self.time_to_teleport != -1):
            raise ConfigError(f"SumoConfig.time_to_teleport: expected -1 (never) or >= 0 s, "
                              f"got {self.time_to_teleport!r}")
        if not is_finite_number(self.lanechange_duration) or self.lanechange_duration < 0:
            raise ConfigError(f"SumoConfig.lanechange_duration: expected >= 0 s, got {self.lanechange_duration!r}")
        if not is_finite_number(self.junction_blocker_timeout) or (self.junction_blocker_timeout < 0
                                                                   and self.junction_blocker_timeout != -1):
            raise ConfigError(f"SumoConfig.junction_blocker_timeout: expected -1 (never) or >= 0 s, "
                              f"got {self.junction_blocker_timeout!r}")
        if self.pedestrian_model not in ("striping", "nonInteracting", "jupedsim"):
            raise ConfigError(f"SumoConfig.pedestrian_model: expected 'striping' or 'nonInteracting', "
                              f"got {self.pedestrian_model!r}")

    @property
    def steps_per_frame(self) -> int:
        return int(round(self.record_dt / self.step_length))


# ------------------------------------------------------------------------ network
_INTERSECTION_TYPES = frozenset({
    "traffic_light", "traffic_light_unregulated", "traffic_light_right_on_red", "priority",
    "priority_stop", "right_before_left", "left_before_right", "allway_stop", "unregulated", "zipper",
})


@dataclass
class NetInfo:
    """What demand generation and scene analysis need to know about a net (built by ``net_info``).

    Fields:
        path:            the net file
        arms:            fringe node id -> edges of that arm (up to the first intersection)
        vehicle_routes:  arm -> list of (route edges, turn 'l'/'s'/'r') for passenger cars
        bicycle_routes:  the same for bicycles
        sidewalks:       arm -> edges with a pedestrian lane
        junctions:       intersection id -> [N,2] junction polygon [m]
        edges:           every normal edge id -> set of its successor edge ids
        edge_to_node:    every normal edge id -> the node it ends at
        movement_foes:   intersection id -> {(in edge, out edge, lane class): foe movements};
                         two movements are foes when SUMO's junction logic (the net's
                         ``<request foes=...>``) marks any pair of their lane connections as
                         foes (crossing or merging); the lane class ("passenger" or
                         "bicycle") keeps bicycle-lane connections apart from road lanes
    """

    path: Path
    arms: dict[str, list[str]]
    vehicle_routes: dict[str, list[tuple[tuple[str, ...], str]]]
    bicycle_routes: dict[str, list[tuple[tuple[str, ...], str]]]
    sidewalks: dict[str, list[str]]
    edge_lengths: dict[str, float]
    junctions: dict[str, np.ndarray]
    edges: dict[str, set[str]]
    edge_to_node: dict[str, str] = field(default_factory=dict)
    movement_foes: dict[str, dict[tuple[str, str, str], frozenset[tuple[str, str, str]]]] = field(
        default_factory=dict)

    def movement_at(self, route: Sequence[str], junction: str, vclass: str = "passenger"
                    ) -> tuple[str, str, str] | None:
        """The movement (in edge, out edge, lane class) by which ``route`` passes ``junction``.

        The lane class is "bicycle" for bicycles (their own lanes' connections where the
        net has bicycle lanes) and "passenger" for every other vehicle.
        """
        cls = "bicycle" if vclass == "bicycle" else "passenger"
        for a, b in zip(route[:-1], route[1:]):
            if self.edge_to_node.get(a) == junction:
                return (a, b, cls)
        return None

    def check_route(self, route: Sequence[str], what: str = "route") -> tuple[str, ...]:
        """``route`` as a tuple if every edge exists and each leads to the next, else ConfigError."""
        edges = tuple(route)
        if not edges:
            raise ConfigError(f"{what}: expected at least one edge, got an empty route")
        for e in edges:
            if e not in self.edges:
                raise ConfigError(f"{what}: edge {e!r} does not exist in {self.path}")
        for a, b in zip(edges[:-1], edges[1:]):
            if b not in self.edges[a]:
                raise ConfigError(f"{what}: edge {a!r} does not lead to {b!r} in {self.path}")
        return edges


_NET_CACHE: dict[tuple[str, int, int], NetInfo] = {}


def _net_path(net: NetworkFiles | str | Path) -> Path:
    if isinstance(net, NetworkFiles):
        path = Path(net.net_path)
        if not path.is_file():
            raise ConfigError(f"network file {str(path)!r} does not exist")
        return path
    if isinstance(net, str) and net in NETWORKS:
        raise ConfigError(f"network {net!r} is a preset name: build it first with "
                          f"coplan.sim.networks.resolve_network({net!r}, out_dir) and pass the result")
    if isinstance(net, (str, Path)):
        p = Path(net)
        return Path(resolve_network(p, p.parent if p.parent != Path("") else Path(".")).net_path)
    raise ConfigError(f"network: expected NetworkFiles or a path to a SUMO .net.xml, got {type(net).__name__}")


def _turn(net, first, last) -> str:
    """'l', 's', 'r' or 't' from the heading change between two edges' driving directions."""
    a = np.asarray(first.getShape()[-2:], dtype=float)
    b = np.asarray(last.getShape()[:2], dtype=float)
    h0 = math.atan2(*(a[1] - a[0])[::-1])
    h1 = math.atan2(*(b[1] - b[0])[::-1])
    d = math.degrees(float(wrap_angle(h1 - h0)))
    if abs(d) > 150:
        return "t"
    return "l" if d > 45 else "r" if d < -45 else "s"


def net_info(net: NetworkFiles | str | Path) -> NetInfo:
    """Arms, routes, sidewalks and junction polygons of a SUMO net (cached per file version)."""
    path = _net_path(net)
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key in _NET_CACHE:
        return _NET_CACHE[key]
    sumolib = _import_sumolib()
    try:
        snet = sumolib.net.readNet(str(path), withInternal=False)
    except Exception as exc:  # sumolib raises assorted parser errors
        raise ConfigError(f"{str(path)!r} is not a readable SUMO network: {type(exc).__name__}: {exc}") from exc
    normal = [e for e in snet.getEdges() if e.getFunction() == ""]
    if not normal:
        raise ConfigError(f"{str(path)!r}: the SUMO network has no edges")

    def neighbours(node) -> set[str]:
        out = set()
        for e in list(node.getIncoming()) + list(node.getOutgoing()):
            if e.getFunction() == "":
                for n in (e.getFromNode(), e.getToNode()):
                    if n.getID() != node.getID():
                        out.add(n.getID())
        return out

    def is_dead_end(node) -> bool:
        # no road edge continues through the node (U-turns back where one came from aside)
        for e in node.getIncoming():
            if e.getFunction() != "":
                continue
            for nxt in e.getOutgoing():
                if nxt.getFunction() == "" and nxt.getToNode().getID() != e.getFromNode().getID():
                    return False
        return bool(list(node.getIncoming()) or list(node.getOutgoing()))

    deg = {n.getID(): len(neighbours(n)) for n in snet.getNodes()}
    fringe = sorted(n.getID() for n in snet.getNodes() if is_dead_end(n))
    # each arm: edges reachable from its fringe node without passing an intersection (degree >= 3)
    arms: dict[str, list[str]] = {}
    arm_of_edge: dict[str, str] = {}
    for fid in fringe:
        seen_nodes, stack, edges = {fid}, [fid], []
        while stack:
            node = snet.getNode(stack.pop())
            for e in list(node.getIncoming()) + list(node.getOutgoing()):
                if e.getFunction() != "" or e.getID() in arm_of_edge:
                    continue
                arm_of_edge[e.getID()] = fid
                edges.append(e.getID())
                for n in (e.getFromNode(), e.getToNode()):
                    if n.getID() not in seen_nodes and deg[n.getID()] <= 2:
                        seen_nodes.add(n.getID())
                        stack.append(n.getID())
        arms[fid] = sorted(edges)

    def routes_for(vclass: str) -> dict[str, list[tuple[tuple[str, ...], str]]]:
        out: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        entries = {fid: [e for e in snet.getNode(fid).getOutgoing() if e.getFunction() == "" and e.allows(vclass)]
                   for fid in fringe}
        exits = {fid: [e for e in snet.getNode(fid).getIncoming() if e.getFunction() == "" and e.allows(vclass)]
                 for fid in fringe}
        for fid in fringe:
            routes = []
            for src in entries[fid]:
                for gid in fringe:
                    if gid == fid:
                        continue
                    for dst in exits[gid]:
                        path_, _cost = snet.getShortestPath(src, dst, vClass=vclass)
                        if not path_:
                            continue
                        turn = _turn(snet, src, dst)
                        if turn != "t":
                            routes.append((tuple(e.getID() for e in path_), turn))
            if routes:
                out[fid] = routes
        return out

    sidewalks = {fid: [e for e in arms[fid] if snet.getEdge(e).allows("pedestrian")] for fid in fringe}
    junctions = {}
    for node in snet.getNodes():
        if node.getType() in _INTERSECTION_TYPES and deg[node.getID()] >= 3 and len(node.getShape()) >= 3:
            junctions[node.getID()] = np.asarray(node.getShape(), dtype=np.float64)[:, :2]
    movement_foes: dict[str, dict[tuple[str, str, str], frozenset[tuple[str, str, str]]]] = {}
    for jid in junctions:
        node = snet.getNode(jid)
        conns: list[tuple[tuple[str, str, str], int]] = []
        for e in node.getIncoming():
            if e.getFunction() != "":
                continue
            for out, cs in e.getOutgoing().items():
                for c in cs:
                    lane = c.getFromLane()
                    for cls in ("passenger", "bicycle"):
                        if not lane.allows(cls):
                            continue
                        try:
                            conns.append(((e.getID(), out.getID(), cls), c.getJunctionIndex()))
                        except (IndexError, KeyError):  # a connection without a junction request
                            continue
        foes: dict[tuple[str, str, str], set[tuple[str, str, str]]] = {}
        for mv, k in conns:
            for mv2, k2 in conns:
                if mv2 != mv and k >= 0 and k2 >= 0 and k in node._foes and node.areFoes(k, k2):
                    foes.setdefault(mv, set()).add(mv2)
        movement_foes[jid] = {mv: frozenset(f) for mv, f in foes.items()}
    info = NetInfo(
        path=path, arms=arms, vehicle_routes=routes_for("passenger"), bicycle_routes=routes_for("bicycle"),
        sidewalks={k: v for k, v in sidewalks.items() if v},
        edge_lengths={e.getID(): float(e.getLength()) for e in normal},
        junctions=junctions,
        edges={e.getID(): {o.getID() for o in e.getOutgoing()} for e in normal},
        edge_to_node={e.getID(): e.getToNode().getID() for e in normal}, movement_foes=movement_foes)
    if not info.vehicle_routes:
        raise ConfigError(f"{str(path)!r}: no route for passenger cars between two fringe nodes of the net")
    if len(_NET_CACHE) > 8:
        _NET_CACHE.clear()
    _NET_CACHE[key] = info
    return info


# --------------------------------------------------------------------------- ego
@dataclass(frozen=True)
class EgoSpec:
    """The ego vehicle: route, departure and vehicle type.

    ``route`` is a tuple of SUMO edge ids (checked against the net when a run starts;
    ConfigError names the bad edge) or None for a random route between two arms, drawn
    from the run's seed. ``depart`` is SUMO time [s]. The car-following values apply when
    SUMO drives the ego (dataset mode, and the reactivity branches).
    """

    route: tuple[str, ...] | None = None
    depart: float = 0.0  # [s]
    id: str = "ego"
    vclass: str = "passenger"
    length: float = 4.6  # [m]
    width: float = 1.85  # [m]
    height: float = 1.5  # [m]
    max_speed: float = 25.0  # [m/s]
    accel: float = 2.6  # [m/s^2]
    decel: float = 4.5  # [m/s^2]
    tau: float = 1.0  # [s]
    min_gap: float = 2.5  # [m]
    speed_factor: float = 1.0  # [-]
    depart_speed: str = "max"  # SUMO departSpeed ("max", "desired", "0", or a number in m/s)
    depart_lane: str = "best"  # SUMO departLane ("best", "free", or a lane index of the first edge)
    depart_pos: float | None = None  # [m] along the first edge; None: SUMO's "base" (its start)
    impatience: float = 0.0  # [0..1] SUMO impatience: at 1 it takes gaps that make priority traffic brake

    def __post_init__(self):
        if self.route is not None:
            if isinstance(self.route, str) or not all(isinstance(e, str) and e for e in self.route):
                raise ConfigError(f"EgoSpec.route: expected None or a tuple of edge ids, got {self.route!r}")
            object.__setattr__(self, "route", tuple(self.route))
            if not self.route:
                raise ConfigError("EgoSpec.route: expected at least one edge, got an empty route")
        if not is_finite_number(self.depart) or self.depart < 0:
            raise ConfigError(f"EgoSpec.depart: expected a time >= 0 s, got {self.depart!r}")
        if not isinstance(self.id, str) or not self.id or any(c in self.id for c in " <>&\"'"):
            raise ConfigError(f"EgoSpec.id: expected a plain non-empty string, got {self.id!r}")
        for name in ("length", "width", "height", "max_speed", "accel", "decel", "tau", "speed_factor"):
            v = getattr(self, name)
            if not is_finite_number(v) or v <= 0:
                raise ConfigError(f"EgoSpec.{name}: expected a number > 0, got {v!r}")
        if not is_finite_number(self.min_gap) or self.min_gap < 0:
            raise ConfigError(f"EgoSpec.min_gap: expected >= 0 m, got {self.min_gap!r}")
        if not is_finite_number(self.impatience) or not 0.0 <= self.impatience <= 1.0:
            raise ConfigError(f"EgoSpec.impatience: expected a number in [0, 1], got {self.impatience!r}")
        dl = str(self.depart_lane)
        if dl not in ("best", "free", "random", "allowed", "first") and not dl.isdigit():
            raise ConfigError(f"EgoSpec.depart_lane: expected 'best', 'free' or a lane index, got {self.depart_lane!r}")
        if self.depart_pos is not None and (not is_finite_number(self.depart_pos) or self.depart_pos < 0):
            raise ConfigError(f"EgoSpec.depart_pos: expected None or a position >= 0 m, got {self.depart_pos!r}")
        ds = str(self.depart_speed)
        if ds not in ("max", "desired", "random", "avg", "last", "speedLimit"):
            try:
                if float(ds) < 0:
                    raise ValueError
            except ValueError:
                raise ConfigError(f"EgoSpec.depart_speed: expected 'max', 'desired' or a speed >= 0 m/s, "
                                  f"got {self.depart_speed!r}") from None

    def vtype_attributes(self) -> dict[str, str]:
        """SUMO vType attributes of the ego."""
        return {"vClass": self.vclass, "length": f"{self.length:g}", "width": f"{self.width:g}",
                "height": f"{self.height:g}", "maxSpeed": f"{self.max_speed:g}", "carFollowModel": "IDM",
                "accel": f"{self.accel:g}", "decel": f"{self.decel:g}", "emergencyDecel": f"{max(9.0, self.decel):g}",
                "tau": f"{self.tau:g}", "minGap": f"{self.min_gap:g}", "speedFactor": f"{self.speed_factor:g}",
                "speedDev": "0", "color": "1,0,0", "guiShape": "passenger",
                **({"impatience": f"{self.impatience:g}"} if self.impatience > 0 else {})}

    def resolve_route(self, info: NetInfo, rng: np.random.Generator) -> tuple[str, ...]:
        """The given route checked against the net, or a random arm-to-arm route."""
        if self.route is not None:
            return info.check_route(self.route, "EgoSpec.route")
        routes = [r for arm in sorted(info.vehicle_routes) for r, _turn in info.vehicle_routes[arm]]
        return routes[int(rng.integers(len(routes)))]


# ------------------------------------------------------------------------ demand
@dataclass(frozen=True)
class DemandEntry:
    """One road user of the routes file (generated, or scripted by a closed-loop scenario).

    ``route`` is the vehicle's edge list, or (from edge, to edge) for a pedestrian, who
    then walks from ``depart_pos`` to ``arrival_pos`` [m along the edge]. Vehicles depart
    on ``depart_lane`` (SUMO ``departLane``: "best" or a lane index) at ``depart_pos``
    (None: SUMO's "base", the start of the first edge; else metres along it) with
    ``depart_speed`` (SUMO ``departSpeed``). ``stop`` = (lane id, end position [m] on that
    lane, duration [s]) adds a SUMO ``<stop>``: the vehicle halts there, blocking its lane
    (a parked truck, a car waiting to turn).
    """

    id: str
    kind: str  # a key of AGENT_CLASSES
    depart: float  # [s]
    route: tuple[str, ...]
    vtype: dict[str, str]
    turn: str = ""  # 'l', 's', 'r' for vehicles
    depart_pos: float | None = None  # [m] pedestrians (required) and vehicles (None: SUMO "base")
    arrival_pos: float = 0.0  # [m] pedestrians
    depart_lane: str = "best"  # vehicles: SUMO departLane
    depart_speed: str = "max"  # vehicles: SUMO departSpeed
    stop: tuple[str, float, float] | None = None  # vehicles: (lane, endPos [m], duration [s])


def _fmt(v: float) -> str:
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.2f}"


def _vehicle_vtype(cls: AgentClass, drivers: DriverConfig, sample: dict[str, float]) -> dict[str, str]:
    attrs = {
        "vClass": cls.vclass, "length": _fmt(cls.length), "width": _fmt(cls.width),
        "height": _fmt(cls.height), "maxSpeed": _fmt(sample.get("max_speed", cls.max_speed)),
        "guiShape": cls.gui_shape, "carFollowModel": drivers.car_follow_model,
        "accel": _fmt(sample["accel"] * cls.accel_scale), "decel": _fmt(sample["decel"] * cls.decel_scale),
        "emergencyDecel": _fmt(max(drivers.emergency_decel, sample["decel"] * cls.decel_scale)),
        "tau": _fmt(sample["tau"]), "minGap": _fmt(sample["min_gap"] * cls.min_gap_scale),
        "speedFactor": _fmt(sample["speed_factor"]), "speedDev": "0",
        "impatience": _fmt(sample["impatience"]),
        "jmTimegapMinor": _fmt(sample["jm_timegap_minor"]), "jmCrossingGap": _fmt(sample["jm_crossing_gap"]),
        "jmDriveAfterRedTime": _fmt(sample["jm_drive_after_red_time"]),
        "jmIgnoreFoeProb": _fmt(sample["jm_ignore_foe_prob"]),
        "jmIgnoreFoeSpeed": _fmt(drivers.jm_ignore_foe_speed),
    }
    if drivers.car_follow_model == "IDM":
        attrs["delta"] = _fmt(sample["delta"])
    else:
        attrs["sigma"] = _fmt(sample["sigma"])
        attrs["jmSigmaMinor"] = _fmt(sample["jm_sigma_minor"])
    return attrs


_DRIVER_FIELDS = ("accel", "decel", "tau", "min_gap", "delta", "speed_factor", "impatience",
                  "jm_timegap_minor", "jm_crossing_gap", "jm_drive_after_red_time", "jm_ignore_foe_prob",
                  "sigma", "jm_sigma_minor")


def _sample_drivers(drivers: DriverConfig, rng: np.random.Generator, n: int) -> list[dict[str, float]]:
    cols = {name: getattr(drivers, name).sample(rng, n) for name in _DRIVER_FIELDS}
    return [{name: float(cols[name][i]) for name in _DRIVER_FIELDS} for i in range(n)]


def _poisson_times(rng: np.random.Generator, rate_per_h: float, t0: float, t1: float) -> np.ndarray:
    if rate_per_h <= 0 or t1 <= t0:
        return np.zeros(0)
    lam = rate_per_h / 3600.0
    n = rng.poisson(lam * (t1 - t0))
    return np.sort(rng.uniform(t0, t1, n))


def build_demand(info: NetInfo, duration: float, demand: DemandConfig, drivers: DriverConfig,
                 rng: np.random.Generator, *, begin: float = 0.0) -> list[DemandEntry]:
    """Every road user departing in [begin, begin + duration) [s], sorted by departure.

    Arrival times are drawn from ``rng`` arm by arm in a fixed order (so the demand is a
    pure function of the generator's state), then the per-driver parameters.
    """
    t1 = begin + duration
    kinds = list(demand.class_shares)
    shares = np.array([demand.class_shares[k] for k in kinds], dtype=float)
    shares /= shares.sum()
    turn_w = dict(zip("lsr", demand.turning_ratios))
    raw: list[tuple[float, str, tuple[str, ...], str, float, float]] = []
    scale = dict(demand.arm_vehicle_scale)
    unknown = sorted(set(scale) - set(info.arms))
    if unknown:
        raise ConfigError(f"DemandConfig.arm_vehicle_scale names arms {unknown} the net does not have "
                          f"(its fringe nodes: {sorted(info.arms)})")
    for arm in sorted(info.arms):
        # motor vehicles
        routes = info.vehicle_routes.get(arm, [])
        rate = demand.vehicle_rate * scale.get(arm, 1.0)
        times = _poisson_times(rng, rate, begin, t1) if routes else np.zeros(0)
        for t in times:
            kind = kinds[int(rng.choice(len(kinds), p=shares))]
            raw.append((float(t), kind, *_pick_route(routes, demand, turn_w, rng), 0.0, 0.0))
        broutes = info.bicycle_routes.get(arm, [])
        times = _poisson_times(rng, demand.bicycle_rate, begin, t1) if broutes else np.zeros(0)
        for t in times:
            raw.append((float(t), "bicycle", *_pick_route(broutes, demand, turn_w, rng), 0.0, 0.0))
        walks = info.sidewalks.get(arm, [])
        others = [e for a, es in sorted(info.sidewalks.items()) if a != arm for e in es]
        times = _poisson_times(rng, demand.pedestrian_rate, begin, t1) if walks and others else np.zeros(0)
        for t in times:
            src = walks[int(rng.integers(len(walks)))]
            dst = others[int(rng.integers(len(others)))]
            dpos = float(rng.uniform(0.1, 0.9) * info.edge_lengths[src])
            apos = float(rng.uniform(0.1, 0.9) * info.edge_lengths[dst])
            raw.append((float(t), "pedestrian", (src, dst), "", dpos, apos))
    raw.sort(key=lambda r: r[0])
    samples = _sample_drivers(drivers, rng, len(raw))
    walk_v = demand.walking_speed.sample(rng, len(raw))
    bike_v = demand.cycling_speed.sample(rng, len(raw))
    counters: dict[str, int] = {}
    out = []
    for i, (t, kind, route, turn, dpos, apos) in enumerate(raw):
        n = counters.get(kind, 0)
        counters[kind] = n + 1
        aid = f"{'bike' if kind == 'bicycle' else 'ped' if kind == 'pedestrian' else kind}_{n}"
        cls = AGENT_CLASSES[kind]
        if kind == "pedestrian":
            vt = {"vClass": "pedestrian", "length": _fmt(cls.length), "width": _fmt(cls.width),
                  "height": _fmt(cls.height), "guiShape": "pedestrian",
                  "maxSpeed": _fmt(max(walk_v[i], 2.5)), "desiredMaxSpeed": _fmt(walk_v[i]),
                  "speedFactor": "1", "speedDev": "0",
                  "jmCrossingGap": _fmt(samples[i]["jm_crossing_gap"]),
                  "impatience": _fmt(samples[i]["impatience"])}
        else:
            s = dict(samples[i])
            if kind == "bicycle":
                s["max_speed"] = float(bike_v[i])
                s["speed_factor"] = 1.0
            vt = _vehicle_vtype(cls, drivers, s)
        out.append(DemandEntry(aid, kind, round(t, 1), route, vt, turn, dpos if kind == "pedestrian" else None, apos))
    out.sort(key=lambda e: e.depart)  # stable: keeps the draw order within a 0.1 s slot
    return out


def _pick_route(routes, demand: DemandConfig, turn_w: dict[str, float], rng: np.random.Generator):
    if demand.route_mode == "flow":
        w = np.array([turn_w.get(turn, 0.0) for _, turn in routes], dtype=float)
        # each turn's weight is shared by the routes of that turn
        counts = {t: sum(1 for _, tt in routes if tt == t) for t in "lsr"}
        w = np.array([wi / counts[t] for wi, (_, t) in zip(w, routes)])
        if w.sum() <= 0:
            w = np.ones(len(routes))
        idx = int(rng.choice(len(routes), p=w / w.sum()))
    else:
        idx = int(rng.integers(len(routes)))
    return routes[idx]


def _xml_attrs(attrs: dict[str, str]) -> str:
    return " ".join(f"{k}={saxutils.quoteattr(str(v))}" for k, v in attrs.items())


def write_routes(entries: Iterable[DemandEntry], path: str | Path, *,
                 ego: EgoSpec | None = None, ego_route: tuple[str, ...] | None = None) -> Path:
    """Write a SUMO routes file: one vType per road user, then vehicles and persons by departure.

    The ego (when given, with its resolved ``ego_route``) is an ordinary vehicle with id
    ``ego.id`` and vType ``t_{ego.id}``.
    """
    items = list(entries)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>"]
    if ego is not None:
        lines.append(f'    <vType id="t_{ego.id}" {_xml_attrs(ego.vtype_attributes())}/>')
    for e in items:
        lines.append(f'    <vType id="t_{e.id}" {_xml_attrs(e.vtype)}/>')
    body: list[tuple[float, int, str]] = []
    for k, e in enumerate(items):
        if e.kind == "pedestrian":
            body.append((e.depart, k, (
                f'    <person id="{e.id}" type="t_{e.id}" depart="{e.depart:.1f}" departPos="{e.depart_pos or 0.0:.2f}">'
                f'<walk from="{e.route[0]}" to="{e.route[1]}" arrivalPos="{e.arrival_pos:.2f}"/></person>')))
        else:
            pos = "base" if e.depart_pos is None else f"{e.depart_pos:.2f}"
            stop = "" if e.stop is None else (f'<stop lane="{e.stop[0]}" endPos="{e.stop[1]:.2f}" '
                                              f'duration="{e.stop[2]:.1f}"/>')
            body.append((e.depart, k, (
                f'    <vehicle id="{e.id}" type="t_{e.id}" depart="{e.depart:.1f}" departLane="{e.depart_lane}" '
                f'departSpeed="{e.depart_speed}" departPos="{pos}"><route edges="{" ".join(e.route)}"/>{stop}'
                f'</vehicle>')))
    if ego is not None:
        assert ego_route is not None
        pos = "base" if ego.depart_pos is None else f"{ego.depart_pos:.2f}"
        body.append((float(ego.depart), -1, (
            f'    <vehicle id="{ego.id}" type="t_{ego.id}" depart="{ego.depart:.1f}" departLane="{ego.depart_lane}" '
            f'departSpeed="{ego.depart_speed}" departPos="{pos}"><route edges="{" ".join(ego_route)}"/></vehicle>')))
    body.sort(key=lambda b: (b[0], b[1]))
    lines.extend(b[2] for b in body)
    lines.append("</routes>")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


# --------------------------------------------------------------------- recording
_LIGHT_CODES = {"r": LightColor.RED, "y": LightColor.YELLOW, "g": LightColor.GREEN, "G": LightColor.GREEN,
                "s": LightColor.RED, "u": LightColor.YELLOW, "o": LightColor.UNKNOWN, "O": LightColor.GREEN}


_LIGHT_LUT = np.zeros(256, dtype=np.int8)
for _ch, _color in _LIGHT_CODES.items():
    _LIGHT_LUT[ord(_ch)] = int(_color)


@dataclass(frozen=True)
class LightStates:
    """Traffic-light signals of a run, one column per controlled link, on the truth's frames.

    Fields:
        tls_ids       [S] str  traffic light of each link
        link_index    [S] int  SUMO link index within its traffic light
        lanes         [S] str  incoming lane the link leaves from (an HD-map lane id)
        via_lanes     [S] str  internal lane the link leads through ("" when none)
        timestamps    [T] float64 [s]
        colors        [T,S] int8 ``LightColor``
        remain        [T,S] float64 [s] until the traffic light's next switch
    """

    tls_ids: np.ndarray
    link_index: np.ndarray
    lanes: np.ndarray
    via_lanes: np.ndarray
    timestamps: np.ndarray
    colors: np.ndarray
    remain: np.ndarray

    def window(self, start: int, stop: int) -> "LightStates":
        return dataclasses.replace(self, timestamps=self.timestamps[start:stop], colors=self.colors[start:stop],
                                   remain=self.remain[start:stop])


@dataclass(frozen=True)
class TrafficRecord:
    """A recorded run: the ground truth and the traffic-light signals on the same frames."""

    truth: GroundTruth
    lights: LightStates


class _Recorder:
    """Subscribes road users as they depart and keeps their states frame by frame."""

    def __init__(self, ls, sizes: dict[str, tuple[float, float, float]] | None = None,
                 kinds: dict[str, str] | None = None):
        self._ls = ls
        tc = ls.constants
        self._vars = (tc.VAR_POSITION3D, tc.VAR_ANGLE, tc.VAR_SPEED)
        self._pos, self._ang, self._spd = self._vars
        self._sizes = sizes or {}
        self._kinds = kinds or {}
        self.index: dict[str, int] = {}
        self.ids: list[str] = []
        self.types: list[int] = []
        self.sub_types: list[int] = []
        self.sizes: list[tuple[float, float, float]] = []
        self.routes: dict[str, tuple[str, ...]] = {}
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []  # per frame: rows [n], values [n,5]
        self.times: list[float] = []
        self.collisions: list[tuple[int, str, str]] = []
        self.light_frames: list[tuple[np.ndarray, np.ndarray]] = []
        self._links: list[tuple[str, int, str, str]] | None = None
        self._colliding: set[tuple[str, str]] = set()
        self._light_cache: dict[str, tuple[str, np.ndarray]] = {}

    # -- bookkeeping
    def _register(self, aid: str, person: bool) -> None:
        ls = self._ls
        if aid in self.index:
            return
        dom = ls.person if person else ls.vehicle
        if person:
            atype, stype = AgentType.PEDESTRIAN, SubType.PEDESTRIAN
            route = tuple(ls.person.getEdges(aid))
        else:
            kind = self._kinds.get(aid)
            if kind in AGENT_CLASSES:
                atype, stype = AGENT_CLASSES[kind].agent_type, AGENT_CLASSES[kind].sub_type
            else:
                atype, stype = _VCLASS_TYPES.get(ls.vehicle.getVehicleClass(aid),
                                                 (AgentType.VEHICLE, SubType.UNKNOWN_MOVABLE))
            route = tuple(ls.vehicle.getRoute(aid))
        size = self._sizes.get(aid)
        if size is None:
            size = (float(dom.getLength(aid)), float(dom.getWidth(aid)), float(dom.getHeight(aid)))
        self.index[aid] = len(self.ids)
        self.ids.append(aid)
        self.types.append(int(atype))
        self.sub_types.append(int(stype))
        self.sizes.append(size)
        self.routes[aid] = route
        dom.subscribe(aid, self._vars)

    def subscribe_new(self) -> None:
        ls = self._ls
        for vid in ls.simulation.getDepartedIDList():
            self._register(vid, person=False)
        for pid in ls.simulation.getDepartedPersonIDList():
            self._register(pid, person=True)

    def resubscribe_all(self) -> None:
        """After ``loadState``: subscribe every road user in the net again."""
        ls = self._ls
        for vid in ls.vehicle.getIDList():
            if vid in self.index:
                ls.vehicle.subscribe(vid, self._vars)
            else:
                self._register(vid, person=False)
        for pid in ls.person.getIDList():  # (also lists persons that have not departed yet)
            if pid in self.index:
                ls.person.subscribe(pid, self._vars)

    def note_collisions(self) -> None:
        """Record each collision once, at the first step its two road users overlap."""
        frame = len(self.frames)
        now = set()
        for c in self._ls.simulation.getCollisions():
            pair = (c.collider, c.victim)
            now.add(pair)
            if pair not in self._colliding:
                self.collisions.append((frame, c.collider, c.victim))
        self._colliding = now

    # -- one frame
    def record(self, time: float) -> None:
        ls = self._ls
        pos, ang, spd, index = self._pos, self._ang, self._spd, self.index
        vres = ls.vehicle.getAllSubscriptionResults()
        pres = ls.person.getAllSubscriptionResults()
        n = len(vres) + len(pres)
        if n:
            items = [(index[aid], *d[pos], d[ang], d[spd]) for res in (vres, pres) for aid, d in res.items()]
            arr = np.array(items, dtype=np.float64)
            rows, vals = arr[:, 0].astype(np.int64), arr[:, 1:]
        else:
            rows, vals = np.zeros(0, dtype=np.int64), np.zeros((0, 5))
        self.frames.append((rows, vals))
        self.times.append(time)
        self._record_lights(time)

    def _record_lights(self, time: float) -> None:
        ls = self._ls
        if self._links is None:
            links = []
            for tls in sorted(ls.trafficlight.getIDList()):
                for k, group in enumerate(ls.trafficlight.getControlledLinks(tls)):
                    src, _dst, via = group[0] if group else ("", "", "")
                    links.append((tls, k, src, via))
            self._links = links
            self._tls = [(tls, np.array([j for j, l in enumerate(links) if l[0] == tls], dtype=np.int64))
                         for tls in sorted({l[0] for l in links})]
        colors = np.zeros(len(self._links), dtype=np.int8)
        remain = np.full(len(self._links), np.nan)
        for tls, cols in self._tls:
            state = ls.trafficlight.getRedYellowGreenState(tls)
            cached = self._light_cache.get(tls)
            if cached is None or cached[0] != state:
                codes = np.frombuffer(state.encode("ascii"), dtype=np.uint8)
                cached = (state, _LIGHT_LUT[codes][:cols.size])
                self._light_cache[tls] = cached
            colors[cols[:cached[1].size]] = cached[1]
            remain[cols] = ls.trafficlight.getNextSwitch(tls) - time
        self.light_frames.append((colors, remain))

    # -- snapshots (for branching from a saved state)
    def snapshot(self) -> tuple:
        return (len(self.ids), len(self.frames), len(self.collisions), len(self.light_frames),
                dict(self.routes))

    def restore(self, snap: tuple) -> None:
        n_ids, n_frames, n_col, n_light, routes = snap
        for aid in self.ids[n_ids:]:
            del self.index[aid]
        del self.ids[n_ids:], self.types[n_ids:], self.sub_types[n_ids:], self.sizes[n_ids:]
        del self.frames[n_frames:], self.times[n_frames:], self.collisions[n_col:]
        del self.light_frames[n_light:]
        self.routes = dict(routes)
        self._colliding = set()

    # -- output
    def truth(self, *, last: int | None = None, ego_id: str | None = None, dt: float = 0.1,
              time_origin: float = 0.0) -> GroundTruth:
        """The ground truth of every frame (or of the ``last`` frames)."""
        f0 = 0 if last is None else max(0, len(self.frames) - last)
        frames = self.frames[f0:]
        n_frames = len(frames)
        counts = [len(r) for r, _ in frames]
        rows = np.concatenate([r for r, _ in frames]) if n_frames else np.zeros(0, dtype=np.int64)
        vals = np.concatenate([v for _, v in frames]) if n_frames else np.zeros((0, 5))
        cols = np.repeat(np.arange(n_frames), counts)
        if last is not None:
            keep_ids = np.unique(rows)
        else:
            keep_ids = np.arange(len(self.ids))
        remap = np.full(len(self.ids), -1, dtype=np.int64)
        remap[keep_ids] = np.arange(keep_ids.size)
        a = keep_ids.size
        sizes = np.asarray(self.sizes, dtype=np.float64).reshape(-1, 3)[keep_ids]
        ids = np.asarray(self.ids, dtype=object)[keep_ids].astype(str) if a else np.zeros(0, dtype=str)
        states = np.zeros((a, n_frames, 5))
        z = np.zeros((a, n_frames))
        present = np.zeros((a, n_frames), dtype=bool)
        if rows.size:
            r = remap[rows]
            length, height = sizes[r, 0], sizes[r, 2]
            heading = wrap_angle(np.pi / 2 - np.radians(vals[:, 3]))
            c, s = np.cos(heading), np.sin(heading)
            states[r, cols, 0] = vals[:, 0] - c * length / 2
            states[r, cols, 1] = vals[:, 1] - s * length / 2
            states[r, cols, 2] = heading
            states[r, cols, 3] = vals[:, 4] * c
            states[r, cols, 4] = vals[:, 4] * s
            z[r, cols] = vals[:, 2] + height / 2
            present[r, cols] = True
        kept = set(ids.tolist())
        times = np.asarray(self.times[f0:], dtype=np.float64) + time_origin
        return GroundTruth(
            ids=ids, types=np.asarray(self.types, dtype=np.int8).reshape(-1)[keep_ids],
            sub_types=np.asarray(self.sub_types, dtype=np.int8).reshape(-1)[keep_ids], sizes=sizes,
            timestamps=times, states=states, z=z, present=present,
            ego_id=ego_id if ego_id in kept else None,
            routes={k: v for k, v in self.routes.items() if k in kept},
            collisions=[(f - f0, x, y) for f, x, y in self.collisions if f >= f0], dt=dt)

    def lights(self, time_origin: float = 0.0) -> LightStates:
        links = self._links or []
        t = len(self.light_frames)
        colors = np.stack([c for c, _ in self.light_frames]) if t else np.zeros((0, len(links)), dtype=np.int8)
        remain = np.stack([r for _, r in self.light_frames]) if t else np.zeros((0, len(links)))
        return LightStates(
            tls_ids=np.asarray([l[0] for l in links], dtype=str),
            link_index=np.asarray([l[1] for l in links], dtype=np.int64),
            lanes=np.asarray([l[2] for l in links], dtype=str), via_lanes=np.asarray([l[3] for l in links], dtype=str),
            timestamps=np.asarray(self.times, dtype=np.float64) + time_origin,
            colors=colors.reshape(t, len(links)), remain=remain.reshape(t, len(links)))


# ----------------------------------------------------------------------- session
_ACTIVE: list["SumoSession"] = []  # the one running session of this process, if any


class SumoSession:
    """One in-process SUMO simulation (libsumo), recording the ground truth as it steps.

    Use it as a context manager; ``close()`` (called on exit, also after an error) always
    ends the libsumo simulation. Only one session can run per process::

        with SumoSession(net, routes_path, seed=1) as sim:
            sim.run_until(30.0, record=False)   # warm-up, not recorded
            sim.run_for(10.0)                   # recorded
            truth = sim.recorder.truth()

    Args:
        net:          the network (NetworkFiles or a .net.xml path).
        routes_path:  a SUMO routes file (see ``write_routes``), or None for an empty net.
        seed:         SUMO's random seed.
        sumo:         simulation options.
        kinds:        agent id -> AGENT_CLASSES key (else the type comes from the vClass).
        sizes:        agent id -> (length, width, height) [m] (else queried from SUMO).
        extra_args:   more SUMO command-line options.
    """

    def __init__(self, net: NetworkFiles | str | Path, routes_path: str | Path | None = None, *,
                 seed: int = 0, sumo: SumoConfig | None = None, kinds: dict[str, str] | None = None,
                 sizes: dict[str, tuple[float, float, float]] | None = None,
                 extra_args: Sequence[str] = ()):
        self.net_path = _net_path(net)
        self.seed = check_seed(seed)
        self.sumo = sumo if sumo is not None else SumoConfig()
        if not isinstance(self.sumo, SumoConfig):
            raise ConfigError(f"sumo: expected a SumoConfig, got {type(self.sumo).__name__}")
        self.routes_path = None if routes_path is None else Path(routes_path)
        self._kinds, self._sizes = kinds, sizes
        self._extra = list(extra_args)
        self._ls = None
        self._tmp: Path | None = None
        self._step = 0
        self.recorder: _Recorder | None = None
        #: called with the session at the start of every ``step`` (scripted commands of a
        #: closed-loop scenario, e.g. a lead vehicle's braking); None: nothing
        self.before_step: Callable[["SumoSession"], None] | None = None

    # -- life cycle
    def __enter__(self) -> "SumoSession":
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    @property
    def running(self) -> bool:
        return self._ls is not None

    def start(self) -> None:
        if self.running:
            return
        ls = import_libsumo()
        if _ACTIVE:
            raise CoplanError("a libsumo simulation is already running in this process "
                              f"(net {_ACTIVE[0].net_path}); close it first, or run one simulation "
                              "per worker process")
        self._tmp = Path(tempfile.mkdtemp(prefix="coplan-sumo-"))
        cfg = self.sumo
        cmd = ["sumo", "-n", str(self.net_path)]
        if self.routes_path is not None:
            cmd += ["-r", str(self.routes_path)]
        cmd += ["--step-length", f"{cfg.step_length:g}", "--seed", str(self.seed),
                "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
                "--error-log", str(self._tmp / "sumo-errors.log"),
                "--collision.action", cfg.collision_action,
                "--collision.check-junctions", "true" if cfg.collision_check_junctions else "false",
                "--collision.mingap-factor", "0",
                "--time-to-teleport", f"{cfg.time_to_teleport:g}",
                "--lanechange.duration", f"{cfg.lanechange_duration:g}",
                "--ignore-junction-blocker", f"{cfg.junction_blocker_timeout:g}",
                "--pedestrian.model", cfg.pedestrian_model,
                "--ignore-route-errors", "true", "--save-state.transportables", "true",
                "--save-state.precision", "6",
                "--route-steps", "-1"] + self._extra
        _ACTIVE.append(self)
        try:
            ls.start(cmd)
        except Exception as exc:  # libsumo raises TraCIException / FatalTraCIError
            self._ls = ls
            detail = self._error_log() or str(exc)
            self.close()
            raise ConfigError(f"SUMO could not load network {str(self.net_path)!r}"
                              + (f" with routes {str(self.routes_path)!r}" if self.routes_path else "")
                              + f": {detail.strip()}") from exc
        self._ls = ls
        self._step = 0
        self.recorder = _Recorder(ls, self._sizes, self._kinds)

    def _error_log(self) -> str:
        if self._tmp is None:
            return ""
        p = self._tmp / "sumo-errors.log"
        try:
            return p.read_text(encoding="utf-8", errors="replace")[-2000:] if p.is_file() else ""
        except OSError:
            return ""

    def close(self) -> None:
        """End the simulation (idempotent); SUMO's warnings go to the debug log."""
        ls, self._ls = self._ls, None
        try:
            if ls is not None:
                try:
                    ls.close()
                except Exception as exc:  # already closed by a fatal error
                    log.debug("libsumo.close: %s", exc)
        finally:
            if self in _ACTIVE:
                _ACTIVE.remove(self)
            text = self._error_log()
            if text:
                n = text.count("Warning:")
                log.debug("SUMO reported %d warning(s); last ones:\n%s", n, text[-1000:])
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
                self._tmp = None

    @staticmethod
    def _had_persons(path: str | Path) -> bool:
        try:
            with open(path, "rb") as fh:
                return b"<person " in fh.read()
        except OSError:
            return False

    # -- stepping
    @property
    def libsumo(self):
        if self._ls is None:
            raise CoplanError("the SUMO session is not running (start it, or use it as a context manager)")
        return self._ls

    @property
    def time(self) -> float:
        """[s] SUMO's clock."""
        return float(self.libsumo.simulation.getTime())

    def step(self, record: bool = True) -> None:
        """One SUMO step (after ``before_step``); a frame is recorded every ``record_dt`` when ``record``."""
        ls = self.libsumo
        if self.before_step is not None:
            self.before_step(self)
        ls.simulationStep()
        self._step += 1
        rec = self.recorder
        rec.subscribe_new()
        if record:
            rec.note_collisions()
            if self._step % self.sumo.steps_per_frame == 0:
                rec.record(float(ls.simulation.getTime()))

    def run_until(self, t_end: float, record: bool = True) -> None:
        """Step until SUMO's clock reaches ``t_end`` [s]."""
        eps = 1e-6
        while self.time < t_end - eps:
            self.step(record)

    def run_for(self, duration: float, record: bool = True) -> None:
        self.run_until(self.time + duration, record)

    def save_state(self, path: str | Path) -> tuple:
        """Save SUMO's state (``simulation.saveState``) and a snapshot of the recorder.

        Returns the token ``load_state`` needs. SUMO re-seeds its random generators when a
        state is loaded (the generators are not saved), so every branch loaded from one
        state draws the same random numbers: two loads followed by the same commands give
        identical runs.
        """
        self.libsumo.simulation.saveState(str(path))
        return (self._step, self.recorder.snapshot())

    def load_state(self, path: str | Path, token: tuple, *, inexact_pedestrians: bool = False) -> None:
        """Go back to a state saved by ``save_state`` (recorder included).

        Pedestrians walking under the striping model do not reload exactly (SUMO 1.28.0):
        vehicles replay bit for bit from a loaded state, but two loads of one state give
        pedestrian positions up to ~0.1 m apart a few seconds later (the striping model's
        random draws are not re-seeded by the load). The saved state holds them
        (``--save-state.transportables``) and the load itself works (tested: a run with
        walking pedestrians loaded many times carries on, and the whole run is still a pure
        function of its seed and commands). So by default such a load raises CoplanError
        (a counterfactual that needs exact branches must replay the run instead); pass
        ``inexact_pedestrians=True`` where branches may differ that little (the closed loop's
        look-ahead intentions).
        """
        ls = self.libsumo
        if (not inexact_pedestrians and self.sumo.pedestrian_model == "striping"
                and (ls.person.getIDCount() or self._had_persons(path))):
            raise CoplanError("cannot load a SUMO state holding pedestrians under the striping model exactly "
                              "(their positions differ between loads); branch by replaying the run instead, or "
                              "pass inexact_pedestrians=True")
        ls.simulation.loadState(str(path))
        self._step, snap = token
        self.recorder.restore(snap)
        self.recorder.resubscribe_all()


# ----------------------------------------------------------------------- run API
def scripted_vtype(kind: str, drivers: DriverConfig | None = None, **overrides) -> dict[str, str]:
    """The vType attributes of a scripted road user of class ``kind`` (an ``AGENT_CLASSES`` key).

    Vehicles get the *mean* of every ``DriverConfig`` distribution (nothing is drawn, so a
    scripted actor does not change the generated demand of a seed); pedestrians walk at the
    mean walking speed of ``DemandConfig``. ``overrides`` are SUMO vType attributes that replace
    or extend those (e.g. ``jmIgnoreFoeProb=1``), written as given.
    """
    if kind not in AGENT_CLASSES:
        raise ConfigError(f"scripted_vtype: kind expected one of {sorted(AGENT_CLASSES)}, got {kind!r}")
    drivers = DriverConfig() if drivers is None else drivers
    cls = AGENT_CLASSES[kind]
    if kind == "pedestrian":
        walk = DemandConfig().walking_speed.mean
        attrs = {"vClass": "pedestrian", "length": _fmt(cls.length), "width": _fmt(cls.width),
                 "height": _fmt(cls.height), "guiShape": "pedestrian", "maxSpeed": _fmt(max(walk, 2.5)),
                 "desiredMaxSpeed": _fmt(walk), "speedFactor": "1", "speedDev": "0"}
    else:
        means = {name: float(getattr(drivers, name).mean) for name in _DRIVER_FIELDS}
        attrs = _vehicle_vtype(cls, drivers, means)
    attrs.update({k: (v if isinstance(v, str) else _fmt(float(v))) for k, v in overrides.items()})
    return attrs


def prepare_run(net: NetworkFiles | str | Path, duration: float, *, demand: DemandConfig, drivers: DriverConfig,
                seed: int, warmup: float, ego: EgoSpec | None, folder: Path, extra: Sequence[DemandEntry] = ()
                ) -> tuple[Path, dict[str, str], dict[str, tuple[float, float, float]], tuple[str, ...] | None]:
    """Write the routes file of a run into ``folder``; returns (routes path, kinds, sizes, ego route).

    ``extra``: scripted road users (``DemandEntry``, e.g. a closed-loop scenario's actors) added
    to the generated demand; they draw nothing from the seed's generators, so the generated
    traffic is the same with or without them. Their ids must be new; a vehicle's route is
    checked against the net (ConfigError naming the entry).
    """
    info = net_info(net)
    rng = np.random.default_rng(np.random.SeedSequence([check_seed(seed), 0x5EED]))
    demand_rng = rng if demand.seed is None else np.random.default_rng(
        np.random.SeedSequence([demand.seed, 0xDE3A]))
    ego_route = None
    if ego is not None:
        ego_route = ego.resolve_route(info, rng)
    entries = build_demand(info, warmup + duration, demand, drivers, demand_rng)
    if demand.seed is not None:  # the drivers still vary with the run's seed
        samples = _sample_drivers(drivers, rng, len(entries))
        entries = [_resample_entry(e, drivers, s) for e, s in zip(entries, samples)]
    kinds = {e.id: e.kind for e in entries}
    sizes = {e.id: (AGENT_CLASSES[e.kind].length, AGENT_CLASSES[e.kind].width, AGENT_CLASSES[e.kind].height)
             for e in entries}
    if ego is not None:
        if ego.id in kinds:
            raise ConfigError(f"EgoSpec.id {ego.id!r} collides with a generated road user's id")
        kinds[ego.id] = "car" if ego.vclass == "passenger" else ego.vclass
        sizes[ego.id] = (ego.length, ego.width, ego.height)
    for e in extra:
        if not isinstance(e, DemandEntry) or e.kind not in AGENT_CLASSES:
            raise ConfigError(f"extra: expected DemandEntry road users of a kind in {sorted(AGENT_CLASSES)}, got {e!r}")
        if e.id in kinds:
            raise ConfigError(f"extra road user id {e.id!r} collides with another road user's id")
        if e.kind != "pedestrian":
            info.check_route(e.route, f"extra road user {e.id!r} route")
        kinds[e.id] = e.kind
        sizes[e.id] = (AGENT_CLASSES[e.kind].length, AGENT_CLASSES[e.kind].width, AGENT_CLASSES[e.kind].height)
    entries = sorted([*entries, *extra], key=lambda e: e.depart)  # stable: generated before scripted in a slot
    path = write_routes(entries, folder / "routes.rou.xml", ego=ego, ego_route=ego_route)
    return path, kinds, sizes, ego_route


def _resample_entry(e: DemandEntry, drivers: DriverConfig, s: dict[str, float]) -> DemandEntry:
    if e.kind == "pedestrian":
        return e
    if e.kind == "bicycle":
        s = dict(s, max_speed=float(e.vtype["maxSpeed"]), speed_factor=1.0)
    return dataclasses.replace(e, vtype=_vehicle_vtype(AGENT_CLASSES[e.kind], drivers, s))


def record_traffic(net: NetworkFiles | str | Path, duration: float, *, demand: DemandConfig | None = None,
                   drivers: DriverConfig | None = None, seed: int = 0, warmup: float = 60.0,
                   ego: EgoSpec | None = None, sumo: SumoConfig | None = None,
                   time_origin: float = 0.0) -> TrafficRecord:
    """``run_traffic`` plus the traffic-light signals on the same frames (see there)."""
    duration = check_time("duration", duration, allow_zero=False)
    warmup = check_time("warmup", warmup, allow_zero=True)
    demand = DemandConfig() if demand is None else demand
    drivers = DriverConfig() if drivers is None else drivers
    sumo = SumoConfig() if sumo is None else sumo
    for name, obj, cls in (("demand", demand, DemandConfig), ("drivers", drivers, DriverConfig),
                           ("sumo", sumo, SumoConfig)):
        if not isinstance(obj, cls):
            raise ConfigError(f"{name}: expected a {cls.__name__}, got {type(obj).__name__}")
    if not is_finite_number(time_origin):
        raise ConfigError(f"time_origin: expected a finite time in s, got {time_origin!r}")
    folder = Path(tempfile.mkdtemp(prefix="coplan-traffic-"))
    try:
        routes, kinds, sizes, _ = prepare_run(net, duration, demand=demand, drivers=drivers, seed=seed,
                                              warmup=warmup, ego=ego, folder=folder)
        with SumoSession(net, routes, seed=seed, sumo=sumo, kinds=kinds, sizes=sizes) as sim:
            sim.run_until(warmup, record=False)
            n_frames = int(round(duration / sumo.record_dt))
            rec = sim.recorder
            while len(rec.frames) < n_frames:
                sim.step(record=True)
            truth = rec.truth(ego_id=None if ego is None else ego.id, dt=sumo.record_dt, time_origin=time_origin)
            lights = rec.lights(time_origin=time_origin)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    log.info("recorded %d frames of %d road users (seed %d)", truth.num_frames, truth.num_agents, seed)
    return TrafficRecord(truth.validate("run_traffic"), lights)


def run_traffic(net: NetworkFiles | str | Path, duration: float, *, demand: DemandConfig | None = None,
                drivers: DriverConfig | None = None, seed: int = 0, warmup: float = 60.0,
                ego: EgoSpec | None = None, sumo: SumoConfig | None = None,
                time_origin: float = 0.0) -> GroundTruth:
    """Simulate ``warmup + duration`` seconds of traffic and return the recorded ground truth.

    The first ``warmup`` seconds fill the empty net and are not recorded; then
    ``duration / record_dt`` frames are recorded, the first at SUMO time ``warmup +
    record_dt``. ``timestamps`` are SUMO's clock plus ``time_origin`` [s]. With ``ego``
    (an ``EgoSpec``; its ``depart`` is SUMO time) the ego is an ordinary
    SUMO-driven vehicle ("dataset mode") and ``truth.ego_id`` names it. Deterministic per
    (net, configs, seed).

    Raises:
        ConfigError: a bad duration/warmup/seed/config, a missing or broken net, an ego
            route that is not in the net.
        CoplanError: libsumo is missing, or another simulation runs in this process.
    """
    return record_traffic(net, duration, demand=demand, drivers=drivers, seed=seed, warmup=warmup, ego=ego,
                          sumo=sumo, time_origin=time_origin).truth


# ---------------------------------------------------------------- scene analysis
@dataclass(frozen=True)
class ConflictConfig:
    """When two road users' paths conflict (cross or merge) inside a junction.

    Agent ``a`` conflicts with the ego when a frame ``i`` of the ego and a frame ``j`` of
    ``a`` exist with the two box centres closer than ``radius``, the ego's point inside a
    junction polygon (grown by ``junction_margin``, so that the crossings at its border
    count), and ``|t_i - t_j| <= max_time_gap``; and ``a`` did not come along the ego's
    own approach (a leader or follower in the ego's lane is not a conflict: no point of
    ``a``'s path up to the conflict lies within ``radius`` of the ego's path before the
    ego's conflict point).
    """

    radius: float = 2.0  # [m]
    max_time_gap: float = 4.0  # [s]
    junction_margin: float = 2.0  # [m]

    def __post_init__(self):
        for name in ("radius", "max_time_gap"):
            v = getattr(self, name)
            if not is_finite_number(v) or v <= 0:
                raise ConfigError(f"ConflictConfig.{name}: expected > 0, got {v!r}")
        if not is_finite_number(self.junction_margin) or self.junction_margin < 0:
            raise ConfigError(f"ConflictConfig.junction_margin: expected >= 0 m, got {self.junction_margin!r}")


def _grow(poly: np.ndarray, margin: float) -> np.ndarray:
    """A polygon pushed out by ``margin`` from its centroid (enough for convex-ish junctions)."""
    if margin <= 0:
        return poly
    c = poly.mean(axis=0)
    d = poly - c
    r = np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * (r + margin) / np.maximum(r, 1e-9)


def in_junction(xy: np.ndarray, junctions: dict[str, np.ndarray] | Sequence[np.ndarray],
                margin: float = 0.0) -> np.ndarray:
    """[P] bool: which points [P,2] lie inside any junction polygon grown by ``margin`` [m]."""
    polys = junctions.values() if isinstance(junctions, dict) else junctions
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(pts.shape[0], dtype=bool)
    for poly in polys:
        out |= points_in_polygon(pts, _grow(np.asarray(poly, dtype=np.float64), margin))
    return out


def path_conflict(ego_xy: np.ndarray, ego_t: np.ndarray, xy: np.ndarray, t: np.ndarray,
                  junctions: dict[str, np.ndarray] | Sequence[np.ndarray],
                  config: ConflictConfig | None = None) -> tuple[float, float] | None:
    """The ``ConflictConfig`` rule for two paths: the ego's [P,2] points at times [P] and
    another agent's [Q,2] at [Q] (box centres, present frames only).

    Returns None, or (the ego's time at the first conflict point [s], the signed time gap
    ``t_agent - t_ego`` there [s]). "First" is in the ego's order along its path.
    """
    cfg = config or ConflictConfig()
    ego_xy = np.asarray(ego_xy, dtype=np.float64).reshape(-1, 2)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if ego_xy.shape[0] == 0 or xy.shape[0] == 0:
        return None
    e_in = in_junction(ego_xy, junctions, cfg.junction_margin)
    if not e_in.any():
        return None
    e_idx = np.flatnonzero(e_in)
    e_jxy, e_jt = ego_xy[e_idx], np.asarray(ego_t, dtype=np.float64)[e_idx]
    lo, hi = xy.min(axis=0) - cfg.radius, xy.max(axis=0) + cfg.radius
    if (hi < e_jxy.min(axis=0)).any() or (lo > e_jxy.max(axis=0)).any():
        return None  # bounding boxes apart
    return _conflict_near(ego_xy, e_idx, e_jxy, e_jt, xy, t, cfg)


def _conflict_near(ego_xy: np.ndarray, e_idx: np.ndarray, e_jxy: np.ndarray, e_jt: np.ndarray, xy: np.ndarray,
                   t: np.ndarray, cfg: ConflictConfig) -> tuple[float, float] | None:
    """The part of ``path_conflict`` after its junction and bounding-box tests: the ego's points
    in a junction ``e_jxy`` (indices ``e_idx`` into ``ego_xy``) at times ``e_jt``."""
    r2 = cfg.radius ** 2
    d2 = ((e_jxy[:, None, :] - xy[None, :, :]) ** 2).sum(axis=-1)
    gap = np.asarray(t, dtype=np.float64)[None, :] - e_jt[:, None]
    hit = (d2 < r2) & (np.abs(gap) <= cfg.max_time_gap)
    if not hit.any():
        return None
    i, j = np.argwhere(hit)[0]
    # a leader or follower on the ego's own approach: up to the conflict point its path
    # runs along the ego's path before the ego's conflict point
    ego_before = ego_xy[:int(e_idx[i])]
    before = xy[:j + 1]
    if ego_before.shape[0]:
        dd = ((before[:, None, :] - ego_before[None, :, :]) ** 2).sum(axis=-1)
        if (dd < r2).any():
            return None
    return float(e_jt[i]), float(gap[i, j])


def find_conflicts(truth: GroundTruth, ego: int, junctions: dict[str, np.ndarray] | Sequence[np.ndarray], *,
                   frames: slice = slice(None), config: ConflictConfig | None = None,
                   candidates: Iterable[int] | None = None, others: GroundTruth | None = None
                   ) -> dict[int, tuple[float, float]]:
    """Agents whose paths conflict with agent ``ego``'s in ``frames`` (rule: ``ConflictConfig``).

    The other agents come from ``others`` (same frames and times, e.g. a counterfactual
    branch of the same scene) or from ``truth`` itself. Returns agent index (in the
    truth they come from) -> (ego's time at the first conflict point [s], signed time
    gap ``t_agent - t_ego`` there [s]).
    """
    cfg = config or ConflictConfig()
    src = truth if others is None else others
    times = truth.timestamps[frames]
    e_mask = truth.present[ego, frames]
    if not e_mask.any():
        return {}
    e_xy, e_t = truth.xy[ego, frames][e_mask], times[e_mask]
    e_in = in_junction(e_xy, junctions, cfg.junction_margin)
    if not e_in.any():
        return {}
    # path_conflict for every other agent, with the ego's part computed once and the
    # bounding-box test (min / max over each agent's present points) for all agents at once
    e_idx = np.flatnonzero(e_in)
    e_jxy, e_jt = e_xy[e_idx], e_t[e_idx]
    e_lo, e_hi = e_jxy.min(axis=0), e_jxy.max(axis=0)
    ego_id = truth.ids[ego]
    s_times = src.timestamps[frames]
    s_present = src.present[:, frames]
    s_xy = src.xy[:, frames]
    lo = np.where(s_present[..., None], s_xy, np.inf).min(axis=1) - cfg.radius  # [A,2]
    hi = np.where(s_present[..., None], s_xy, -np.inf).max(axis=1) + cfg.radius
    apart = (hi < e_lo).any(axis=1) | (lo > e_hi).any(axis=1)
    ids = src.ids.tolist()
    out: dict[int, tuple[float, float]] = {}
    for a in (range(src.num_agents) if candidates is None else candidates):
        if ids[a] == ego_id:
            continue
        m = s_present[a]
        if not m.any() or apart[a]:
            continue
        c = _conflict_near(e_xy, e_idx, e_jxy, e_jt, s_xy[a][m], s_times[m], cfg)
        if c is not None:
            out[int(a)] = c
    return out


@dataclass(frozen=True)
class SceneCut:
    """One scene cut from a long run.

    Fields:
        truth:      the scene's frames (``GroundTruth.window``), ``ego_id`` = the AV
        start:      first frame of the scene in the run
        ego_id:     the AV of this scene
        target_id:  the TARGET_AGENT
        tags:       agent id -> ``Tag`` (AV, TARGET_AGENT, AGENT_2.., OTHERS) for every agent
        info:       how the scene was chosen: ``ego_reaches_junction``, ``target_conflicts``
                    (False: no conflicting agent, the target is the nearest one),
                    ``conflict_time`` [s], ``time_gap`` [s], ``num_agents``
    """

    truth: GroundTruth
    start: int
    ego_id: str
    target_id: str
    tags: dict[str, Tag]
    info: dict[str, float | int | bool] = field(default_factory=dict)


def _min_distances(truth: GroundTruth, ego: int) -> np.ndarray:
    both = truth.present & truth.present[ego][None, :]
    d = np.linalg.norm(truth.xy - truth.xy[ego][None], axis=-1)
    d = np.where(both, d, np.inf)
    return d.min(axis=1)


def cut_scenes(truth: GroundTruth, scene_s: float = 10.0, *, rng: np.random.Generator,
               min_agents: int = 3, ego_candidates: Collection[str] | None = None,
               junctions: dict[str, np.ndarray] | Sequence[np.ndarray] | None = None,
               net: NetworkFiles | str | Path | None = None, conflict: ConflictConfig | None = None,
               require_conflict: bool = False, max_extra_targets: int = 4) -> list[SceneCut]:
    """Cut a long run into consecutive ``scene_s`` windows, each with its own AV and target.

    For each window (``round(scene_s / truth.dt)`` frames, back to back):

    1. **AV**: a vehicle of ``ego_candidates`` (default: every CAR) present in every frame
       of the window and not the AV of an earlier scene. Candidates are shuffled with
       ``rng``; those whose path enters a junction come first, and the first of them with a
       conflicting agent is taken (else the first candidate).
    2. **TARGET_AGENT**: the agent whose path conflicts with the AV's (``find_conflicts``)
       earliest; without one, the nearest agent (``info["target_conflicts"] = False``), or
       the window is skipped when ``require_conflict``.
    3. **AGENT_2..**: the other conflicting agents, then the nearest ones, up to
       ``max_extra_targets``; everyone else is OTHERS.

    Windows with fewer than ``min_agents`` road users (the AV included) or without any
    candidate are skipped. Junction polygons come from ``junctions`` or from ``net``
    (without either, every point counts as inside a junction).
    """
    if not is_finite_number(scene_s) or scene_s <= 0:
        raise ConfigError(f"scene_s: expected a scene length > 0 s, got {scene_s!r}")
    n = int(round(scene_s / truth.dt))
    if n < 2:
        raise ConfigError(f"scene_s={scene_s} gives fewer than 2 frames at dt={truth.dt}")
    if not isinstance(min_agents, int) or min_agents < 1:
        raise ConfigError(f"min_agents: expected an int >= 1, got {min_agents!r}")
    if not 0 <= max_extra_targets <= 4:
        raise ConfigError(f"max_extra_targets: expected 0..4 (AGENT_2..AGENT_5), got {max_extra_targets!r}")
    if junctions is None:
        if net is not None:
            junctions = net_info(net).junctions
        else:
            lo = truth.xy[truth.present].min(axis=0) - 1.0 if truth.present.any() else np.zeros(2)
            hi = truth.xy[truth.present].max(axis=0) + 1.0 if truth.present.any() else np.ones(2)
            junctions = [np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])]
    cfg = conflict or ConflictConfig()
    allowed = None if ego_candidates is None else set(ego_candidates)
    used: set[str] = set()
    out: list[SceneCut] = []
    extra_tags = [Tag.AGENT_2, Tag.AGENT_3, Tag.AGENT_4, Tag.AGENT_5][:max_extra_targets]
    for start in range(0, truth.num_frames - n + 1, n):
        w = truth.window(start, start + n)
        if w.num_agents < min_agents:
            continue
        full = w.present.all(axis=1)
        ids = w.ids.tolist()
        cand = [i for i in range(w.num_agents) if full[i] and ids[i] not in used
                and (ids[i] in allowed if allowed is not None else
                     (w.types[i] == AgentType.VEHICLE and w.sub_types[i] == SubType.CAR))]
        if not cand:
            continue
        order = [cand[k] for k in rng.permutation(len(cand))]
        inside = in_junction(w.xy[order].reshape(-1, 2), junctions, 0.0).reshape(len(order), -1)
        reaches = {i: bool(inside[k].any()) for k, i in enumerate(order)}
        order.sort(key=lambda i: not reaches[i])  # stable: junction-reaching first, shuffled within
        chosen, conflicts = None, {}
        for i in order:
            if not reaches[i]:
                break
            c = find_conflicts(w, i, junctions, config=cfg)
            if c:
                chosen, conflicts = i, c
                break
        if chosen is None:
            if require_conflict:
                continue
            chosen = order[0]
        dmin = _min_distances(w, chosen)
        if conflicts:
            ranked = sorted(conflicts, key=lambda a: (conflicts[a][0], abs(conflicts[a][1])))
            target = ranked[0]
            rest = ranked[1:]
        else:
            others = [a for a in np.argsort(dmin, kind="stable").tolist() if a != chosen and np.isfinite(dmin[a])]
            if not others:
                continue
            target, rest = others[0], []
        nearest = [a for a in np.argsort(dmin, kind="stable").tolist()
                   if a not in (chosen, target) and a not in rest and np.isfinite(dmin[a])]
        extras = (rest + nearest)[:len(extra_tags)]
        tags = {aid: Tag.OTHERS for aid in ids}
        tags[ids[chosen]] = Tag.AV
        tags[ids[target]] = Tag.TARGET_AGENT
        for a, tag in zip(extras, extra_tags):
            tags[ids[a]] = tag
        used.add(ids[chosen])
        info = {"ego_reaches_junction": reaches[chosen], "target_conflicts": bool(conflicts),
                "conflict_time": conflicts[target][0] if conflicts else float("nan"),
                "time_gap": conflicts[target][1] if conflicts else float("nan"),
                "num_agents": w.num_agents}
        out.append(SceneCut(truth=dataclasses.replace(w, ego_id=ids[chosen]), start=start, ego_id=ids[chosen],
                            target_id=ids[target], tags=tags, info=info))
    return out
