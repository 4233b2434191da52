"""Closed-loop scenario categories: what each benchmark episode asks of the driver, stated once.

``CATEGORIES`` is the registry: one ``ScenarioCategory`` subclass per category, whose docstring
says what makes it hard (``describe()``), built once. ``make_scenarios`` turns a benchmark seed
into ``Scenario`` s, the categories taking turns::

    scenarios = make_scenarios(12, seed=0)                       # 2 of each category
    scenarios = make_scenarios(4, seed=0, categories=("occluded_left_turn",))
    scenarios[0].category, scenarios[0].actors, scenarios[0].events

======================  ==============================================================
category                in one line (the class docstrings say why each is hard)
======================  ==============================================================
occluded_left_turn      unprotected left turn; a truck in the opposite turn bay hides
                        the oncoming platoon from the vehicle (the roadside unit sees it)
occluded_pedestrian     straight over a zebra; a truck stopped in the next lane hides a
                        pedestrian who steps out in front of it
impolite_driver         straight on the major road; a minor-road driver ignores the
                        ego's right of way and crosses in front of it
hard_braking_lead       following a car on the major road; it brakes at 6-8 m/s^2 to a
                        stop, stands 1-2 s and drives on
dense_junction          from the minor road of the four-way priority junction across 400
                        vehicles per hour from each major arm
free_run                sparse traffic along the major road of a T-junction: the control
======================  ==============================================================

**Reproducible.** Scenario ``i`` of a benchmark seed ``S`` has category ``categories[i %
len(categories)]`` and SUMO seed drawn from ``SeedSequence([S, i])`` in ``[10000, 2**31)``
(never one of ``RESERVED_SEEDS``, the training / validation seeds used elsewhere); everything
the category draws (the ego's route among its routes, the scripted road users' timing, speeds
and gaps, the braking) comes from a generator spawned from that sequence. The same ``(n, seed,
categories)`` give equal scenarios on any machine; the background traffic is the seed's
generated demand (``coplan.sim.traffic``), which the scripted road users do not change.

**Times** in a scenario are relative to the ego's departure (``t = 0``): the episode
(``coplan.sim.closed_loop.run_episode``) puts the ego's departure at ``warmup - pre_roll``
SUMO seconds, so with the default 30 s warm-up and 4 s pre-roll the hand-over to the planner is
at ``t = 4 s``. A scripted road user departing before the run starts (``t < -(warmup -
pre_roll)``) departs at the start (a truck parked for the whole episode).

**The ego** departs ``ego_start`` metres before the stop line of its approach (on the lane
``ego_depart_lane``, at the speed limit); SUMO drives it for the pre-roll, so it is handed over
some 40-50 m before the stop line. The roadside unit stands at the junction centre (as in the
simulated dataset), on the arterial on a pole at its south-west corner (``RSU_OFFSETS``). The
goal (``coplan.sim.closed_loop``) lies 20 m into the route's exit lane, which the route's lane
chain reaches. Each category's ``duration`` (the
longest episode after the hand-over) is long enough for SUMO's own IDM driver to finish nearly
every episode (``coplan benchmark closed-loop --rows e`` measures it per category, with confidence
intervals).
"""
from __future__ import annotations

import dataclasses
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplan.errors import ConfigError
from coplan.sim.networks import NETWORKS, IntersectionSpec, NetworkFiles, build_network
from coplan.sim.traffic import DemandConfig, DemandEntry, NetInfo, SumoSession, net_info, scripted_vtype

__all__ = ["RESERVED_SEEDS", "ARTERIAL", "NETWORK_SPECS", "RSU_OFFSETS", "network_files", "BrakeEvent", "ScenarioScript",
           "Scenario", "ScenarioCategory", "CATEGORIES", "make_scenarios"]

RESERVED_SEEDS = frozenset({101, 102, 103, 901, 902, 903})  # training / validation seeds used elsewhere
_SEED_MIN = 10_000  # derived seeds start here: never a reserved seed
_JUNCTION = "C"  # the junction node of every preset (coplan.sim.networks)

#: Unsignalised arterial: two lanes and a left-turn bay each way (so that a truck can stand in one lane
#: without closing the road), major road east-west, a zebra (pedestrians first) over the west arm.
ARTERIAL = IntersectionSpec(kind="priority_4way", lanes=2, left_turn_lane=True, speed_limit=13.89,
                            zebra_arms=("W",))
#: every network a scenario may run on: the dataset presets plus the arterial
NETWORK_SPECS: dict[str, IntersectionSpec] = {**NETWORKS, "arterial_priority": ARTERIAL}
#: [m] where the roadside unit stands, from the junction centre, on nets where it is not at the centre
#: (the simulated dataset's place): on the arterial a pole at the south-west corner, from where it sees
#: past a truck in the opposite left-turn bay (from the centre the truck stands in its line of sight)
RSU_OFFSETS: dict[str, tuple[float, float]] = {"arterial_priority": (-13.0, -13.0)}

#: the background traffic of the categories (per arm): lighter than the dataset's default (450 vehicles and
#: 80 pedestrians per hour), which brings the junctions to a standstill behind turning queues and crossing
#: pedestrians, and fewer trucks and buses (3 % each: they accelerate at half a car's rate); no bicycles (on
#: a net without bicycle lanes they ride the road at 5 m/s and hold every lane up)
BACKGROUND = DemandConfig(vehicle_rate=250.0, car_share=0.85, van_share=0.09, truck_share=0.03, bus_share=0.03,
                          bicycle_rate=0.0, pedestrian_rate=15.0)

_NET_FILES: dict[tuple[str, str], NetworkFiles] = {}


def network_files(net: str, nets_dir: str | Path | None = None) -> NetworkFiles:
    """The network ``net`` (a key of ``NETWORK_SPECS``), built (or reused from the cache) under
    ``nets_dir`` (default: ``$TMPDIR/coplan-nets``); cached per process."""
    if net not in NETWORK_SPECS:
        raise ConfigError(f"net: expected one of {sorted(NETWORK_SPECS)}, got {net!r}")
    folder = str(Path(nets_dir) if nets_dir is not None else Path(tempfile.gettempdir()) / "coplan-nets")
    key = (net, folder)
    if key not in _NET_FILES:
        _NET_FILES[key] = build_network(NETWORK_SPECS[net], folder)
    return _NET_FILES[key]


# ----------------------------------------------------------------------- scripted events
@dataclass(frozen=True)
class BrakeEvent:
    """A scripted hard brake: from ``start`` the vehicle ``vehicle`` decelerates at ``decel`` to a
    stop (SUMO's deceleration limit lifted, its leader gap and right of way kept), stands, and at
    ``release`` SUMO's car-following model takes it back (times [s] after the ego's departure)."""

    vehicle: str
    start: float  # [s]
    decel: float  # [m/s^2]
    release: float  # [s]

    def __post_init__(self):
        if not (math.isfinite(self.decel) and self.decel > 0):
            raise ConfigError(f"BrakeEvent.decel: expected a deceleration > 0 m/s^2, got {self.decel!r}")
        if not (math.isfinite(self.start) and math.isfinite(self.release) and self.release > self.start):
            raise ConfigError(f"BrakeEvent: expected start < release, got {self.start!r}, {self.release!r}")


_BRAKE_SPEED_MODE = 0b11011  # SUMO speed mode: safe gap, accel limit, right of way, red lights; no decel limit
_DEFAULT_SPEED_MODE = 31


class ScenarioScript:
    """The scenario's scripted commands, applied before every SUMO step (``SumoSession.before_step``).

    Stateless: each step's command depends only on the SUMO time and the vehicle's current
    speed (``setSpeed(max(0, v - decel * dt))`` while braking, then held at 0; released once,
    at the release step), so a look-ahead branch (save, run ahead, load back) replays the same
    commands as the run itself.

    Args:
        events: ``BrakeEvent`` s.
        origin: [s] SUMO time of the ego's departure (the events' ``t = 0``).
        dt:     [s] SUMO step.
    """

    def __init__(self, events, origin: float, dt: float):
        self.dt = float(dt)
        self._events = [(e.vehicle, int(round((origin + e.start) / dt)), int(round((origin + e.release) / dt)),
                         float(e.decel)) for e in events]

    def __bool__(self) -> bool:
        return bool(self._events)

    def __call__(self, session: SumoSession) -> None:
        ls = session.libsumo
        k = int(round(session.time / self.dt))
        present = None
        for vid, k0, k1, decel in self._events:
            if not k0 <= k <= k1:
                continue
            present = set(ls.vehicle.getIDList()) if present is None else present
            if vid not in present:
                continue
            if k < k1:
                ls.vehicle.setSpeedMode(vid, _BRAKE_SPEED_MODE)
                ls.vehicle.setSpeed(vid, max(0.0, float(ls.vehicle.getSpeed(vid)) - decel * self.dt))
            else:
                ls.vehicle.setSpeed(vid, -1.0)
                ls.vehicle.setSpeedMode(vid, _DEFAULT_SPEED_MODE)


# ------------------------------------------------------------------------------ scenario
@dataclass(frozen=True)
class Scenario:
    """One closed-loop episode's setting (times [s] after the ego's departure).

    Fields:
        index:          position in the benchmark
        seed:           SUMO seed (>= 10000, never in ``RESERVED_SEEDS``)
        category:       a key of ``CATEGORIES``
        net:            a key of ``NETWORK_SPECS``
        route:          the ego's SUMO edges; turn: 'l', 's' or 'r'
        duration:       [s] longest episode after the hand-over
        ego_depart_pos: [m] along the route's first edge where the ego departs
        ego_depart_lane: SUMO departLane of the ego ("best" or a lane index)
        demand:         the generated background traffic
        actors:         scripted road users (``DemandEntry``, ``depart`` relative to the ego's
                        departure; a ``stop`` parks a vehicle)
        events:         scripted commands (``BrakeEvent``)
        rsu_position:   [m] map-frame position of the roadside unit; None: the junction centre
    """

    index: int
    seed: int
    category: str
    net: str
    route: tuple[str, ...]
    turn: str
    duration: float = 20.0
    ego_depart_pos: float | None = None
    ego_depart_lane: str = "best"
    demand: DemandConfig = field(default_factory=DemandConfig)
    actors: tuple[DemandEntry, ...] = ()
    events: tuple[BrakeEvent, ...] = ()
    rsu_position: tuple[float, float] | None = None

    def as_dict(self) -> dict:
        """JSON-ready: every field (the demand as its fields, the actors and events as dicts)."""
        d = {"index": self.index, "seed": self.seed, "category": self.category, "net": self.net,
             "route": list(self.route), "turn": self.turn, "duration": self.duration,
             "ego_depart_pos": self.ego_depart_pos, "ego_depart_lane": self.ego_depart_lane,
             "demand": dataclasses.asdict(self.demand),
             "actors": [dataclasses.asdict(a) for a in self.actors], "events": [dataclasses.asdict(e) for e in self.events],
             "rsu_position": None if self.rsu_position is None else list(self.rsu_position)}
        return d


# ---------------------------------------------------------------------------- categories
def _approach_length(info: NetInfo, route: tuple[str, ...]) -> float:
    """[m] from the start of the route's first edge to the stop line at the junction."""
    total = 0.0
    for edge in route:
        total += info.edge_lengths[edge]
        if info.edge_to_node.get(edge) == _JUNCTION:
            return total
    raise ConfigError(f"route {route} does not lead into the junction {_JUNCTION!r}")


@dataclass(frozen=True)
class ScenarioCategory:
    """A kind of episode. Subclasses set the fields and ``actors``; the class docstring says what
    makes the category hard (``describe()``).

    net:          the network (``NETWORK_SPECS``)
    routes:       the ego's candidate routes (drawn uniformly); empty: ``route_filter``
    route_filter: (first edge prefixes, turns) the ego's routes are taken from when ``routes`` is empty
    ego_start:    [m] the ego departs this far before the stop line of its approach
    ego_depart_lane: SUMO departLane of the ego
    duration:     [s] longest episode after the hand-over
    demand:       the background traffic
    """

    name: str = ""
    net: str = "priority_4way"
    routes: tuple[tuple[str, ...], ...] = ()
    route_filter: tuple[tuple[str, ...], str] = ((), "lsr")
    ego_start: float = 95.0  # [m]
    ego_depart_lane: str = "best"
    duration: float = 20.0  # [s]
    demand: DemandConfig = field(default_factory=lambda: BACKGROUND)

    def describe(self) -> str:
        """What makes the category hard (its docstring, one paragraph)."""
        return " ".join((type(self).__doc__ or "").split())

    def ego_routes(self, info: NetInfo) -> list[tuple[str, ...]]:
        if self.routes:
            return [info.check_route(r, f"category {self.name!r} route") for r in self.routes]
        starts, turns = self.route_filter
        out = [r for arm in sorted(info.vehicle_routes) for r, turn in info.vehicle_routes[arm]
               if turn in turns and (not starts or r[0].split("_")[0] in starts)]
        if not out:
            raise ConfigError(f"category {self.name!r}: no route of {self.net!r} matches {self.route_filter}")
        return out

    def actors(self, info: NetInfo, route: tuple[str, ...], rng: np.random.Generator
               ) -> tuple[tuple[DemandEntry, ...], tuple[BrakeEvent, ...]]:
        """The scripted road users and events of one scenario (none by default)."""
        return (), ()

    def build(self, index: int, seed: int, rng: np.random.Generator, nets_dir=None) -> Scenario:
        info = net_info(network_files(self.net, nets_dir).net_path)
        routes = self.ego_routes(info)
        route = routes[int(rng.integers(len(routes)))]
        turn = next(t for r, t in (x for arm in info.vehicle_routes.values() for x in arm) if r == route)
        depart_pos = _approach_length(info, route) - self.ego_start
        if not 0.0 <= depart_pos <= info.edge_lengths[route[0]]:
            raise ConfigError(f"category {self.name!r}: ego_start={self.ego_start} m puts the ego off the first "
                              f"edge {route[0]!r} of {route}")
        actors, events = self.actors(info, route, rng)
        spec, offset = NETWORK_SPECS[self.net], RSU_OFFSETS.get(self.net)
        rsu = None if offset is None else (spec.x0 + offset[0], spec.y0 + offset[1])
        return Scenario(index=index, seed=seed, category=self.name, net=self.net, route=route, turn=turn,
                        duration=self.duration, ego_depart_pos=round(depart_pos, 2),
                        ego_depart_lane=self.ego_depart_lane, demand=self.demand, actors=actors, events=events,
                        rsu_position=rsu)


def _vehicle(aid: str, kind: str, depart: float, route, **kw) -> DemandEntry:
    overrides = kw.pop("vtype", {})
    return DemandEntry(aid, kind, round(float(depart), 1), tuple(route), scripted_vtype(kind, **overrides), **kw)


def _parked_truck(aid: str, lane: str, info: NetInfo, route: tuple[str, ...]) -> DemandEntry:
    """A truck standing at the end of ``lane`` (front 1 m before the stop line) for the whole run."""
    edge, index = lane.rsplit("_", 1)
    end = info.edge_lengths[edge] - 1.0
    return _vehicle(aid, "truck", -1e4, route, depart_lane=index, depart_pos=end, depart_speed="0",
                    stop=(lane, end, 1e5))


@dataclass(frozen=True)
class OccludedLeftTurn(ScenarioCategory):
    """Unprotected left turn off the major road of the arterial, across a platoon of 2-3 oncoming
    cars in the inner through lane, timed to meet the ego at the junction. A truck waits in the
    opposite left-turn bay for the whole episode: from the ego's roof sensor (1.9 m) at the stop
    line it hides that lane from about 30 m to the sensor's 70 m range, so a car at 50 km/h
    appears some 2 s before it reaches the ego's path; the roadside unit (6 m up, at the junction)
    sees over it. A predictor that only has the vehicle's view, or that does not expect the hidden cars
    to keep coming, turns into them."""

    name: str = "occluded_left_turn"
    net: str = "arterial_priority"
    routes: tuple[tuple[str, ...], ...] = (("W_approach", "W_in", "N_out"),)
    duration: float = 30.0
    # no background traffic from the east: its left-turners would queue behind the truck for good and block
    # the oncoming lanes; the platoon is the oncoming traffic
    demand: DemandConfig = field(default_factory=lambda: dataclasses.replace(BACKGROUND,
                                                                             arm_vehicle_scale=(("E_end", 0.0),)))

    def actors(self, info, route, rng):
        truck = _parked_truck("parked_truck", "E_in_3", info, ("E_in", "S_out"))
        oncoming = ("E_approach", "E_in", "W_out")
        # the ego reaches its stop line ~7.5 s after departing; the platoon needs ~9 s from the arm's end
        t = 7.5 - _approach_length(info, oncoming) / 13.89 + float(rng.uniform(-2.0, 2.0))
        cars = []
        for k in range(int(rng.integers(2, 4))):  # in the inner through lane, the one the truck hides; they stay in it
            cars.append(_vehicle(f"oncoming_{k}", "car", t, oncoming, depart_lane="2",
                                 vtype={"lcKeepRight": "0", "lcSpeedGain": "0"}))
            t += float(rng.uniform(1.5, 3.0))
        return (truck, *cars), ()


@dataclass(frozen=True)
class OccludedPedestrian(ScenarioCategory):
    """Straight across the arterial's junction in the left through lane, over a zebra crossing
    (pedestrians have the right of way). A truck stands in the right lane at the stop line; a
    pedestrian walking along the sidewalk beside it steps onto the crossing timed to reach the
    ego's lane about when the ego does. From the ego the truck hides the pedestrian until they
    walk out in front of it; the roadside unit sees them all along. Constant velocity predicts
    the pedestrian's path, but only from the moment someone sees them."""

    name: str = "occluded_pedestrian"
    net: str = "arterial_priority"
    routes: tuple[tuple[str, ...], ...] = (("W_approach", "W_in", "E_out"),)
    ego_depart_lane: str = "2"  # the left through lane (lane 1, on the right, holds the truck)
    duration: float = 25.0

    def actors(self, info, route, rng):
        truck = _parked_truck("parked_truck", "W_in_1", info, ("W_in", "E_out"))
        speed = float(rng.uniform(1.1, 1.5))  # [m/s]
        before = float(rng.uniform(3.0, 7.0))  # [m] on the sidewalk before the corner
        # to the middle of the ego's lane: the sidewalk, ~3 m of walking area, 1.5 lanes of road
        walk = before + 3.0 + 1.5 * NETWORK_SPECS[self.net].lane_width
        meet = 7.3 + float(rng.uniform(-1.0, 2.0))  # [s] the ego reaches the crossing ~7.3 s after departing
        ped = DemandEntry("crossing_ped", "pedestrian", round(meet - walk / speed, 1), ("W_in", "W_out"),
                          scripted_vtype("pedestrian", desiredMaxSpeed=speed),
                          depart_pos=info.edge_lengths["W_in"] - before, arrival_pos=5.0)
        return (truck, ped), ()


@dataclass(frozen=True)
class ImpoliteDriver(ScenarioCategory):
    """Straight along the major road of the arterial. A driver on the minor road ignores the ego's
    right of way (SUMO ``jmIgnoreFoeProb`` 1 at any speed, ``impatience`` 1, no gap it waits for)
    and crosses, timed to reach the ego's path within a second of the ego. A predictor that learned
    that minor-road traffic yields predicts it stopping at the line."""

    name: str = "impolite_driver"
    net: str = "arterial_priority"
    routes: tuple[tuple[str, ...], ...] = (("W_approach", "W_in", "E_out"),)

    def actors(self, info, route, rng):
        arm = ("S_approach", "S_in", "N_out") if rng.random() < 0.5 else ("N_approach", "N_in", "S_out")
        speed = NETWORK_SPECS[self.net].speed_limit
        ego_meet = (self.ego_start + 4.0) / speed  # [s] the ego reaches the crossing path
        t = ego_meet - (_approach_length(info, arm) + 4.0) / speed + float(rng.uniform(-1.0, 1.0))
        rude = _vehicle("impolite", "car", t, arm, vtype={"jmIgnoreFoeProb": 1.0, "jmIgnoreFoeSpeed": 50.0,
                                                         "impatience": 1.0, "jmTimegapMinor": 0.0,
                                                         "speedFactor": 1.0})
        return (rude,), ()


@dataclass(frozen=True)
class HardBrakingLead(ScenarioCategory):
    """Following a car in the right lane of the arterial's major road, departing 20-30 m behind it
    at the speed limit (50 km/h). 5-7 s after the ego departs (1-3 s after the hand-over) the lead
    brakes at 6-8 m/s^2 to a stop, stands 1-2 s and drives on. Replanning every 0.5 s on a
    prediction that keeps the lead's speed leaves too little room; the gap must be kept for a
    braking lead."""

    name: str = "hard_braking_lead"
    net: str = "arterial_priority"
    routes: tuple[tuple[str, ...], ...] = (("W_approach", "W_in", "E_out"),)
    ego_start: float = 120.0  # [m] far enough that the braking happens before the junction
    duration: float = 25.0  # 22 s: the IDM ego timed out in 1 of 30 (it needed 22.1 s)
    ego_depart_lane: str = "1"  # the right through lane, the lead's

    def actors(self, info, route, rng):
        pos = _approach_length(info, route) - self.ego_start + float(rng.uniform(20.0, 30.0))
        # the lead keeps its lane: braking, SUMO's speed-gain change would take it half into the left lane, where
        # it stands turned ~30 deg (SUMO's angle mid-change at low speed), its box across the ego's lane
        lead = _vehicle("lead", "car", 0.0, route, depart_pos=pos, depart_lane=self.ego_depart_lane,
                        vtype={"lcKeepRight": "0", "lcSpeedGain": "0"})
        start = float(rng.uniform(5.0, 7.0))
        brake = BrakeEvent("lead", start=round(start, 1), decel=round(float(rng.uniform(6.0, 8.0)), 2),
                           release=round(start + 2.5 + float(rng.uniform(1.0, 2.0)), 1))
        return (lead,), (brake,)


@dataclass(frozen=True)
class DenseJunction(ScenarioCategory):
    """From a minor arm of the arterial's four-way priority junction straight across or left
    through the major road's traffic: 400 vehicles per hour from each major arm (1.6 times the
    other categories', on two lanes each way), pedestrians included; hardly anyone queues on the
    minor arm ahead of the ego. The gaps are short; accepting one needs the crossing cars' arrival
    times right, and holding back for every one of them never gets the ego across."""

    name: str = "dense_junction"
    net: str = "arterial_priority"
    route_filter: tuple[tuple[str, ...], str] = (("N", "S"), "sl")
    duration: float = 45.0  # 35 s: the IDM ego timed out in 2 of 30 (make_scenarios(180, 1): it needed 38 and 63 s)
    demand: DemandConfig = field(default_factory=lambda: dataclasses.replace(
        BACKGROUND, vehicle_rate=400.0, arm_vehicle_scale=(("N_end", 0.05), ("S_end", 0.05))))


@dataclass(frozen=True)
class FreeRun(ScenarioCategory):
    """Sparse traffic (100 vehicles and 15 pedestrians per hour and arm) at the T-junction, along
    the major road (straight, or right into the stem): the control. Nothing here needs a good
    prediction; a planner that fails these fails on its own."""

    name: str = "free_run"
    net: str = "t_junction"
    route_filter: tuple[tuple[str, ...], str] = (("E", "W"), "sr")  # the major road, nothing to yield to
    demand: DemandConfig = field(default_factory=lambda: dataclasses.replace(BACKGROUND, vehicle_rate=100.0))


#: the registry: category name -> its (built) ``ScenarioCategory``
CATEGORIES: dict[str, ScenarioCategory] = {c.name: c for c in (
    OccludedLeftTurn(), OccludedPedestrian(), ImpoliteDriver(), HardBrakingLead(), DenseJunction(), FreeRun())}


def make_scenarios(n: int, seed: int, *, categories: tuple[str, ...] | None = None,
                   nets_dir: str | Path | None = None) -> list[Scenario]:
    """``n`` scenarios from the benchmark ``seed`` (deterministic; see the module docstring).

    Args:
        n:          number of scenarios.
        seed:       benchmark seed (>= 0).
        categories: names in ``CATEGORIES``, taking turns (default all, in registry order).
        nets_dir:   where the networks are built (``network_files``).
    Raises:
        ConfigError: n < 1, a negative seed, an unknown category.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"scenarios: expected an int >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    cats = tuple(CATEGORIES) if categories is None else tuple(categories)
    if not cats or any(c not in CATEGORIES for c in cats):
        raise ConfigError(f"categories: expected names among {list(CATEGORIES)}, got {list(cats)!r}")
    out = []
    for i in range(n):
        ss = np.random.SeedSequence([seed, i])
        s = int(ss.generate_state(1, dtype=np.uint32)[0]) % (2**31 - _SEED_MIN) + _SEED_MIN
        assert s not in RESERVED_SEEDS
        rng = np.random.default_rng(ss.spawn(1)[0])
        out.append(CATEGORIES[cats[i % len(cats)]].build(i, s, rng, nets_dir))
    return out
