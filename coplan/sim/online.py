"""Online scenes: the planner's ``Scene`` built from the co-simulation's ground truth, step by step.

In closed loop nothing is read from disk: each replan builds the scene from the last
frames of ground truth (``coplan.sim.cosim.Observation.history``) along the very path a
simulated TFD fragment takes (``coplan.sim.dataset``) and then the data path
(``coplan.data.samples``), only cut to the frames known *now*::

    context = OnlineContext.from_network(files)        # map, buildings, roadside unit, signal heads
    scene = scene_from_observation(obs, lights, context, V2XLinkConfig(delay=0.5), rng)
    result = coplan.plan(scene, predictor, goal_xy=goal)

One call does, in this order (the random draws come from ``rng`` in this order, so the
same truth, config and seed give the same scene):

1. **Infrastructure view** (``OnlineConfig.use_infrastructure``): the roadside sensor at
   the junction centre senses the whole history it is given (``infrastructure_view``,
   occlusion by buildings and road users), the result goes through the V2X link
   (``apply_link``: the delay in whole frames, extra noise, packet loss) and is then cut
   to the window, as ``coplan.sim.dataset`` does for a run. With a delay of ``d`` frames
   the history must hold ``window + d`` frames for the window to be fully covered
   (``OnlineConfig.history_frames``); otherwise its first frames carry no infrastructure
   data, exactly as at the start of a recorded run.
2. **Vehicle view**: the ego's sensor on the window (``vehicle_view``: 70 m, 360 deg,
   occlusion; its own rows exact, tag AV).
3. **Fragment**: both views as TFD trajectory tables (``Detections.to_table``; the
   roadside clock offset ``INFRA_CLOCK_OFFSET``) and the signal heads' table
   (``coplan.sim.dataset.traffic_light_table``), the same writer code as the dataset.
4. **Sample**: ``coplan.data.samples.build_samples`` on that fragment with a time base
   whose only current frame is the last window frame (``OnlineConfig.time_config``: the
   16 x 0.2 s history, the fusion run on the window only, the map crop around the ego);
   no TARGET_AGENT is needed and an empty road is a valid scene. There is no future:
   ``scene.future`` is None.
5. **Intentions** (``OnlineConfig.intentions``): the infrastructure's intentions of the
   others (``intentions_from_truth``: their ground-truth futures at 5 Hz, a random-walk
   error of ``intention_noise`` at 5 s; never the ego), made at the capture time
   ``now - delay`` for the agents whose infrastructure row captured then has arrived, put
   through the link (``apply_link_to_prediction``: stamped with the arrival time, position
   noise; a lost message, probability ``packet_loss``, gives no intentions) and renamed to
   the scene's FUSED track ids (``coplan.data.intentions.attach_intentions``: the fused track
   stitched with the infrastructure track; unmatched ones are left out, as is the ego).
   The future comes from a ``GroundTruth`` that extends past now (``future_truth``; the
   closed loop gets it from a SUMO look-ahead, ``coplan.sim.closed_loop``).
6. **Ground-truth future** (``OnlineConfig.ground_truth_future``; the benchmark's oracle):
   ``scene.future`` [A,F,2] / ``scene.future_valid`` [A,F] hold the true positions of each
   fused agent at ``now + k dt`` (k = 1..F, 5 Hz) from ``future_truth``, without noise or
   delay. A fused track is the true road user its sensor id names (``Detections.truth_of``
   of the vehicle's or the infrastructure's view); the ego's row and steps after a road user
   left the net are not valid. No random draw is made.

``scene.v2x`` records the link (``V2XLinkConfig.meta``: capture time ``now - delay``);
with ``use_infrastructure=False`` the scene is the vehicle's own view only: no
infrastructure track, no intentions, ``V2XMeta(now, 0)``.

Each replan senses its window afresh: the sensor noise of a past frame is redrawn at the
next replan (the offline dataset senses each 10 s fragment once; the statistics are the
same, the rows are not carried over between replans).
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from coplan.config import MapConfig, SampleConfig, TimeConfig
from coplan.data.checks import check_instance, check_rng
from coplan.data.intentions import attach_intentions
from coplan.data.samples import build_samples
from coplan.data.schema import TRAJECTORY_COLUMNS
from coplan.data.tfd import Fragment, as_trajectory_table
from coplan.data.v2x import V2XLinkConfig, apply_link, apply_link_to_prediction
from coplan.errors import ConfigError, CoplanError, ShapeError
from coplan.sim.dataset import CITY, INFRA_CLOCK_OFFSET, INTERSECT_ID, lane_ends, traffic_light_table
from coplan.sim.intentions import intentions_from_truth
from coplan.sim.sensors import (Detections, InfrastructureSensorConfig, VehicleSensorConfig,
                                infrastructure_view, vehicle_view)
from coplan.sim.traffic import LightStates
from coplan.sim.truth import GroundTruth
from coplan.types import MapData, Scene, V2XMeta

log = logging.getLogger(__name__)

__all__ = ["OnlineConfig", "OnlineContext", "scene_from_truth", "scene_from_observation"]

_T_TOL = 1e-6  # [s] two timestamps closer than this are the same frame


@dataclass(frozen=True)
class OnlineConfig:
    """How an online scene is built (see the module docstring).

    sample:             time base (16 x 0.2 s history at 10 Hz raw), fusion and map crop; the
                        current-frame fields of ``sample.time`` are replaced (``time_config``)
    vehicle_sensor:     the ego's sensor
    infra_sensor:       the roadside unit (its position defaults to the junction centre)
    use_infrastructure: False: the vehicle's own view only (no infrastructure, no intentions)
    intentions:         fill ``scene.infra_prediction`` (needs ``future_truth``)
    intention_noise:    [m] std of the intentions' error at the last point (as the dataset)
    ground_truth_future: fill ``scene.future`` with the others' true future (needs ``future_truth``)
    """

    sample: SampleConfig = field(default_factory=SampleConfig)
    vehicle_sensor: VehicleSensorConfig = field(default_factory=VehicleSensorConfig)
    infra_sensor: InfrastructureSensorConfig = field(default_factory=InfrastructureSensorConfig)
    use_infrastructure: bool = True
    intentions: bool = False
    intention_noise: float = 0.5  # [m]
    ground_truth_future: bool = False

    def __post_init__(self):
        for name, cls in (("sample", SampleConfig), ("vehicle_sensor", VehicleSensorConfig),
                          ("infra_sensor", InfrastructureSensorConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"OnlineConfig.{name}: expected a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
        for name in ("use_infrastructure", "intentions", "ground_truth_future"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"OnlineConfig.{name}: expected a bool, got {getattr(self, name)!r}")
        if self.intentions and not self.use_infrastructure:
            raise ConfigError("OnlineConfig: intentions come from the infrastructure; they need "
                              "use_infrastructure=True")
        if not (isinstance(self.intention_noise, (int, float)) and math.isfinite(self.intention_noise)
                and self.intention_noise >= 0):
            raise ConfigError(f"OnlineConfig.intention_noise: expected >= 0 m, got {self.intention_noise!r}")

    @property
    def window_frames(self) -> int:
        """Raw frames of one scene's history window: ``stride * (history_steps - 1) + 1`` (31)."""
        tc = self.sample.time
        return tc.stride * (tc.history_steps - 1) + 1

    @property
    def time_config(self) -> TimeConfig:
        """The data path's time base for one window: its last frame is the only current frame."""
        w = self.window_frames
        return dataclasses.replace(self.sample.time, first_current_frame=w - 1, last_current_frame=w - 1,
                                   observed_frames=w)

    def history_frames(self, link: V2XLinkConfig, dt: float | None = None) -> int:
        """Frames of ground truth a scene should get: the window plus the link's delay in frames."""
        dt = self.sample.time.raw_dt if dt is None else dt
        return self.window_frames + link.delay_steps(dt)


@dataclass(frozen=True)
class OnlineContext:
    """What does not change between the scenes of one network.

    map:            the whole segmented HD map (``segment_map`` of ``net_to_hdmap``)
    buildings:      list of [N,2] building footprints [m] (occluders)
    infra_position: [2] the roadside unit [m] (the junction centre; ``infra_sensor.position`` wins)
    lane_end:       incoming lane id -> (x, y of its end, compass direction): the signal heads
    """

    map: MapData
    buildings: tuple[np.ndarray, ...]
    infra_position: np.ndarray
    lane_end: dict[str, tuple[float, float, str]]

    @classmethod
    def from_network(cls, net, map_config: MapConfig = MapConfig()) -> "OnlineContext":
        """Build it from a network (``NetworkFiles``, a preset already built, or a .net.xml path).

        The roadside unit stands at the mean of the junction-polygon centres, as in
        ``simulate_dataset``.
        """
        from coplan.data.mapfeatures import segment_map
        from coplan.sim.netmap import net_to_hdmap
        from coplan.sim.networks import NetworkFiles, load_buildings
        from coplan.sim.traffic import net_info

        if isinstance(net, NetworkFiles):
            net_path, bpath = Path(net.net_path), net.buildings_path
        else:
            net_path, bpath = Path(net), None
        hdmap = net_to_hdmap(net_path)
        buildings = tuple(load_buildings(bpath)) if bpath else ()
        junctions = net_info(net_path).junctions
        if junctions:
            centre = np.mean([poly.mean(axis=0) for poly in junctions.values()], axis=0)
        else:
            centre = np.mean(np.concatenate([lane.centerline for lane in hdmap.lanes.values()]), axis=0)
        return cls(map=segment_map(hdmap, map_config), buildings=buildings,
                   infra_position=np.asarray(centre, dtype=np.float64), lane_end=lane_ends(hdmap))


def _empty_trajectory_table() -> pd.DataFrame:
    numeric = {"timestamp": np.float64, "type": np.int8, "sub_type": np.int8, "tag": np.int8, "x": np.float64,
               "y": np.float64, "z": np.float64, "length": np.float64, "width": np.float64, "height": np.float64,
               "theta": np.float64, "v_x": np.float64, "v_y": np.float64}
    return as_trajectory_table(pd.DataFrame({c: pd.Series([], dtype=numeric.get(c, object))
                                             for c in TRAJECTORY_COLUMNS}), cooperative=False)


def _check_lights(lights: LightStates, truth: GroundTruth) -> None:
    if not isinstance(lights, LightStates):
        raise ShapeError(f"lights: expected a LightStates on the truth's frames, got {type(lights).__name__}")
    if lights.timestamps.shape != truth.timestamps.shape or not np.allclose(lights.timestamps, truth.timestamps,
                                                                            atol=_T_TOL):
        raise ShapeError(f"lights: expected the {truth.num_frames} frames of the truth "
                         f"({truth.timestamps[0]:.2f} .. {truth.timestamps[-1]:.2f} s), got "
                         f"{lights.timestamps.shape[0]} frames" + (
                             f" ({lights.timestamps[0]:.2f} .. {lights.timestamps[-1]:.2f} s)"
                             if lights.timestamps.size else ""))


def _received_names(rdet: Detections, window: GroundTruth, capture: int) -> dict[str, str]:
    """True id -> infrastructure sensor id of the rows captured at window frame ``capture`` that arrived."""
    rows = np.flatnonzero(rdet.capture_frame == capture)
    return {str(window.ids[a]): str(s) for a, s in zip(rdet.agent[rows].tolist(), rdet.sensor_id[rows].tolist())}


def scene_from_truth(history: GroundTruth, lights: LightStates, context: OnlineContext, link: V2XLinkConfig,
                     rng: np.random.Generator, *, config: OnlineConfig = OnlineConfig(),
                     future_truth: GroundTruth | None = None, scene_id: str | None = None,
                     tags: dict | None = None) -> Scene:
    """The planner's scene at the last frame of ``history`` (see the module docstring).

    Args:
        history:      ground truth up to now, 10 Hz, ``ego_id`` set, at least
                      ``config.window_frames`` frames (31); ``config.history_frames(link)``
                      frames cover the delayed infrastructure over the whole window.
        lights:       the signals on the same frames (``LightStates``; ``recorder.lights()``
                      windowed like the history).
        context:      map, buildings, roadside unit, signal heads (``OnlineContext``).
        link:         the V2X link of the infrastructure's data.
        rng:          every random draw (sensors, link, intentions), in the documented order.
        config:       ``OnlineConfig`` (views, intentions, noise).
        future_truth: ground truth that holds the capture frame ``now - delay`` and the
                      frames after it (the others' futures); required with
                      ``config.intentions``.
        scene_id:     default ``"online@<time>"``.
        tags:         true id -> ``Tag`` for the vehicle table (as the dataset tags its
                      TARGET_AGENT / AGENT_k); default none: a planning scene has no targets.
    Returns:
        A validated ``Scene`` (global frame, 16 steps at 0.2 s, the ego last in ``fused``,
        targets only when ``tags`` names some, no future), ``infra_prediction`` [A',1,25,2] or None.
    Raises:
        ConfigError: too short a history, intentions without ``future_truth``, a delay that
            is not a whole number of frames.
        ShapeError: lights not on the truth's frames, a ``future_truth`` without the capture frame.
        CoplanError: the ego is not in ``history`` at its last frame.
    """
    rng = check_rng(rng)
    check_instance("history", history, GroundTruth, ShapeError)
    check_instance("link", link, V2XLinkConfig)
    check_instance("config", config, OnlineConfig)
    tc = config.time_config
    if abs(history.dt - tc.raw_dt) > 1e-9:
        raise ConfigError(f"history: frames every {history.dt} s, the time base expects raw_dt={tc.raw_dt} s")
    w, t = config.window_frames, history.num_frames
    if t < w:
        raise ConfigError(f"history: expected at least {w} frames ({tc.history_s:g} s plus now), got {t}")
    ego = history.ego_index
    if ego is None or not history.present[ego, -1]:
        raise CoplanError(f"history: the ego {history.ego_id!r} is not in the simulation at its last frame "
                          f"(t={history.timestamps[-1]:.2f} s)")
    _check_lights(lights, history)
    delay = link.delay_steps(history.dt) if config.use_infrastructure else 0
    if (config.intentions or config.ground_truth_future) and future_truth is None:
        raise ConfigError("config.intentions (or ground_truth_future) needs future_truth: ground truth past now "
                          "(the others' futures)")
    start = t - w
    window = history.window(start, t)
    now = float(history.timestamps[-1])
    # 1.-2. the two views, in the dataset's order (infrastructure on the whole history, then the window)
    rdet = None
    if config.use_infrastructure:
        infra = infrastructure_view(history, config.infra_sensor, rng, context.buildings,
                                    position=context.infra_position)
        rdet = apply_link(infra, link, rng).window(history, start, t)
        infra_table = rdet.to_table(window, None, CITY, INTERSECT_ID, t_offset=INFRA_CLOCK_OFFSET)
    else:
        infra_table = _empty_trajectory_table()
    vdet = vehicle_view(window, history.ego_id, config.vehicle_sensor, rng, context.buildings)
    # 3. the fragment, as the dataset writes it
    sid = scene_id or f"online@{now:.1f}"
    fragment = Fragment(scene_id=sid, split="online", vehicle=vdet.to_table(window, tags, CITY, INTERSECT_ID),
                        infrastructure=infra_table,
                        traffic_lights=traffic_light_table(lights, start, t, context.lane_end))
    # 4. the data path's sample at the window's last frame
    samples = build_samples(fragment, context.map, dataclasses.replace(config.sample, time=tc),
                            require_target=False, require_agents=False, t0=float(window.timestamps[0]))
    if not samples.specs:
        reasons = ", ".join(s.reason for s in samples.skipped)
        raise CoplanError(f"scene {sid}: the data path gave no sample ({reasons})")
    scene = samples.sample(0).scene
    scene = dataclasses.replace(scene, scene_id=sid, v2x=link.meta(now) if config.use_infrastructure
                                else V2XMeta(timestamp=now, delay=0.0))
    # 5. the infrastructure's intentions of the others, made at now - delay
    if config.intentions:
        scene = _attach_online_intentions(scene, history, window, rdet, future_truth, delay, link, rng, config)
    # 6. the others' true future (the oracle)
    if config.ground_truth_future:
        scene = _attach_true_future(scene, now, vdet, rdet, future_truth, tc)
    return scene.validate()


def _attach_true_future(scene: Scene, now: float, vdet: Detections, rdet: Detections | None, future: GroundTruth,
                        tc: TimeConfig) -> Scene:
    """``scene`` with ``future`` [A,F,2] / ``future_valid`` [A,F]: each fused track's true road user at
    ``now + k * scene.dt`` (k = 1..F) in ``future``; the ego and unknown tracks are not valid."""
    if not isinstance(future, GroundTruth):
        raise ShapeError(f"future_truth: expected a GroundTruth, got {type(future).__name__}")
    f = tc.future_steps
    times = now + scene.dt * np.arange(1, f + 1)
    cols = np.array([int(np.argmin(np.abs(future.timestamps - t))) for t in times])
    have = np.abs(future.timestamps[cols] - times) < _T_TOL
    truth_of = dict(vdet.truth_of)
    if rdet is not None:
        truth_of.update(rdet.truth_of)
    row_of = {str(i): k for k, i in enumerate(future.ids.tolist())}
    a = scene.fused.num_agents
    xy, valid = np.zeros((a, f, 2)), np.zeros((a, f), dtype=bool)
    for i, fid in enumerate(scene.fused.ids.tolist()):
        true_id = truth_of.get(str(fid))
        r = row_of.get(true_id) if true_id is not None else None
        if i == scene.ego_index or r is None:
            continue
        valid[i] = have & future.present[r, cols]
        xy[i] = np.where(valid[i][:, None], future.states[r, cols, :2], 0.0)
    return dataclasses.replace(scene, future=xy, future_valid=valid)


def _attach_online_intentions(scene: Scene, history: GroundTruth, window: GroundTruth, rdet: Detections,
                              future: GroundTruth, delay: int, link: V2XLinkConfig, rng: np.random.Generator,
                              config: OnlineConfig) -> Scene:
    if not isinstance(future, GroundTruth):
        raise ShapeError(f"future_truth: expected a GroundTruth, got {type(future).__name__}")
    tc = config.time_config
    capture_time = float(history.timestamps[-1 - delay])
    hits = np.flatnonzero(np.abs(future.timestamps - capture_time) < _T_TOL)
    if hits.size == 0:
        raise ShapeError(f"future_truth ({future.timestamps[0]:.2f} .. {future.timestamps[-1]:.2f} s) does not "
                         f"hold the intentions' capture time {capture_time:.2f} s (now - {link.delay:g} s delay)")
    lost = bool(rng.random() < link.packet_loss)  # one draw per message, always (fixed draw order)
    names = _received_names(rdet, window, window.num_frames - 1 - delay)
    exclude = set(future.ids.tolist()) - set(names)
    exclude.add(str(history.ego_id))  # never the ego, even if the roadside sensor tracks it
    pred = intentions_from_truth(future, int(hits[0]), tc.future_steps, tc.stride, config.intention_noise, rng,
                                 exclude=exclude)
    pred = apply_link_to_prediction(pred, link, rng)
    if lost or pred.agent_ids.size == 0:
        return dataclasses.replace(scene, infra_prediction=None)
    infra_ids = np.array([names[i] for i in pred.agent_ids.tolist()], dtype=str)
    return attach_intentions(scene, infra_ids, pred.trajectories[:, 0], dt=pred.dt, t0=pred.t0)


def scene_from_observation(obs, lights: LightStates, context: OnlineContext, link: V2XLinkConfig,
                           rng: np.random.Generator, *, config: OnlineConfig = OnlineConfig(),
                           future_truth: GroundTruth | None = None) -> Scene:
    """``scene_from_truth`` of a ``coplan.sim.cosim.Observation`` (its ``history``).

    ``lights`` must cover the observation's history frames (``CoSimulation`` records them in
    ``session.recorder.lights()``; take its last ``history.num_frames`` frames).
    """
    history = getattr(obs, "history", None)
    if not isinstance(history, GroundTruth):
        raise ShapeError(f"obs: expected a cosim Observation with a GroundTruth history, got {type(obs).__name__}")
    return scene_from_truth(history, lights, context, link, rng, config=config, future_truth=future_truth,
                            scene_id=f"online@{obs.time:.1f}")
