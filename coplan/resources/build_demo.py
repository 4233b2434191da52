"""Rebuild the bundled demo folder (``coplan/resources/demo``) from a simulated dataset.

    coplan simulate --scenes 24 --out /tmp/coplan-demo-src --seed 7
    python -m coplan.resources.build_demo /tmp/coplan-demo-src --scene 000100 --frame 30

One fragment is copied in the TFD layout through the TFD writer, keeping only the road users
that come within ``--radius`` metres of the AV at some frame of the fragment (and every
tagged agent), and only the raw frames up to the end of the demo sample's 5 s future, so
that the folder stays small; the HD map is copied as it is and the
intentions file keeps the kept infrastructure ids. The cooperative view (the reference
fusion, optional in the reader) is left out unless ``--cooperative``. ``manifest.json`` records the source, the
scene, the frame and the trim; ``NOTICE.md`` says how to regenerate it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from coplan.data import TFDDataset, write_fragment
from coplan.data.fusion import frame_index
from coplan.data.intentions import read_intentions, write_intentions
from coplan.types import Tag

__all__ = ["trim_fragment", "build_demo"]

DEFAULT_OUT = Path(__file__).resolve().parent / "demo"


def _near_ids(table: pd.DataFrame, av_t: np.ndarray, av_xy: np.ndarray, radius: float, t0: float) -> set[str]:
    """Ids of ``table`` whose rows come within ``radius`` [m] of the AV at the same raw frame."""
    if len(table) == 0:
        return set()
    f = frame_index(table["timestamp"].to_numpy(), t0, 0.1)
    av_at = np.full((int(max(f.max(), av_t.max())) + 1, 2), np.nan)
    av_at[av_t] = av_xy
    ok = (f >= 0) & (f < len(av_at))
    d = np.full(len(table), np.inf)
    d[ok] = np.linalg.norm(table[["x", "y"]].to_numpy()[ok] - av_at[f[ok]], axis=-1)
    near = table["id"].to_numpy()[np.nan_to_num(d, nan=np.inf) <= radius]
    return set(map(str, near))


def _frames_up_to(table: pd.DataFrame | None, t0: float, last_frame: int | None) -> pd.DataFrame | None:
    if table is None or last_frame is None:
        return table
    f = frame_index(table["timestamp"].to_numpy(), t0, 0.1)
    return table[f <= last_frame].reset_index(drop=True)


def trim_fragment(fragment, radius: float, last_frame: int | None = None):
    """The fragment with only the road users within ``radius`` [m] of the AV at some frame
    (and, with ``last_frame``, only the raw frames up to it).

    Every row of a kept id is kept (its whole track). Vehicle-view agents tagged AV,
    TARGET_AGENT or AGENT_k are always kept; the cooperative view keeps the true agents of
    the kept sensor ids. Returns (trimmed fragment, kept infrastructure ids).
    """
    t0 = float(fragment.vehicle["timestamp"].min())
    fragment = dataclasses.replace(fragment, **{name: _frames_up_to(getattr(fragment, name), t0, last_frame) for name in
                                                ("vehicle", "infrastructure", "cooperative", "traffic_lights")})
    veh = fragment.vehicle
    av = veh[veh["tag"] == Tag.AV]
    av_t = frame_index(av["timestamp"].to_numpy(), t0, 0.1)
    av_xy = av[["x", "y"]].to_numpy()
    keep_v = _near_ids(veh, av_t, av_xy, radius, t0) | set(map(str, veh.loc[veh["tag"] != Tag.OTHERS, "id"]))
    keep_i = _near_ids(fragment.infrastructure, av_t, av_xy, radius, t0)
    vehicle = veh[veh["id"].astype(str).isin(keep_v)].reset_index(drop=True)
    infra = fragment.infrastructure[fragment.infrastructure["id"].astype(str).isin(keep_i)].reset_index(drop=True)
    coop = fragment.cooperative
    if coop is not None:
        mask = coop["car_side_id"].astype(str).isin(keep_v) | coop["road_side_id"].astype(str).isin(keep_i)
        true_ids = set(map(str, coop.loc[mask, "id"]))
        coop = coop[coop["id"].astype(str).isin(true_ids)].reset_index(drop=True)
    return dataclasses.replace(fragment, vehicle=vehicle, infrastructure=infra, cooperative=coop,
                               sources={}), keep_i


def build_demo(source: str | Path, scene: str, frame: int, out: str | Path = DEFAULT_OUT, *,
               radius: float = 40.0, cooperative: bool = False, command: str = "") -> Path:
    """Write the demo folder ``out`` from scene ``scene`` of the simulated dataset ``source``.

    Args:
        source: a ``coplan simulate`` output folder (TFD layout + ``intentions/``).
        scene:  scene id; its split is found in ``source``.
        frame:  the current raw frame the demo plans at (30..49).
        out:    destination (replaced).
        radius: [m] trim radius around the AV. Raw frames after ``frame + 50`` (the end of the
                demo sample's 5 s future) are left out too.
        cooperative: also copy the cooperative view (the reference fusion; optional in the TFD
                reader and unused by the demo; left out by default to keep the folder under 1 MB).
        command: the command that made ``source`` (recorded in the manifest).
    """
    source, out = Path(source), Path(out)
    ds = TFDDataset(source)
    split = next((s for s in ds.splits if scene in ds.scene_ids(s)), None)
    if split is None:
        raise SystemExit(f"scene {scene} is not in {source}")
    fragment = ds.load(scene, split)
    trimmed, keep_i = trim_fragment(fragment, radius, last_frame=int(frame) + 50)
    if not cooperative:
        trimmed = dataclasses.replace(trimmed, cooperative=None)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    write_fragment(trimmed, out)
    shutil.copytree(source / "maps", out / "maps")  # the simulator writes one map, sumo_hdmap1.json
    kept = {}
    for f, (ids, xy) in read_intentions(source, split, scene).items():
        keep = np.isin(ids.astype(str), list(keep_i))
        kept[f] = (ids[keep], xy[keep])
    write_intentions(out, split, scene, kept)
    sim_meta = {}
    if (source / "simulation.json").is_file():
        meta = json.loads((source / "simulation.json").read_text())
        sim_meta = {"seed": meta.get("seed"), "net": meta.get("net"),
                    "scene": next((s for r in meta.get("runs", []) for s in r["scenes"] if s["id"] == scene), None)}
    manifest = {"scene": scene, "split": split, "frame": int(frame), "trim_radius_m": radius,
                "last_raw_frame": int(frame) + 50,
                "source_command": command, "simulation": sim_meta,
                "rows": {"vehicle": len(trimmed.vehicle), "infrastructure": len(trimmed.infrastructure),
                         "cooperative": 0 if trimmed.cooperative is None else len(trimmed.cooperative)},
                "rows_before_trim": {"vehicle": len(fragment.vehicle), "infrastructure": len(fragment.infrastructure),
                                     "cooperative": 0 if fragment.cooperative is None else len(fragment.cooperative)}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, default=str) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", help="a coplan simulate output folder")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--frame", type=int, required=True, help="current raw frame of the demo (30..49)")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--radius", type=float, default=40.0, help="[m] keep road users this close to the AV")
    parser.add_argument("--cooperative", action="store_true", help="also copy the cooperative view")
    parser.add_argument("--command", default="", help="the command that made SOURCE (for the manifest)")
    args = parser.parse_args(argv)
    out = build_demo(args.source, args.scene, args.frame, args.out, radius=args.radius, cooperative=args.cooperative,
                     command=args.command)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
