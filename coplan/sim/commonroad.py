"""CommonRoad scenarios as cooperative ``Scene``s: the recording seen through the ego's sensor, then fused.

Needs the optional extra ``commonroad`` (``pip install "coplan[commonroad]"``: commonroad-io)::

    from coplan.sim.commonroad import load_recording, scenario_to_scene
    rec = load_recording("USA_Lanker-1_1_T-1.xml")   # read, sensor model and fusion, once
    scene = rec.scene()                               # at the planning problem's initial step
    scenes = rec.scenes(targets="full_future")        # every 0.2 s, for prediction evaluation
    scene = scenario_to_scene("USA_Lanker-1_1_T-1.xml")   # the same as rec.scene() in one call

``coplan.data.commonroad.recorded_scenario`` reads the scenario onto the raw grid (time base,
the recorded road users as the infrastructure view, the ego's track, map, signals: see
there); then:

* **Vehicle view.** ``coplan.sim.sensors.vehicle_view`` rides on the ego over the raw grid:
  range, field of view, 2.5-D occlusion by the other road users' boxes (and by CommonRoad
  buildings / pillars, when the scenario has any), misses, noise and the tracker, all from
  ``VehicleSensorConfig``; ``seed`` seeds its random generator.
* **Fusion.** ``coplan.data.fusion.fuse`` stitches the two views (the devkit's PP-VIC rule) over
  the whole raw grid, as for a TFD fragment. Its AV self-detection is switched off
  (``FusionConfig.ego_radius = 0``): the infrastructure view never holds the ego, so the
  rule could only drop a real vehicle queued next to it.
* **Ground truth, targets.** ``Scene.future`` is the *recorded* future of the road user each
  fused track was made from (its rows' source: the infrastructure id, or the vehicle
  sensor's ``truth_of``; the most frequent one over the track). Targets (``targets=``):
  ``"full_future"`` every fused track valid at the current step whose recorded road user has
  all F future steps; ``"observed"`` every one valid now with at least one future step;
  ``"none"``. A road user with several fused tracks is a target once (the track with the
  most valid history steps). Targets come first in ``Scene.fused``, the ego last. The map is
  cropped around the ego with ``MapConfig.crop_radius``.

Errors are ``recorded_scenario``'s.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import pandas as pd

from coplan.config import SampleConfig
from coplan.data.commonroad import EGO_ID, EGO_VEHICLE, RecordedScenario, recorded_scenario
from coplan.data.fusion import fuse
from coplan.data.mapfeatures import element_distances, map_subset
from coplan.data.samples import fused_tracks, index_in, tracks_from_table, window_partners
from coplan.errors import ConfigError, ShapeError
from coplan.sim.sensors import VehicleSensorConfig, vehicle_view
from coplan.sim.truth import GroundTruth
from coplan.types import AgentTracks, Provenance, Scene, Tag, TrafficLights, V2XMeta

log = logging.getLogger(__name__)

__all__ = ["TARGET_MODES", "CommonRoadRecording", "load_recording", "scenario_to_scene", "scenario_scenes"]

TARGET_MODES = ("full_future", "observed", "none")


@dataclass(frozen=True, eq=False)
class CommonRoadRecording(RecordedScenario):
    """One CommonRoad scenario on the raw grid, after the sensor model and the fusion; slice scenes from it.

    The fields of ``RecordedScenario`` (its ``config.fusion`` with ``ego_radius`` 0), and:
        fused, vehicle, infrastructure  AgentTracks over the raw grid (as ``FragmentArrays``)
        provenance                  [A,NF] int8; partner [A,NF] int32 infrastructure row, -1 if none
        fused_truth                 [A] int64 row of ``truth`` each fused track was made from (-1: none)
        ego_row                     index of the ego in ``fused``
        fusion_stats                dict of the fusion's counters
    """

    fused: AgentTracks
    vehicle: AgentTracks
    infrastructure: AgentTracks
    provenance: np.ndarray
    partner: np.ndarray
    fused_truth: np.ndarray
    ego_row: int
    fusion_stats: dict = field(default_factory=dict)

    def _futures(self, rows: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Recorded xy [n,F,2] and valid [n,F] of fused ``rows`` at raw ``frames`` [F] (the ego: given steps only)."""
        nf = self.num_frames
        inside = frames < nf
        fc = np.minimum(frames, nf - 1)
        t = self.fused_truth[rows]
        tr = np.maximum(t, 0)
        valid = self.truth.valid[np.ix_(tr, fc)] & inside[None, :] & (t >= 0)[:, None]
        ego = rows == self.ego_row
        valid[ego] &= ~self.ego_synthetic[fc][None, :]
        xy = np.where(valid[..., None], self.truth.states[np.ix_(tr, fc)][..., :2], 0.0)
        return xy, valid

    def scene(self, time_step: int | None = None, *, targets: str = "full_future") -> Scene:
        """The cooperative ``Scene`` at a scenario time step (default: the planning problem's initial one).

        ``targets``: ``"full_future"``, ``"observed"`` or ``"none"`` (module docstring).
        """
        if targets not in TARGET_MODES:
            raise ConfigError(f"targets must be one of {TARGET_MODES}, got {targets!r}")
        step = self.initial_time_step if time_step is None else int(time_step)
        tc = self.config.time
        hist = self.history_frames(step)
        f = int(hist[-1])
        stamps = self.timestamps[hist]
        fused = self.fused
        a = fused.ids.shape[0]
        rows = np.arange(a)
        others = fused.valid[:, hist].any(axis=1) & (rows != self.ego_row)
        fut_xy, fut_valid = self._futures(rows, self.future_frames(step))
        cand = others & fused.valid[:, f] & (self.fused_truth >= 0)
        if targets == "full_future":
            cand &= fut_valid.all(axis=1)
        elif targets == "observed":
            cand &= fut_valid.any(axis=1)
        else:
            cand[:] = False
        # One target per recorded road user: its fused track with the most valid history steps.
        picked = []
        for truth_row in np.unique(self.fused_truth[cand]):
            mine = np.flatnonzero(cand & (self.fused_truth == truth_row))
            picked.append(int(mine[np.argmax(fused.valid[np.ix_(mine, hist)].sum(axis=1))]))
        target_rows = np.array(sorted(picked), dtype=np.int64)
        rest = np.flatnonzero(others & ~np.isin(rows, target_rows))
        rest = rest[np.lexsort((rest, fused.tags[rest]))]
        agents = np.concatenate([target_rows, rest, [self.ego_row]]).astype(np.int64)

        window = fused.take(agents, hist, stamps)
        provenance = np.where(window.valid, self.provenance[np.ix_(agents, hist)], Provenance.NONE).astype(np.int8)
        infra_rows = np.flatnonzero(self.infrastructure.valid[:, hist].any(axis=1))
        infra = self.infrastructure.take(infra_rows, hist, stamps)
        partner = window_partners(self.partner, agents, hist, infra_rows, self.infrastructure.num_agents)
        veh_rows = np.flatnonzero(self.vehicle.valid[:, hist].any(axis=1))
        ego_xy = fused.states[self.ego_row, f, :2]
        lane_d, poly_d = element_distances(self.map, ego_xy[None])
        radius = self.config.map.crop_radius
        scene = Scene(
            scene_id=f"{self.scenario_id}@{step}", city=self.city,
            vehicle=self.vehicle.take(veh_rows, hist, stamps), infrastructure=infra, fused=window,
            provenance=provenance, infra_partner=partner.astype(np.int32), ego_index=len(agents) - 1,
            map=map_subset(self.map, np.flatnonzero(lane_d[0] <= radius), np.flatnonzero(poly_d[0] <= radius)),
            traffic_lights=TrafficLights(lane_ids=self.light_lane_ids, positions=self.light_positions,
                                         colors=self.light_colors[:, hist], remaining=self.light_remaining[:, hist]),
            target_indices=np.arange(len(target_rows), dtype=np.int32), future=fut_xy[agents],
            future_valid=fut_valid[agents], v2x=V2XMeta(timestamp=float(stamps[-1]), delay=0.0), dt=tc.dt)
        return scene.validate()

    def scenes(self, time_steps: Iterable[int] | None = None, *, every: int | None = None,
               targets: str = "full_future", min_targets: int = 1) -> list[Scene]:
        """Scenes at many time steps (default ``time_steps(every)``), keeping those with at least
        ``min_targets`` targets (all of them with ``min_targets=0``)."""
        steps = self.time_steps(every) if time_steps is None else [int(k) for k in time_steps]
        out = []
        for k in steps:
            scene = self.scene(k, targets=targets)
            if scene.target_indices.size >= min_targets:
                out.append(scene)
        return out

    def recorded_ids(self, scene: Scene) -> np.ndarray:
        """[A] the CommonRoad obstacle id (``EGO_ID`` for the ego, "" when unknown) of each fused track of
        a scene sliced from this recording."""
        rows = index_in(self.fused.ids, scene.fused.ids)
        if np.any(rows < 0):
            raise ShapeError(f"scene {scene.scene_id} has tracks that are not in this recording")
        t = self.fused_truth[rows]
        return np.where(t >= 0, self.truth.ids[np.maximum(t, 0)], "").astype(str)


def load_recording(source, planning_problem_id: int | None = None, *,
                   sensor: VehicleSensorConfig = VehicleSensorConfig(), seed: int = 0,
                   config: SampleConfig = SampleConfig(), ego_track: np.ndarray | None = None,
                   vehicle_type: str = EGO_VEHICLE) -> CommonRoadRecording:
    """Read a CommonRoad scenario, run the ego's sensor model and the fusion once: ``CommonRoadRecording``.

    Args:
        source, planning_problem_id, ego_track, vehicle_type: as ``recorded_scenario``.
        sensor: the ego's sensor model (``coplan.sim.sensors``); ``seed`` seeds its generator.
        config: time base (the raw grid step and the 5 Hz history/future), fusion (its
            ``ego_radius`` is set to 0, see the module docstring) and map crop.
    Raises:
        as ``recorded_scenario``.
    """
    rec = recorded_scenario(source, planning_problem_id, config=config, ego_track=ego_track,
                            vehicle_type=vehicle_type)
    tc = rec.config.time
    truth = GroundTruth.from_tracks(rec.truth, dt=tc.raw_dt, ego_id=EGO_ID)
    det = vehicle_view(truth, truth.num_agents - 1, sensor, np.random.default_rng(seed), rec.occluders)
    veh_table = det.to_table(truth, None, rec.city, rec.scenario_id)
    fusion_cfg = dataclasses.replace(rec.config.fusion, ego_radius=0.0)
    fusion = fuse(veh_table, rec.infrastructure_table(), config=fusion_cfg, time=tc, t0=float(rec.timestamps[0]))
    views = fused_tracks(fusion, rec.timestamps)
    veh_frames = np.rint((veh_table["timestamp"].to_numpy() - rec.timestamps[0]) / tc.raw_dt).astype(np.int64)
    veh, _, _ = tracks_from_table(veh_table, veh_frames, rec.timestamps)

    # Which recorded road user each fused track is: the source of its rows, by majority.
    ft = fusion.table
    row_truth = np.where(ft["provenance"].to_numpy() == Provenance.INFRASTRUCTURE, ft["infra_id"].to_numpy(),
                         pd.Series(ft["vehicle_id"].to_numpy(), dtype=object).map(det.truth_of).fillna("").to_numpy())
    fused = views.fused
    fused_truth = np.full(fused.ids.shape[0], -1, dtype=np.int64)
    truth_rows = index_in(truth.ids, row_truth)
    for a, counts in _majority(views.rows[views.kept], truth_rows[views.kept]).items():
        fused_truth[a] = counts
    ego_row = int(np.flatnonzero(fused.tags == Tag.AV)[0])
    fused_truth[ego_row] = truth.num_agents - 1
    log.debug("%s: %d road users, %d fused tracks, %d signal rows, fusion %s", rec.source, truth.num_agents - 1,
              fused.ids.shape[0], rec.light_lane_ids.size, dict(fusion.stats))
    recorded = {f.name: getattr(rec, f.name) for f in dataclasses.fields(RecordedScenario)}
    return CommonRoadRecording(
        **dict(recorded, config=dataclasses.replace(rec.config, fusion=fusion_cfg)), fused=fused, vehicle=veh,
        infrastructure=views.infrastructure, provenance=views.provenance, partner=views.partner,
        fused_truth=fused_truth, ego_row=ego_row, fusion_stats=dict(fusion.stats))


def _majority(groups: np.ndarray, values: np.ndarray) -> dict[int, int]:
    """For each group code, its most frequent value >= 0 (ties: the smallest value)."""
    out: dict[int, int] = {}
    ok = values >= 0
    for g in np.unique(groups[ok]):
        vals, counts = np.unique(values[ok & (groups == g)], return_counts=True)
        out[int(g)] = int(vals[np.argmax(counts)])
    return out


def scenario_to_scene(source, planning_problem_id: int | None = None, *, time_step: int | None = None,
                      sensor: VehicleSensorConfig = VehicleSensorConfig(), seed: int = 0,
                      targets: str = "full_future", config: SampleConfig = SampleConfig(),
                      ego_track: np.ndarray | None = None) -> Scene:
    """One cooperative ``Scene`` of a CommonRoad scenario (``load_recording(...).scene(time_step)``).

    The scene is at ``time_step`` (default: the planning problem's initial time step), in the
    scenario's coordinates, on the 5 Hz grid: history [A,16], future [A,25,2]; timestamps are
    scenario seconds (``time_step * scenario.dt``). See the module docstrings (here and
    ``coplan.data.commonroad``) for how the views, the ego, the map and the lights are made,
    and ``load_recording`` for the arguments/errors.
    """
    return load_recording(source, planning_problem_id, sensor=sensor, seed=seed, config=config,
                          ego_track=ego_track).scene(time_step, targets=targets)


def scenario_scenes(source, planning_problem_id: int | None = None, *, time_steps: Iterable[int] | None = None,
                    every: int | None = None, targets: str = "full_future", min_targets: int = 1,
                    sensor: VehicleSensorConfig = VehicleSensorConfig(), seed: int = 0,
                    config: SampleConfig = SampleConfig(), ego_track: np.ndarray | None = None) -> list[Scene]:
    """Scenes at many time steps of a scenario, for prediction evaluation over the recording.

    Default time steps: every model step (0.2 s) from time step 0 to the end; scenes with
    fewer than ``min_targets`` targets are left out. One sensor run and one fusion serve all.
    """
    rec = load_recording(source, planning_problem_id, sensor=sensor, seed=seed, config=config, ego_track=ego_track)
    return rec.scenes(time_steps, every=every, targets=targets, min_targets=min_targets)
