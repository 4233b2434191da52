"""Dataset summary behind ``coplan data inspect``: scenes, agents per view, history
completeness before and after fusion, map statistics, corrupt scenes."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from coplan.config import SampleConfig
from coplan.data.mapfeatures import segment_map
from coplan.data.samples import build_samples
from coplan.data.tfd import TFDDataset
from coplan.errors import CorruptSceneError
from coplan.types import Tag

log = logging.getLogger(__name__)


def _describe(values: list[float]) -> dict[str, float]:
    if not values:
        return {"mean": 0.0, "min": 0.0, "max": 0.0}
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": round(float(arr.mean()), 2), "min": float(arr.min()), "max": float(arr.max())}


def _pct(num: int, den: int) -> float | None:
    return None if den == 0 else round(100.0 * num / den, 2)


def map_statistics(hdmap) -> dict:
    """Counts and lengths of one ``HDMap``."""
    lanes = list(hdmap.lanes.values())
    length = sum(float(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1).sum()) for lane in lanes)
    return {
        "lanes": len(lanes),
        "lane_length_km": round(length / 1000.0, 3),
        "intersection_lanes": sum(bool(lane.is_intersection) for lane in lanes),
        "controlled_lanes": sum(bool(lane.has_traffic_control) for lane in lanes),
        "stop_lines": len(hdmap.stop_lines),
        "crosswalks": len(hdmap.crosswalks),
        "junctions": len(hdmap.junctions),
        "dangling_references": int(hdmap.dangling_references),
    }


def inspect_dataset(root: str | Path, *, splits: list[str] | None = None, config: SampleConfig = SampleConfig(),
                    limit: int | None = None) -> dict:
    """Summarise a V2X-Seq TFD folder (a JSON-serialisable dict).

    Target-history completeness is measured on every built sample: a target's history
    is *incomplete in the vehicle view* when its TARGET_AGENT id misses any of the
    ``history_steps`` steps; fusion *recovers* it when the fused track of that target
    is complete. ``missing_steps_recovered_pct`` is the share of the vehicle view's
    missing target steps that the fused track fills.
    """
    ds = TFDDataset(root)
    splits = list(splits or ds.splits)
    maps_seg: dict[str, object] = {}
    summary: dict = {"root": str(ds.root), "layout": ds.layout, "splits": {}, "maps": {}}
    for split in splits:
        ids = ds.scene_ids(split)[:limit]
        agents = {"vehicle": [], "infrastructure": [], "cooperative": []}
        incomplete = recovered = targets = missing = filled = 0
        samples = 0
        skipped: dict[str, int] = {}
        corrupt: list[dict] = []
        for sid in ids:
            try:
                frag = ds.load(sid, split)
            except CorruptSceneError as exc:
                skipped[exc.reason] = skipped.get(exc.reason, 0) + 1
                corrupt.append({"scene": sid, "reasons": [exc.reason]})
                continue
            agents["vehicle"].append(frag.vehicle["id"].nunique())
            agents["infrastructure"].append(frag.infrastructure["id"].nunique())
            if frag.cooperative is not None:
                agents["cooperative"].append(frag.cooperative["id"].nunique())
            iid = frag.intersect_id
            if iid not in maps_seg:
                hdmap = ds.hdmap(iid)
                maps_seg[iid] = segment_map(hdmap, config.map)
                summary["maps"][str(ds.map_path(iid).name)] = map_statistics(hdmap)
            result = build_samples(frag, maps_seg[iid], config)
            samples += len(result.samples)
            for s in result.skipped:
                skipped[s.reason] = skipped.get(s.reason, 0) + 1
            if result.corrupt:
                corrupt.append({"scene": sid, "reasons": sorted({s.reason for s in result.skipped})})
            for sample in result.samples:
                sc = sample.scene
                t_idx = sc.target_indices[sc.fused.tags[sc.target_indices] == Tag.TARGET_AGENT]
                for ti in t_idx:
                    targets += 1
                    vid = sc.fused.ids[ti]
                    veh_valid = np.zeros(sc.fused.num_steps, bool)
                    hit = np.flatnonzero(sc.vehicle.tags == Tag.TARGET_AGENT)
                    if hit.size:
                        veh_valid = sc.vehicle.valid[hit[0]]
                    fused_valid = sc.fused.valid[ti]
                    if not veh_valid.all():
                        incomplete += 1
                        recovered += bool(fused_valid.all())
                        missing += int((~veh_valid).sum())
                        filled += int((~veh_valid & fused_valid).sum())
                    log.debug("target %s of %s: vehicle %d/%d, fused %d/%d steps", vid, sc.scene_id,
                              veh_valid.sum(), veh_valid.size, fused_valid.sum(), fused_valid.size)
        summary["splits"][split] = {
            "scenes": len(ids),
            "agents_per_scene": {k: _describe(v) for k, v in agents.items() if v},
            "samples": samples,
            "skipped_samples": skipped,
            "target_histories": targets,
            "target_history_incomplete_vehicle_pct": _pct(incomplete, targets),
            "target_history_recovered_by_fusion_pct": _pct(recovered, incomplete),
            "missing_steps_recovered_pct": _pct(filled, missing),
            "corrupt_scenes": corrupt,
        }
    return summary


def format_summary(summary: dict) -> str:
    """Human-readable text of ``inspect_dataset``'s result."""
    lines = [f"dataset {summary['root']} (layout: {summary['layout']})"]
    for split, s in summary["splits"].items():
        lines.append(f"\n[{split}] {s['scenes']} scenes, {s['samples']} samples")
        for view, d in s["agents_per_scene"].items():
            lines.append(f"  agents per scene, {view:<14} mean {d['mean']:>6}  min {d['min']:>4g}  max {d['max']:>4g}")
        lines.append(f"  target histories: {s['target_histories']}; incomplete in vehicle view: "
                     f"{s['target_history_incomplete_vehicle_pct']} %; made complete by fusion: "
                     f"{s['target_history_recovered_by_fusion_pct']} %; missing steps filled: "
                     f"{s['missing_steps_recovered_pct']} %")
        if s["skipped_samples"]:
            lines.append("  skipped samples: " + ", ".join(f"{k}={v}" for k, v in sorted(s["skipped_samples"].items())))
        lines.append(f"  corrupt scenes: {len(s['corrupt_scenes'])}")
        for c in s["corrupt_scenes"]:
            lines.append(f"    {c['scene']}: {', '.join(c['reasons'])}")
    for name, m in summary["maps"].items():
        lines.append(f"\nmap {name}: {m['lanes']} lanes ({m['lane_length_km']} km, {m['intersection_lanes']} in "
                     f"junctions, {m['controlled_lanes']} signal-controlled), {m['stop_lines']} stop lines, "
                     f"{m['crosswalks']} crosswalks, {m['junctions']} junctions, "
                     f"{m['dangling_references']} references to lanes outside the map")
    return "\n".join(lines)
