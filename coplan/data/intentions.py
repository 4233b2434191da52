"""The infrastructure's intentions of the others: stored next to a dataset (``read_intentions`` /
``write_intentions``), attached to a scene (``attach_intentions``) or taken out of it
(``vehicle_only``).

A simulated dataset (``coplan.sim.dataset``) stores, next to each TFD fragment, the
infrastructure's intentions of the others at every current frame, in
``<root>/intentions/<split>/<scene>.npz``: future positions named by the *infrastructure
sensor's* track ids. The predictor's graph builder reads ``scene.infra_prediction`` by
*fused* track id, so the ids go through the scene's fusion: infrastructure id -> row of
``scene.infrastructure`` -> the fused track whose ``scene.infra_partner`` is that row (an
infrastructure-only fused track may also carry the infrastructure id itself)::

    from coplan.data.intentions import attach_intentions, read_intentions
    ids, xy = read_intentions(root, split, fragment_id)[sample.frame]
    scene = attach_intentions(sample.scene, ids, xy)          # scene.infra_prediction: [A',1,25,2]
    alone = vehicle_only(scene)                                # what the vehicle knows without V2X
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from coplan.errors import ShapeError
from coplan.types import AgentTracks, Prediction, Provenance, Scene

log = logging.getLogger(__name__)

__all__ = ["intentions_path", "read_intentions", "write_intentions", "attach_intentions", "fused_rows_of_infra_ids",
           "vehicle_only"]


# ------------------------------------------------------------------------------ storage
def intentions_path(root: str | Path, split: str, scene_id: str) -> Path:
    """``<root>/intentions/<split>/<scene_id>.npz``: where a scene's intentions are stored."""
    return Path(root) / "intentions" / split / f"{scene_id}.npz"


def read_intentions(root: str | Path, split: str, scene_id: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The stored intentions of one scene: current raw frame -> (infrastructure ids [A], xy [A,F,2] [m])."""
    with np.load(intentions_path(root, split, scene_id)) as blob:
        frames = sorted({int(k.split("_")[0]) for k in blob.files})
        return {f: (blob[f"{f}_ids"], blob[f"{f}_xy"].astype(np.float64)) for f in frames}


def write_intentions(root: str | Path, split: str, scene_id: str,
                     intentions: dict[int, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Store ``intentions`` (current raw frame -> (ids [A] str, xy [A,F,2] [m])) where ``read_intentions``
    finds them; positions are stored as float32 (sub-millimetre at map coordinates). Returns the path."""
    blobs = {}
    for f, (ids, xy) in intentions.items():
        blobs[f"{f}_ids"] = np.asarray(ids).astype(str)
        blobs[f"{f}_xy"] = np.asarray(xy).astype(np.float32)
    path = intentions_path(root, split, scene_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **blobs)
    return path


# ------------------------------------------------------------------------------- scenes
def fused_rows_of_infra_ids(scene: Scene, infra_ids: np.ndarray) -> np.ndarray:
    """[A'] int64 row of ``scene.fused`` for each infrastructure sensor id (-1 when none).

    A fused track is found through ``scene.infra_partner`` (fused row -> infrastructure row);
    failing that, a fused track carrying the infrastructure id itself. The ego's row is never
    returned (-1), and each fused row is used at most once (the first id wins).
    """
    infra_ids = np.asarray(infra_ids).astype(str)
    infra_row = {str(i): r for r, i in enumerate(scene.infrastructure.ids.tolist())}
    fused_of_infra: dict[int, int] = {}
    for a, r in enumerate(scene.infra_partner.tolist()):
        if r >= 0 and r not in fused_of_infra:
            fused_of_infra[r] = a
    fused_row = {str(i): a for a, i in enumerate(scene.fused.ids.tolist())}
    out = np.full(len(infra_ids), -1, np.int64)
    used: set[int] = set()
    for k, rid in enumerate(infra_ids.tolist()):
        a = fused_of_infra.get(infra_row.get(rid, -1), fused_row.get(rid, -1))
        if a < 0 or a == scene.ego_index or a in used:
            continue
        out[k] = a
        used.add(a)
    return out


def attach_intentions(scene: Scene, infra_ids: np.ndarray, xy: np.ndarray, dt: float = 0.2,
                      t0: float | None = None) -> Scene:
    """``scene`` with ``infra_prediction`` filled from the infrastructure's intentions.

    Args:
        scene:     the scene (``scene.infrastructure``, ``scene.infra_partner`` give the fusion).
        infra_ids: [A'] infrastructure sensor track ids of the intentions.
        xy:        [A',F,2] (or [A',K,F,2] with equal-probability modes) future positions [m],
                   global frame, step ``dt`` after ``t0``.
        dt:        [s] step of the intentions.
        t0:        [s] the time the intentions start from; default the scene's current time.
    Returns:
        A new ``Scene`` whose ``infra_prediction`` is a ``Prediction`` [A'',K,F,2] over the fused
        tracks the ids map to (ids with no fused track, and the ego, are left out; logged at
        debug level), ``agent_ids`` = fused ids. No intention maps: ``infra_prediction`` is None.
    Raises:
        ShapeError: ``xy`` is not [A',F,2] / [A',K,F,2] matching ``infra_ids``, or not finite.
    """
    infra_ids = np.asarray(infra_ids).astype(str)
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim == 3:
        xy = xy[:, None]
    if xy.ndim != 4 or xy.shape[-1] != 2 or xy.shape[0] != len(infra_ids):
        raise ShapeError(f"attach_intentions: xy must be [A',F,2] or [A',K,F,2] with A'={len(infra_ids)}, "
                         f"got shape {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ShapeError(f"attach_intentions: xy of scene {scene.scene_id} holds non-finite values")
    rows = fused_rows_of_infra_ids(scene, infra_ids)
    keep = rows >= 0
    if (~keep).any():
        log.debug("scene %s: %d of %d intentions have no fused track, left out", scene.scene_id,
                  int((~keep).sum()), len(rows))
    if not keep.any():
        return dataclasses.replace(scene, infra_prediction=None)
    k = xy.shape[1]
    pred = Prediction(trajectories=xy[keep], probabilities=np.full((int(keep.sum()), k), 1.0 / k),
                      agent_ids=scene.fused.ids[rows[keep]], dt=float(dt),
                      t0=scene.timestamp if t0 is None else float(t0))
    return dataclasses.replace(scene, infra_prediction=pred.validate(f"Scene {scene.scene_id}.infra_prediction"))


def vehicle_only(scene: Scene) -> Scene:
    """``scene`` as the vehicle alone knows it: no V2X.

    Fused tracks keep only the steps the vehicle observed (provenance VEHICLE or BOTH, which
    become VEHICLE); tracks the vehicle never observed in the history are dropped, as are the
    infrastructure tracks, the infrastructure partners and ``infra_prediction``. Targets the
    vehicle never saw are dropped from ``target_indices``; ``future`` keeps the kept rows (the
    ground truth is not a sensor view). Shapes as in ``Scene`` with A' <= A agents.
    """
    prov = scene.provenance
    seen = (prov == Provenance.VEHICLE) | (prov == Provenance.BOTH)  # [A,T]
    keep = seen.any(axis=1)
    keep[scene.ego_index] = True
    rows = np.flatnonzero(keep)
    new_index = np.full(scene.fused.num_agents, -1, np.int64)
    new_index[rows] = np.arange(len(rows))
    fused = scene.fused.select(rows)
    valid = seen[rows] | (rows == scene.ego_index)[:, None] & fused.valid
    fused = dataclasses.replace(fused, valid=valid, states=np.where(valid[..., None], fused.states, 0.0),
                                z=np.where(valid, fused.z, 0.0))
    provenance = np.where(valid, Provenance.VEHICLE, Provenance.NONE).astype(np.int8)
    targets = new_index[scene.target_indices]
    return dataclasses.replace(
        scene, fused=fused, provenance=provenance, infra_partner=np.full(len(rows), -1, np.int32),
        infrastructure=AgentTracks.empty(scene.fused.timestamps), ego_index=int(new_index[scene.ego_index]),
        target_indices=targets[targets >= 0].astype(np.int32),
        future=None if scene.future is None else scene.future[rows],
        future_valid=None if scene.future_valid is None else scene.future_valid[rows],
        infra_prediction=None).validate()
