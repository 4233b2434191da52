"""How a plan reads and how it did: the score table as text, and a plan against what really happened.

    print(format_score_table(result))                      # the best candidates and the chosen one
    scene_truth_metrics(scene, result.trajectory)          # closest approach, collision, TTC vs the truth
    prediction_shift(result.predictions, a, b)             # how far the others' futures move between candidates

Used by ``coplan demo``, the examples and the benchmarks.
"""
from __future__ import annotations

import numpy as np

from coplan.errors import ConfigError, ShapeError
from coplan.geometry import hold_last_valid
from coplan.types import PlanResult, PlanState, Prediction, Scene, Trajectory
from planners.metrics import collision_probability, time_to_collision


def _candidate_facts(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[C] path length [m] (from the first plan step) and [C] terminal speed [m/s] of plans [C,F,6]."""
    xy = states[..., PlanState.X:PlanState.Y + 1]
    length = np.linalg.norm(np.diff(xy, axis=-2), axis=-1).sum(axis=-1)
    return length, states[..., -1, PlanState.SPEED]


def score_table_rows(result: PlanResult, top: int = 5) -> list[int]:
    """Candidate indices of the printed table: the ``top`` best by total score, then the chosen
    one if it is not among them (ties keep the lower index)."""
    order = np.lexsort((np.arange(len(result.total)), -result.total))
    rows = [int(i) for i in order[:top]]
    if result.chosen_index not in rows:
        rows.append(int(result.chosen_index))
    return rows


def format_score_table(result: PlanResult, top: int = 5) -> str:
    """The candidate score table as text: one line per candidate of ``score_table_rows``.

    Columns: rank by total, candidate index, path length [m] and terminal speed [m/s] of the
    candidate, every metric of ``result.metric_names`` (gates 0/1 or probabilities, weighted
    metrics in [0, 1]) and the total; the chosen one is marked ``*``.
    """
    rows = score_table_rows(result, top)
    rank = np.empty(len(result.total), np.int64)
    rank[np.lexsort((np.arange(len(result.total)), -result.total))] = np.arange(1, len(result.total) + 1)
    length, v_end = _candidate_facts(result.candidates.states)
    short = {"no_at_fault_collision": "no_coll", "drivable_area": "drivable", "red_light": "red_light",
             "feasible": "feasible", "progress": "progress", "ttc": "ttc", "comfort": "comfort",
             "lane_centring": "centring", "envelope": "envelope", "occlusion": "occluded"}
    names = [short.get(n, n[:9]) for n in result.metric_names]
    head = f" {'rank':>4} {'cand':>4} {'len[m]':>6} {'v_end':>5} " + " ".join(f"{n:>9}" for n in names) + \
           f" {'total':>6}"
    lines = [head]
    for i in rows:
        mark = "*" if i == result.chosen_index else " "
        cells = " ".join(f"{v:9.3f}" for v in result.scores[i])
        lines.append(f"{mark}{rank[i]:>4d} {i:>4d} {length[i]:6.1f} {v_end[i]:5.1f} {cells} {result.total[i]:6.3f}")
    return "\n".join(lines)


def truth_metrics(trajectory: Trajectory | np.ndarray, ego_size, others_xy: np.ndarray, others_valid: np.ndarray,
                  others_sizes: np.ndarray, dt: float, *, others_ids: np.ndarray | None = None) -> dict:
    """How a plan does against what the others really did (their ground-truth futures).

    Args:
        trajectory:   the ego plan [F,6] (``PlanState``), step i at t0 + (i+1) dt.
        ego_size:     [2] length, width [m].
        others_xy:    [A,F',2] the others' true positions [m] at the same steps (F' >= F; the
                      first F are used).
        others_valid: [A,F'] bool, where they are known; agents never valid are ignored, gaps are
                      held at the nearest known position for the box tests (a collision counts
                      only at its first overlapping step, and only when that step is known).
        others_sizes: [A,2] length, width [m].
        dt:           [s] step.
        others_ids:   [A] names for the report (default the row numbers).
    Returns:
        dict: ``min_distance_m`` (smallest centre-to-centre distance at a known step) and
        ``min_distance_agent``; ``collision`` (the ego's box overlaps a true box) and
        ``collision_agents``; ``min_ttc_s`` (nuPlan TTC along the plan against the true motion,
        ``planners.metrics.time_to_collision``; inf when none within 3 s); ``progress_m`` (plan
        path length from its first step), ``end_speed`` [m/s], ``min_accel`` / ``max_accel`` [m/s^2].
    """
    states = trajectory.states if isinstance(trajectory, Trajectory) else np.asarray(trajectory, dtype=np.float64)
    xy = np.asarray(others_xy, dtype=np.float64)
    valid = np.asarray(others_valid, dtype=bool)
    ids = np.arange(len(xy)).astype(str) if others_ids is None else np.asarray(others_ids).astype(str)
    f = states.shape[0]
    xy, valid = xy[:, :f], valid[:, :f]
    known = valid.any(axis=1)
    xy, valid, ids, sizes = xy[known], valid[known], ids[known], np.asarray(others_sizes, dtype=np.float64)[known]
    length, v_end = _candidate_facts(states[None])
    out = {"progress_m": float(length[0]), "end_speed": float(v_end[0]),
           "min_accel": float(states[:, PlanState.ACCEL].min()), "max_accel": float(states[:, PlanState.ACCEL].max()),
           "min_distance_m": float("inf"), "min_distance_agent": None, "collision": False, "collision_agents": [],
           "min_ttc_s": float("inf")}
    if not len(xy):
        return out
    d = np.where(valid, np.linalg.norm(xy - states[None, :, :2], axis=-1), np.inf)
    a, _ = np.unravel_index(int(np.argmin(d)), d.shape)
    out["min_distance_m"], out["min_distance_agent"] = float(d.min()), str(ids[a])
    filled = np.stack([hold_last_valid(xy[..., k], valid) for k in range(2)], axis=-1)
    pred = Prediction(trajectories=filled[:, None], probabilities=np.ones((len(xy), 1)), agent_ids=ids, dt=dt)
    col = collision_probability(states, ego_size, pred, sizes)
    first = col.first_step[:, 0]
    hit = col.collides[:, 0] & valid[np.arange(len(xy)), np.maximum(first, 0)]
    out["collision"], out["collision_agents"] = bool(hit.any()), [str(i) for i in ids[hit]]
    ttc = time_to_collision(states, ego_size, pred, sizes, collisions=col)
    out["min_ttc_s"] = float(ttc.min_ttc_any)
    return out


def scene_truth_metrics(scene: Scene, trajectory: Trajectory | np.ndarray) -> dict:
    """``truth_metrics`` of a plan against ``scene.future`` (the others' ground truth; ego excluded).

    Raises ConfigError when the scene has no ground-truth future (online scenes).
    """
    if scene.future is None:
        raise ConfigError(f"scene {scene.scene_id} has no ground-truth future to evaluate against")
    others = np.flatnonzero(np.arange(scene.fused.num_agents) != scene.ego_index)
    return truth_metrics(trajectory, scene.fused.sizes[scene.ego_index, :2], scene.future[others],
                         scene.future_valid[others], scene.fused.sizes[others, :2], scene.dt,
                         others_ids=scene.fused.ids[others])


def prediction_shift(prediction: Prediction, a: int, b: int) -> dict[str, np.ndarray]:
    """How far the others' predicted futures move between candidates ``a`` and ``b``.

    Args:
        prediction: conditioned ``Prediction`` [C,A,K,F,2].
        a, b: candidate indices.
    Returns:
        dict of [A] arrays: ``mean_m`` / ``max_m`` the mean / max over modes and steps of the
        displacement of mode k between the two candidates [m] (modes matched by index),
        ``expected_m`` the displacement of the probability-weighted mean position at the last
        step [m]; ``agent_ids`` [A].
    """
    tr = prediction.trajectories
    if tr.ndim != 5:
        raise ShapeError(f"prediction_shift needs a conditioned prediction [C,A,K,F,2], got shape {tr.shape}")
    d = np.linalg.norm(tr[a] - tr[b], axis=-1)  # [A,K,F]
    pa, pb = prediction.probabilities[a], prediction.probabilities[b]
    mean_a = (pa[..., None, None] * tr[a]).sum(axis=1)
    mean_b = (pb[..., None, None] * tr[b]).sum(axis=1)
    return {"agent_ids": prediction.agent_ids, "mean_m": d.mean(axis=(1, 2)), "max_m": d.max(axis=(1, 2)),
            "expected_m": np.linalg.norm(mean_a[:, -1] - mean_b[:, -1], axis=-1)}


__all__ = ["format_score_table", "prediction_shift", "scene_truth_metrics", "score_table_rows", "truth_metrics"]
