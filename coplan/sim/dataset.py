"""Simulated V2X-Seq TFD datasets: SUMO traffic seen through both sensor models.

``simulate_dataset`` runs ``ceil(scenes / scenes_per_run)`` SUMO runs (one SUMO instance
per worker process), cuts each run into 10 s scenes with their own AV and TARGET_AGENT,
and writes every scene in the released TFD layout, so that ``coplan.data`` reads it like
the real dataset:

    <out>/cooperative-vehicle-infrastructure/{vehicle,infrastructure,cooperative}-trajectories/<split>/data/<scene>.csv
    <out>/cooperative-vehicle-infrastructure/traffic-light/<split>/<scene>.csv
    <out>/maps/sumo_hdmap1.json                    (the SUMO net converted by coplan.sim.netmap)
    <out>/intentions/<split>/<scene>.npz           (the infrastructure's intentions, see below)
    <out>/simulation.json                          (config, seeds, per-scene facts, statistics)

* **vehicle view**: the scene's AV carries the vehicle sensor (``vehicle_view``); its own
  rows are exact and tagged AV; the TARGET_AGENT and AGENT_k tags follow the true agent
  across track breaks.
* **infrastructure view**: the roadside sensor at the junction centre sees the whole run;
  what it shares goes through the V2X link (delay, noise, packet loss) *before* the run
  is cut, so a scene's first seconds carry delayed data too.
* **cooperative view**: the ground truth of every agent either sensor saw, with the true
  agent id, ``from_side`` 1 (vehicle) / 2 (infrastructure only) and both sides' ids.
* **intentions**: for each current frame 30..49, the infrastructure's view of the
  others' futures: their ground-truth futures at 5 Hz, noised (``intentions_from_truth``),
  named by infrastructure sensor ids, never including the TARGET_AGENT or the AV
  (stored and read back by ``coplan.data.intentions``).

Runs are split by run, so validation scenes come from other seeds than training scenes.
Everything is deterministic per ``seed``.
"""
from __future__ import annotations

import json
import logging
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from coplan.config import TimeConfig
from coplan.data.intentions import write_intentions
from coplan.data.schema import TRAFFIC_LIGHT_COLUMNS
from coplan.data.tfd import Fragment, as_traffic_light_table, as_trajectory_table, write_fragment
from coplan.data.v2x import V2XLinkConfig, apply_link
from coplan.errors import ConfigError
from coplan.sim.intentions import intentions_from_truth
from coplan.sim.sensors import InfrastructureSensorConfig, VehicleSensorConfig, infrastructure_view, vehicle_view
from coplan.sim.traffic import DemandConfig, DriverConfig, cut_scenes, net_info, record_traffic
from coplan.types import LightColor, Tag

log = logging.getLogger(__name__)

CITY = "SIM"
INTERSECT_ID = "sumo#1-1"  # -> maps/sumo_hdmap1.json
TIME_ORIGIN = 1.7e9  # [s] Unix-like clock of the simulated runs (V2X-Seq timestamps are ~1.6e9)
INFRA_CLOCK_OFFSET = 0.004  # [s] the roadside clock runs a few ms apart from the vehicle's


@dataclass(frozen=True)
class SimDatasetConfig:
    """What a simulated dataset contains. Units: seconds, metres."""

    net: str = "signalised_4way"  # preset name or a path to a SUMO .net.xml
    scenes_per_run: int = 12  # 10 s scenes cut from one SUMO run
    warmup: float = 60.0  # [s] simulated before recording, to fill the net
    scene_s: float = 10.0  # [s] one TFD fragment
    val_fraction: float = 0.2  # share of runs held out as the val split
    demand: DemandConfig = field(default_factory=DemandConfig)
    drivers: DriverConfig = field(default_factory=DriverConfig)
    vehicle_sensor: VehicleSensorConfig = field(default_factory=VehicleSensorConfig)
    infra_sensor: InfrastructureSensorConfig = field(default_factory=InfrastructureSensorConfig)
    link: V2XLinkConfig = field(default_factory=V2XLinkConfig)
    intention_noise: float = 0.5  # [m] std of the shared intentions' error at 5 s
    time: TimeConfig = field(default_factory=TimeConfig)

    def __post_init__(self):
        if self.scenes_per_run < 1:
            raise ConfigError(f"SimDatasetConfig.scenes_per_run must be >= 1, got {self.scenes_per_run}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"SimDatasetConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.warmup < 0 or self.scene_s <= 0:
            raise ConfigError(f"SimDatasetConfig: warmup must be >= 0 and scene_s > 0, got {self.warmup}, "
                              f"{self.scene_s}")
        if self.intention_noise < 0:
            raise ConfigError(f"SimDatasetConfig.intention_noise must be >= 0, got {self.intention_noise}")


@dataclass
class SimReport:
    """Counts and statistics of a simulated dataset (also written to ``simulation.json``)."""

    out: Path
    scenes: dict[str, int] = field(default_factory=dict)  # split -> scenes written
    runs: int = 0
    seconds: float = 0.0
    agents_per_scene: list[int] = field(default_factory=list)
    speeds: list[float] = field(default_factory=list)  # [m/s] sample of true speeds
    accels: list[float] = field(default_factory=list)  # [m/s^2] sample of true longitudinal accelerations
    target_conflicts: int = 0  # scenes whose target's path conflicts with the AV's
    collisions: int = 0  # as SUMO reports them
    failed_runs: list[tuple[int, str]] = field(default_factory=list)


def _split_of(run: int, runs: int, val_fraction: float) -> str:
    """Every k-th run is validation (k = round(1 / val_fraction)); the rest train."""
    if val_fraction <= 0 or runs < 2:
        return "train"
    k = max(2, int(round(1.0 / val_fraction)))
    return "val" if run % k == k - 1 else "train"


def traffic_light_table(record_lights, start: int, stop: int,
                        lane_end: dict[str, tuple[float, float, str]]) -> pd.DataFrame:
    """TFD traffic-light rows (one per controlled incoming lane and frame) for frames start..stop-1.

    ``record_lights``: the run's ``LightStates``; ``lane_end``: the signal heads (``lane_ends``).
    """
    lights = record_lights.window(start, stop)
    lanes = lights.lanes
    keep = np.array([lane in lane_end for lane in lanes], dtype=bool)
    # One signal per incoming lane: the first link of the lane (SUMO has one link per movement).
    _, first = np.unique(lanes, return_index=True)
    cols = np.intersect1d(first, np.flatnonzero(keep))
    if cols.size == 0:  # no signalised incoming lane (a priority junction): a header-only file
        numeric = {"timestamp": np.float64, "x": np.float64, "y": np.float64, "color_1": np.int8,
                   "remain_1": np.float64, "color_2": np.int8, "remain_2": np.float64, "color_3": np.int8,
                   "remain_3": np.float64}
        return as_traffic_light_table(pd.DataFrame({c: pd.Series([], dtype=numeric.get(c, object))
                                                    for c in TRAFFIC_LIGHT_COLUMNS}))
    t, s = lights.colors.shape[0], cols.size
    lane_ids = lanes[cols]
    pos = np.array([lane_end[l][:2] for l in lane_ids])
    direction = np.array([lane_end[l][2] for l in lane_ids], dtype=object)
    # colour codes: a named colour, else UNKNOWN (written as an empty cell)
    codes = lights.colors[:, cols]
    named = [int(c) for c in LightColor if c is not LightColor.UNKNOWN]
    colour = np.where(np.isin(codes, named), codes, int(LightColor.UNKNOWN)).astype(np.int8)
    unknown = np.full(t * s, int(LightColor.UNKNOWN), dtype=np.int8)
    frame = pd.DataFrame({
        "city": CITY, "timestamp": np.repeat(lights.timestamps, s) + 0.02,
        "x": np.tile(pos[:, 0], t), "y": np.tile(pos[:, 1], t), "direction": np.tile(direction, t),
        "lane_id": np.tile(lane_ids.astype(object), t), "color_1": colour.reshape(-1),
        "remain_1": lights.remain[:, cols].reshape(-1), "color_2": unknown, "remain_2": np.nan, "color_3": unknown,
        "remain_3": np.nan, "intersect_id": INTERSECT_ID})
    return as_traffic_light_table(frame)


def _cooperative_table(truth, vdet, rdet, tags: dict[str, Tag]) -> pd.DataFrame:
    """Ground truth of every (agent, frame) either view saw, with both sides' sensor ids."""
    a, t = truth.num_agents, truth.num_frames
    seen_v = np.zeros((a, t), bool)
    seen_r = np.zeros((a, t), bool)
    seen_v[vdet.agent, vdet.frame] = True
    seen_r[rdet.agent, rdet.capture_frame.clip(0, t - 1)] = True
    vid = np.full((a, t), "-1", dtype=object)
    rid = np.full((a, t), "-1", dtype=object)
    vid[vdet.agent, vdet.frame] = vdet.sensor_id
    rid[rdet.agent, rdet.capture_frame.clip(0, t - 1)] = rdet.sensor_id
    ai, fi = np.nonzero((seen_v | seen_r) & truth.present)
    veh_complete = seen_v[:, : min(t, 50)].all(axis=1)
    st = truth.states[ai, fi]
    frame = pd.DataFrame({
        "city": CITY, "timestamp": truth.timestamps[fi], "id": truth.ids[ai].astype(object),
        "type": truth.types[ai], "sub_type": truth.sub_types[ai],
        "tag": np.array([int(tags.get(i, Tag.OTHERS)) for i in truth.ids], dtype=np.int8)[ai],
        "x": st[:, 0], "y": st[:, 1], "z": truth.z[ai, fi], "length": truth.sizes[ai, 0],
        "width": truth.sizes[ai, 1], "height": truth.sizes[ai, 2], "theta": st[:, 2], "v_x": st[:, 3],
        "v_y": st[:, 4], "intersect_id": INTERSECT_ID,
        "vic_tag": np.where(veh_complete[ai], "car", "vic").astype(object),
        "from_side": np.where(seen_v[ai, fi], "1", "2").astype(object),
        "car_side_id": vid[ai, fi], "road_side_id": rid[ai, fi]})
    return as_trajectory_table(frame, cooperative=True)  # in the schema's column order


def lane_ends(hdmap) -> dict[str, tuple[float, float, str]]:
    """Incoming-lane id -> (x, y of its end, compass direction of travel)."""
    out = {}
    for lane in hdmap.lanes.values():
        if lane.is_intersection:
            continue
        end, before = lane.centerline[-1], lane.centerline[-2]
        ang = math.degrees(math.atan2(end[1] - before[1], end[0] - before[0])) % 360
        compass = ("EAST", "NORTH", "WEST", "SOUTH")[int(((ang + 45) % 360) // 90)]
        out[lane.id] = (float(end[0]), float(end[1]), compass)
    return out


def _run_worker(args: tuple) -> dict:
    """One SUMO run -> its scenes written under ``out``. Returns facts for the report."""
    (run, seed, split, out, config, net_path, buildings, infra_pos, lane_end, junctions) = args
    rng = np.random.default_rng(seed)
    tc = config.time
    duration = config.scenes_per_run * config.scene_s
    record = record_traffic(net_path, duration, demand=config.demand, drivers=config.drivers, seed=int(seed % 2**31),
                            warmup=config.warmup, time_origin=TIME_ORIGIN + 1000.0 * run)
    truth = record.truth
    infra = infrastructure_view(truth, config.infra_sensor, rng, buildings, position=infra_pos)
    infra = apply_link(infra, config.link, rng)
    cuts = cut_scenes(truth, config.scene_s, rng=rng, junctions=junctions)
    facts = {"run": run, "seed": int(seed), "split": split, "scenes": [], "collisions": len(truth.collisions),
             "speeds": [], "accels": []}
    n = int(round(config.scene_s / truth.dt))
    for k, cut in enumerate(cuts):
        scene_id = f"{run:04d}{k:02d}"
        w = cut.truth
        vdet = vehicle_view(w, cut.ego_id, config.vehicle_sensor, rng, buildings)
        rdet = infra.window(truth, cut.start, cut.start + n)
        vehicle = vdet.to_table(w, cut.tags, CITY, INTERSECT_ID)
        infrastructure = rdet.to_table(w, None, CITY, INTERSECT_ID, t_offset=INFRA_CLOCK_OFFSET)
        fragment = Fragment(scene_id=scene_id, split=split, vehicle=vehicle, infrastructure=infrastructure,
                            cooperative=_cooperative_table(w, vdet, rdet, cut.tags),
                            traffic_lights=traffic_light_table(record.lights, cut.start, cut.start + n, lane_end))
        write_fragment(fragment, out)
        # The infrastructure's intentions of the others at each current frame (never the target or the AV).
        exclude = {cut.ego_id} | {i for i, tag in cut.tags.items() if tag == Tag.TARGET_AGENT}
        intentions = {}
        for f in tc.current_frames:
            pred = intentions_from_truth(w, f, tc.future_steps, tc.stride, config.intention_noise, rng,
                                         exclude=exclude, detections=rdet)
            intentions[f] = (pred.agent_ids, pred.trajectories[:, 0])
        write_intentions(out, split, scene_id, intentions)
        speed = np.linalg.norm(w.states[..., 3:5], axis=-1)
        ok = w.present
        facts["speeds"] += speed[ok][:: max(1, ok.sum() // 200)].tolist()
        acc = np.diff(speed, axis=1) / w.dt
        both = ok[:, 1:] & ok[:, :-1]
        facts["accels"] += acc[both][:: max(1, both.sum() // 200)].tolist()
        facts["scenes"].append({"id": scene_id, "ego": cut.ego_id, "target": cut.target_id,
                                "agents": int(w.num_agents), **{k2: v for k2, v in cut.info.items()}})
    return facts


def simulate_dataset(out: str | Path, scenes: int, *, seed: int = 0, config: SimDatasetConfig = SimDatasetConfig(),
                     workers: int = 1, progress: bool = False) -> SimReport:
    """Write a simulated V2X-Seq TFD dataset of about ``scenes`` scenes under ``out``.

    Each run gives up to ``config.scenes_per_run`` scenes (windows without a usable AV are
    skipped), so the count can come out slightly lower than asked; the report says how many.
    """
    import time

    from tqdm import tqdm

    from coplan.data.hdmap import write_hdmap
    from coplan.sim.netmap import net_to_hdmap
    from coplan.sim.networks import load_buildings, resolve_network

    if scenes < 1:
        raise ConfigError(f"scenes must be >= 1, got {scenes}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = resolve_network(config.net, out / ".nets")
    hdmap = net_to_hdmap(files.net_path)
    (out / "maps").mkdir(exist_ok=True)
    write_hdmap(hdmap, out / "maps" / "sumo_hdmap1.json")
    buildings = load_buildings(files.buildings_path) if files.buildings_path else []
    junctions = net_info(files.net_path).junctions
    centre = np.mean([poly.mean(axis=0) for poly in junctions.values()], axis=0) if junctions \
        else np.mean(np.concatenate([lane.centerline for lane in hdmap.lanes.values()]), axis=0)
    lane_end = lane_ends(hdmap)
    runs = math.ceil(scenes / config.scenes_per_run)
    seeds = np.random.SeedSequence(seed).generate_state(runs, dtype=np.uint32)
    jobs = [(r, int(seeds[r]), _split_of(r, runs, config.val_fraction), str(out), config, str(files.net_path),
             buildings, centre, lane_end, junctions) for r in range(runs)]
    report = SimReport(out=out, runs=runs)
    facts_all = []
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None
    results = pool.map(_run_worker, jobs) if pool else map(_run_worker, jobs)
    try:
        for facts in tqdm(results, total=runs, disable=not progress, desc="simulate", unit="run"):
            facts_all.append(facts)
            report.scenes[facts["split"]] = report.scenes.get(facts["split"], 0) + len(facts["scenes"])
            report.agents_per_scene += [s["agents"] for s in facts["scenes"]]
            report.speeds += facts["speeds"]
            report.accels += facts["accels"]
            report.target_conflicts += sum(bool(s.get("target_conflicts")) for s in facts["scenes"])
            report.collisions += facts["collisions"]
    finally:
        if pool is not None:
            pool.shutdown()
    report.seconds = time.perf_counter() - start
    meta = {"seed": seed, "scenes_requested": scenes, "net": str(config.net), "intersect_id": INTERSECT_ID,
            "config": json.loads(json.dumps(asdict(config), default=str)), "runs": facts_all,
            "seconds": report.seconds}
    (out / "simulation.json").write_text(json.dumps(meta, indent=1, default=str))
    return report
