"""Dataset summary behind ``coplan data inspect``: scenes, agents per view, history
completeness before and after fusion, what the reader and the sample builder repaired,
bad and corrupt scenes, maps, and coplan's fusion against the dataset's cooperative file.

A *bad* scene is one whose files do not read (a ``DataFormatError`` or ``LayoutError``:
the record names the file, line and field); a *corrupt* scene reads but gives no sample
(no AV, no TARGET_AGENT, the AV far from everyone). Both are counted and the summary goes
on; ``strict=True`` stops at the first bad scene instead.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from coplan.config import SampleConfig
from coplan.data.fusion import compare_with_cooperative
from coplan.data.mapfeatures import segment_map
from coplan.data.samples import build_samples
from coplan.data.tfd import TFDDataset, bad_scene_record
from coplan.errors import CorruptSceneError, DataFormatError, LayoutError
from coplan.types import Tag

log = logging.getLogger(__name__)

CHECK_COUNTS = ("av_rows_filled", "jump_rows_vehicle", "jump_rows_infrastructure", "jump_tracks",
                "light_frames_missing", "light_states_carried")
_COOP_COUNTS = ("official", "coplan", "matched", "frames", "frames_agree", "frames_extra", "points", "points_fused")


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


class _Split:
    """Accumulators of one split."""

    def __init__(self):
        self.agents = {"vehicle": [], "infrastructure": [], "cooperative": []}
        self.targets = self.incomplete = self.recovered = self.missing = self.filled = self.samples = 0
        self.skipped: dict[str, int] = {}
        self.corrupt: list[dict] = []
        self.bad: list[dict] = []
        self.checks = dict.fromkeys(CHECK_COUNTS, 0)
        self.scenes_with_jumps = 0
        self.coop: list[dict] = []

    def add_samples(self, result) -> None:
        self.samples += len(result.samples)
        for s in result.skipped:
            self.skipped[s.reason] = self.skipped.get(s.reason, 0) + 1
        for k in CHECK_COUNTS:
            self.checks[k] += int(result.checks.get(k, 0))
        self.scenes_with_jumps += bool(result.checks.get("jump_tracks", 0))
        for sample in result.samples:
            sc = sample.scene
            for ti in sc.target_indices[sc.fused.tags[sc.target_indices] == Tag.TARGET_AGENT]:
                self.targets += 1
                veh_valid = np.zeros(sc.fused.num_steps, bool)
                hit = np.flatnonzero(sc.vehicle.tags == Tag.TARGET_AGENT)
                if hit.size:
                    veh_valid = sc.vehicle.valid[hit[0]]
                fused_valid = sc.fused.valid[ti]
                if not veh_valid.all():
                    self.incomplete += 1
                    self.recovered += bool(fused_valid.all())
                    self.missing += int((~veh_valid).sum())
                    self.filled += int((~veh_valid & fused_valid).sum())

    def summary(self, scenes: int) -> dict:
        out = {
            "scenes": scenes,
            "bad_scenes": self.bad,
            "agents_per_scene": {k: _describe(v) for k, v in self.agents.items() if v},
            "samples": self.samples,
            "skipped_samples": self.skipped,
            "target_histories": self.targets,
            "target_history_incomplete_vehicle_pct": _pct(self.incomplete, self.targets),
            "target_history_recovered_by_fusion_pct": _pct(self.recovered, self.incomplete),
            "missing_steps_recovered_pct": _pct(self.filled, self.missing),
            "corrupt_scenes": self.corrupt,
            "repairs": {**self.checks, "scenes_with_jumps": self.scenes_with_jumps},
        }
        if self.coop:
            out["against_cooperative"] = _coop_summary(self.coop)
        return out


def _coop_summary(per_scene: list[dict]) -> dict:
    """Totals of ``CooperativeComparison.as_dict`` records (each with its "scene")."""
    total = {k: int(sum(r[k] if isinstance(r[k], int) else len(r[k]) for r in per_scene)) for k in _COOP_COUNTS}
    weighted = sum(r["offset_mean_m"] * r["points_fused"] for r in per_scene if r["points_fused"])
    maxima = [r["offset_max_m"] for r in per_scene if r["points_fused"]]
    return {
        "scenes": len(per_scene), **total,
        "recall": total["matched"] / total["official"] if total["official"] else 1.0,
        "precision": total["matched"] / total["coplan"] if total["coplan"] else 1.0,
        "offset_mean_m": weighted / total["points_fused"] if total["points_fused"] else math.nan,
        "offset_max_m": max(maxima) if maxima else math.nan,
        "target_frames_equal_scenes": sum(bool(r["target_frames_equal"]) for r in per_scene),
        "per_scene": per_scene,
    }


def inspect_dataset(root: str | Path, *, splits: list[str] | None = None, config: SampleConfig = SampleConfig(),
                    limit: int | None = None, maps: str | Path | None = None, strict: bool = False,
                    against_cooperative: bool = True, progress: bool = False) -> dict:
    """Summarise a V2X-Seq TFD folder (a JSON-serialisable dict).

    Args:
        root: the dataset root (see ``TFDDataset``).
        splits: the splits to read (default every split present); limit: first N scenes of each.
        maps: the folder of the HD maps (default ``<root>/maps``).
        strict: raise the first bad scene's error instead of counting it.
        against_cooperative: compare coplan's fusion with each scene's cooperative file
            (``compare_with_cooperative``), where there is one.
        progress: a tqdm bar per split.

    Target-history completeness is measured on every built sample: a target's history
    is *incomplete in the vehicle view* when its TARGET_AGENT id misses any of the
    ``history_steps`` steps; fusion *recovers* it when the fused track of that target
    is complete. ``missing_steps_recovered_pct`` is the share of the vehicle view's
    missing target steps that the fused track fills. ``repairs`` counts what the reader
    and the sample builder filled or left out (``FragmentSamples.checks``).
    """
    from tqdm import tqdm

    ds = TFDDataset(root, reader=config.reader, maps=maps)
    splits = list(splits or ds.splits)
    segmented: dict[str, object] = {}  # intersect id -> MapData, or the error reading its map
    summary: dict = {"root": str(ds.root), "maps_root": str(ds.maps_root), "layout": ds.layout, "splits": {},
                     "maps": {}}
    for split in splits:
        ids = ds.scene_ids(split, require_infrastructure=strict)[:limit]
        acc = _Split()
        for sid in tqdm(ids, desc=f"inspect {split}", unit="scene", disable=not progress):
            try:
                frag = ds.load(sid, split)
                iid = frag.intersect_id
                if iid not in segmented:
                    try:
                        hdmap = ds.hdmap(iid)
                        segmented[iid] = segment_map(hdmap, config.map)
                        summary["maps"][ds.map_path(iid).name] = map_statistics(hdmap)
                    except (DataFormatError, LayoutError) as exc:
                        segmented[iid] = exc  # read once; every scene of this map reports it
                if isinstance(segmented[iid], Exception):
                    raise segmented[iid]
                result = build_samples(frag, segmented[iid], config)
            except CorruptSceneError as exc:
                acc.skipped[exc.reason] = acc.skipped.get(exc.reason, 0) + 1
                acc.corrupt.append({"scene": sid, "reasons": [exc.reason]})
                continue
            except (DataFormatError, LayoutError) as exc:
                if strict:
                    raise
                log.warning("bad scene %s/%s: %s", split, sid, exc)
                acc.bad.append(bad_scene_record(split, sid, exc))
                continue
            acc.agents["vehicle"].append(frag.vehicle["id"].nunique())
            acc.agents["infrastructure"].append(frag.infrastructure["id"].nunique())
            acc.checks["av_rows_filled"] += int(frag.cooperative.attrs.get("av_rows_filled", 0)) \
                if frag.cooperative is not None else 0
            if frag.cooperative is not None:
                acc.agents["cooperative"].append(frag.cooperative["id"].nunique())
                if against_cooperative:
                    comparison = compare_with_cooperative(frag.vehicle, frag.infrastructure, frag.cooperative,
                                                          config=config.fusion, time=config.time)
                    acc.coop.append({"scene": sid, **comparison.as_dict()})
            acc.add_samples(result)
            if result.corrupt:
                acc.corrupt.append({"scene": sid, "reasons": sorted({s.reason for s in result.skipped})})
        summary["splits"][split] = acc.summary(len(ids))
    return summary


def format_summary(summary: dict) -> str:
    """Human-readable text of ``inspect_dataset``'s result."""
    lines = [f"dataset {summary['root']} (layout: {summary['layout']}; maps from {summary['maps_root']})"]
    for split, s in summary["splits"].items():
        bad = s["bad_scenes"]
        lines.append(f"\n[{split}] {s['scenes']} scenes ({s['scenes'] - len(bad)} read, {len(bad)} bad), "
                     f"{s['samples']} samples")
        for b in bad:
            lines.append(f"    bad scene {b['scene']}: {b['kind']}: {b['message']}")
        for view, d in s["agents_per_scene"].items():
            lines.append(f"  agents per scene, {view:<14} mean {d['mean']:>6}  min {d['min']:>4g}  max {d['max']:>4g}")
        lines.append(f"  target histories: {s['target_histories']}; incomplete in vehicle view: "
                     f"{s['target_history_incomplete_vehicle_pct']} %; made complete by fusion: "
                     f"{s['target_history_recovered_by_fusion_pct']} %; missing steps filled: "
                     f"{s['missing_steps_recovered_pct']} %")
        r = s["repairs"]
        lines.append(f"  repaired: {r['av_rows_filled']} AV rows given the default type and size; "
                     f"{r['jump_rows_vehicle'] + r['jump_rows_infrastructure']} rows of {r['jump_tracks']} tracks "
                     f"left out as position jumps ({r['jump_rows_vehicle']} vehicle, {r['jump_rows_infrastructure']} "
                     f"infrastructure; {r['scenes_with_jumps']} scenes); traffic lights: {r['light_frames_missing']} "
                     f"frames without any row, {r['light_states_carried']} lane states carried forward")
        if s["skipped_samples"]:
            lines.append("  skipped samples: " + ", ".join(f"{k}={v}" for k, v in sorted(s["skipped_samples"].items())))
        lines.append(f"  corrupt scenes: {len(s['corrupt_scenes'])}")
        for c in s["corrupt_scenes"]:
            lines.append(f"    {c['scene']}: {', '.join(c['reasons'])}")
        if "against_cooperative" in s:
            c = s["against_cooperative"]
            lines.append(f"  against the cooperative files ({c['scenes']} scenes, fused over the whole scene): "
                         f"associations recall {c['recall']:.3f} ({c['matched']}/{c['official']}), precision "
                         f"{c['precision']:.3f} ({c['matched']}/{c['coplan']}); matched frames {c['frames_agree']}/"
                         f"{c['frames']} (+{c['frames_extra']} frames coplan adds); fused points {c['points_fused']}/"
                         f"{c['points']}, offset mean {c['offset_mean_m']:.3f} m, max {c['offset_max_m']:.3f} m; "
                         f"TARGET_AGENT frames identical in {c['target_frames_equal_scenes']}/{c['scenes']} scenes")
    for name, m in summary["maps"].items():
        lines.append(f"\nmap {name}: {m['lanes']} lanes ({m['lane_length_km']} km, {m['intersection_lanes']} in "
                     f"junctions, {m['controlled_lanes']} signal-controlled), {m['stop_lines']} stop lines, "
                     f"{m['crosswalks']} crosswalks, {m['junctions']} junctions, "
                     f"{m['dangling_references']} references to lanes outside the map")
    return "\n".join(lines)
