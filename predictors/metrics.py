"""Prediction metrics: minADE, minFDE and miss rate under the two evaluation protocols.

Two protocols (``shared/docs/v2x-seq-tfd.md``, "Evaluation protocols"); label every
number with the one that produced it.

``"devkit"`` (the default; V2X-Seq benchmark, HiVT, V2X-Graph). Per scored agent, with
its K modes and the valid future steps V (every step where the ground truth is valid):
    * ADE_k = mean over V of ||pred_k(t) - gt(t)||; FDE_k = that error at the last step of V;
    * best mode k* = argmin_k FDE_k (smallest endpoint error);
    * minADE = ADE_k*, minFDE = FDE_k*, miss = [minFDE > miss_threshold (2.0 m)].
Reported: each is the mean over scored agents (per agent type: over agents of that type;
overall: over all scored agents, whatever their type). The benchmark scores only the
TARGET_AGENT with K = 6. It runs at 10 Hz over 5 s; coplan's samples are 5 Hz, so minADE
averages 25 points instead of 50 (minFDE and MR are unaffected).

``"comtp-paper"`` (Co-MTP paper). Errors are taken at the 1 Hz points only (every
``round(1/dt)``-th step: steps 4, 9, 14, 19, 24 at 5 Hz, t = 1..5 s). For each horizon
h = 1..5 s and each scored agent:
    * minADE@h = min_k of the mean over the valid 1 Hz points t <= h of ||pred_k(t) - gt(t)||
      (the min over modes of each mode's ADE, taken independently of the FDE); defined when
      at least one of those points is valid;
    * minFDE@h = min_k ||pred_k(h) - gt(h)||, defined when the point at h is valid;
    * miss@h = [minFDE@h > miss_threshold].
Reported: for each agent type and horizon, the mean over the agents of that type where the
value is defined; per type, the mean of those over the horizons that have a value; overall,
the mean over the agent types (VEHICLE, BICYCLE, PEDESTRIAN) that have at least one
scored agent; types with no agent are skipped, not counted as 0. ``by_horizon`` gives the
per-horizon values averaged over types the same way. MR is the miss rate formed likewise
(miss at each horizon's endpoint, averaged over horizons, then over types).

Agents with nothing to score (devkit: no valid future step; comtp-paper: no valid 1 Hz
point) are not scored; ``PredictionMetrics`` counts them as ``skipped``.

The pure functions (``ade_fde``, ``min_ade_fde_mr``) take numpy arrays (or torch tensors)
and return per-agent numpy arrays; ``PredictionMetrics`` accumulates them batch by batch
with the shared ``update(pred, target, prob, valid)`` signature and reduces across
processes. ``evaluate_predictor`` runs a predictor over samples and scores it.

Example:
    >>> metric = PredictionMetrics("devkit")
    >>> for batch in loader:
    ...     metric.update(pred, target, prob, valid, types)   # [N,K,F,2], [N,F,2], [N,K], [N,F], [N]
    >>> metric.reduce_across_processes()                     # no-op unless torch.distributed is up
    >>> metric.compute()["minFDE"]
"""
from __future__ import annotations

import logging
import math
from typing import Iterable, NamedTuple

import numpy as np

from coplan.config import TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.types import AgentType, Scene, Trajectory
from predictors.base import Predictor, predicted_agents

log = logging.getLogger(__name__)

__all__ = ["PROTOCOLS", "ProtocolErrors", "ade_fde", "min_ade_fde_mr", "one_hz_steps", "PredictionMetrics",
           "evaluate_predictor"]

PROTOCOLS = ("devkit", "comtp-paper")
MISS_THRESHOLD = 2.0  # [m]
_UNTYPED = len(AgentType)  # accumulator row of agents scored without a type
_GROUP_NAMES = tuple(t.name for t in AgentType) + ("UNTYPED",)
_METRICS = ("minADE", "minFDE", "MR")


# ----------------------------------------------------------------------------- inputs
def _numpy(x, name: str, dtype=np.float64) -> np.ndarray | None:
    """numpy array of ``x`` (torch tensors are detached and moved to the CPU)."""
    if x is None:
        return None
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be an array of {np.dtype(dtype).name}, got {type(x).__name__}: {exc}")


def _check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    return protocol


def _prepare(pred, target, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked float64 pred [...,K,F,2], target [...,F,2] (zero where invalid), bool valid [...,F]."""
    pred = _numpy(pred, "pred")
    target = _numpy(target, "target")
    if pred.ndim < 3 or pred.shape[-1] != 2:
        raise ShapeError(f"pred must be [...,K,F,2], got shape {pred.shape}")
    if target.ndim < 2 or target.shape[-1] != 2 or target.shape != pred.shape[:-3] + pred.shape[-2:]:
        raise ShapeError(f"target must be [...,F,2] = {pred.shape[:-3] + pred.shape[-2:]} to match pred "
                         f"{pred.shape}, got shape {target.shape}")
    if valid is None:
        valid = np.ones(target.shape[:-1], dtype=bool)
    else:
        valid = _numpy(valid, "valid", dtype=bool)
        if valid.shape != target.shape[:-1]:
            raise ShapeError(f"valid must be [...,F] = {target.shape[:-1]}, got shape {valid.shape}")
    if not np.isfinite(pred).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(pred))[0])
        raise ShapeError(f"pred has {int((~np.isfinite(pred)).sum())} non-finite values, first at index {idx}")
    bad = valid & ~np.isfinite(target).all(axis=-1)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ShapeError(f"target is non-finite at {int(bad.sum())} valid steps, first at index {idx}")
    target = np.where(valid[..., None], target, 0.0)
    return pred, target, valid


def one_hz_steps(future_steps: int, dt: float) -> np.ndarray:
    """Indices of the 1 Hz points of a future of ``future_steps`` steps of ``dt`` s: [H].

    At 5 Hz over 5 s: [4, 9, 14, 19, 24] (t = 1, 2, 3, 4, 5 s).
    """
    stride = 1.0 / dt
    if not (dt > 0 and abs(stride - round(stride)) < 1e-6):
        raise ConfigError(f"comtp-paper needs 1/dt to be a whole number of steps per second, got dt={dt}")
    stride = int(round(stride))
    horizons = future_steps // stride
    if horizons < 1:
        raise ShapeError(f"comtp-paper needs at least 1 s of future, got {future_steps} steps of {dt} s")
    return stride * np.arange(1, horizons + 1) - 1


# ------------------------------------------------------------------------ pure functions
def ade_fde(pred, target, valid=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode ADE and FDE [m], masked.

    Args:
        pred:   [...,K,F,2] predicted positions.
        target: [...,F,2] ground truth (its values at invalid steps are ignored).
        valid:  [...,F] bool, True where the ground truth exists (default: all valid).
    Returns:
        ade [...,K]: mean displacement over the valid steps;
        fde [...,K]: displacement at the last valid step.
        Both are NaN for rows with no valid step.
    """
    pred, target, valid = _prepare(pred, target, valid)
    err = np.linalg.norm(pred - target[..., None, :, :], axis=-1)  # [...,K,F]
    n = valid.sum(axis=-1)  # [...]
    has = n > 0
    ade = (err * valid[..., None, :]).sum(axis=-1) / np.where(has, n, 1)[..., None]
    last = valid.shape[-1] - 1 - np.argmax(valid[..., ::-1], axis=-1)  # [...]
    fde = np.take_along_axis(err, np.broadcast_to(last[..., None, None], err.shape[:-1] + (1,)), axis=-1)[..., 0]
    ade = np.where(has[..., None], ade, np.nan)
    fde = np.where(has[..., None], fde, np.nan)
    return ade, fde


class ProtocolErrors(NamedTuple):
    """Per-agent errors under one protocol (NaN where undefined).

    devkit:       min_ade, min_fde, miss, best_mode [...]
    comtp-paper:  min_ade, min_fde, miss [...,H] (one column per 1 Hz horizon, 1..H s);
                  best_mode [...,H] (the endpoint-best mode at each horizon)
    ``miss`` is 1.0 / 0.0 (NaN where min_fde is undefined); ``best_mode`` is -1 there.
    """

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    best_mode: np.ndarray


def min_ade_fde_mr(pred, target, valid=None, *, protocol: str = "devkit", miss_threshold: float = MISS_THRESHOLD,
                   dt: float = TimeConfig.dt) -> ProtocolErrors:
    """Per-agent minADE, minFDE and miss under ``protocol`` (see the module docstring).

    Args:
        pred [...,K,F,2], target [...,F,2], valid [...,F] | None: as ``ade_fde``.
        protocol: ``"devkit"`` (best mode by endpoint error; ADE of that mode) or
            ``"comtp-paper"`` (1 Hz points, per horizon; minADE and minFDE each the min
            over modes, independently).
        miss_threshold: [m] a miss is a minFDE above it.
        dt: [s] step of pred/target (comtp-paper uses it to find the 1 Hz points).
    Returns:
        ``ProtocolErrors``; the mean over agents of ``miss`` is the miss rate.
    """
    _check_protocol(protocol)
    pred, target, valid = _prepare(pred, target, valid)
    if protocol == "devkit":
        ade, fde = ade_fde(pred, target, valid)  # [...,K]
        has = np.isfinite(fde[..., 0]) if fde.shape[-1] else np.zeros(fde.shape[:-1], bool)
        best = np.argmin(np.where(np.isfinite(fde), fde, np.inf), axis=-1)
        min_fde = np.take_along_axis(fde, best[..., None], axis=-1)[..., 0]
        min_ade = np.take_along_axis(ade, best[..., None], axis=-1)[..., 0]
        miss = np.where(has, (min_fde > miss_threshold).astype(np.float64), np.nan)
        return ProtocolErrors(min_ade, min_fde, miss, np.where(has, best, -1))
    steps = one_hz_steps(pred.shape[-2], dt)  # [H]
    err = np.linalg.norm(pred[..., steps, :] - target[..., None, steps, :], axis=-1)  # [...,K,H]
    v = valid[..., steps]  # [...,H]
    cum_err = np.cumsum(err * v[..., None, :], axis=-1)  # [...,K,H]
    cum_n = np.cumsum(v, axis=-1)  # [...,H]
    ade_h = cum_err / np.maximum(cum_n, 1)[..., None, :]
    min_ade = np.where(cum_n > 0, ade_h.min(axis=-2), np.nan)
    best = err.argmin(axis=-2)  # [...,H]
    min_fde = np.where(v, err.min(axis=-2), np.nan)
    miss = np.where(v, (min_fde > miss_threshold).astype(np.float64), np.nan)
    return ProtocolErrors(min_ade, min_fde, miss, np.where(v, best, -1))


# ---------------------------------------------------------------------- accumulation
class PredictionMetrics:
    """minADE / minFDE / MR (and optionally Brier-minFDE), accumulated per agent type.

    Args:
        protocol:       ``"devkit"`` or ``"comtp-paper"`` (module docstring).
        agent_types:    keep per-type sums (needed for comtp-paper's type average). With
                        False, ``types`` is ignored and every agent is in one group.
        miss_threshold: [m] (2.0).
        future_steps:   F of every update (fixes the accumulator shapes, so that processes
                        with no data still reduce); dt: [s] step of pred/target.

    ``update(pred, target, prob=None, valid=None, types=None)`` takes numpy arrays or torch
    tensors: pred [N,K,F,2], target [N,F,2], prob [N,K] (probabilities; unused by minADE/
    minFDE/MR, it gives Brier-minFDE = minFDE + (1 - p_best)^2 with the devkit best mode
    when every update passes it), valid [N,F] bool (default all valid), types [N]
    ``AgentType`` codes (None: the agents are scored as "UNTYPED", a group of its own).

    ``compute()`` returns a dict:
        protocol, num_modes, count (agents scored), skipped (agents with nothing to score),
        minADE, minFDE, MR (overall, formed as the protocol says), brier_minFDE (when prob
        was given), by_type {type name: {minADE, minFDE, MR, count[, brier_minFDE]}} for the
        groups with at least one scored agent, and for comtp-paper by_horizon
        {"1s": {minADE, minFDE, MR, count}, ...} (averaged over types).
    Values are NaN when nothing was scored.
    """

    def __init__(self, protocol: str = "devkit", agent_types: bool = True, *,
                 miss_threshold: float = MISS_THRESHOLD, future_steps: int = TimeConfig.future_steps,
                 dt: float = TimeConfig.dt):
        self.protocol = _check_protocol(protocol)
        self.agent_types = bool(agent_types)
        if not (math.isfinite(miss_threshold) and miss_threshold > 0):
            raise ConfigError(f"miss_threshold must be > 0 m, got {miss_threshold!r}")
        if int(future_steps) != future_steps or future_steps < 1:
            raise ConfigError(f"future_steps must be an integer >= 1, got {future_steps!r}")
        self.miss_threshold = float(miss_threshold)
        self.future_steps = int(future_steps)
        self.dt = float(dt)
        self.num_horizons = 1 if protocol == "devkit" else len(one_hz_steps(self.future_steps, self.dt))
        self.reset()

    def reset(self) -> None:
        g, h = len(_GROUP_NAMES), self.num_horizons
        self._sums = np.zeros((g, h, 3))  # sums of minADE, minFDE, miss per group and horizon
        self._counts = np.zeros((g, h, 3))  # how many values went into each sum
        self._scored = np.zeros(g)  # agents scored per group
        self._brier = np.zeros((g, 2))  # Brier-minFDE sum, count
        self._misc = np.zeros(3)  # skipped, updates without prob, largest K seen
        self._global: np.ndarray | None = None

    # ------------------------------------------------------------------- update
    def update(self, pred, target, prob=None, valid=None, types=None) -> None:
        """Accumulate one batch; see the class docstring for the shapes."""
        pred, target, valid = _prepare(pred, target, valid)
        if pred.ndim != 4:
            raise ShapeError(f"pred must be [N,K,F,2], got shape {pred.shape}")
        n, k, f = pred.shape[:3]
        if f != self.future_steps:
            raise ShapeError(f"pred has {f} future steps, this metric was built for future_steps="
                             f"{self.future_steps}")
        prob = _numpy(prob, "prob")
        if prob is not None:
            if prob.shape != (n, k):
                raise ShapeError(f"prob must be [N,K] = {(n, k)}, got shape {prob.shape}")
            if not np.isfinite(prob).all() or prob.min(initial=0.0) < -1e-6 or prob.max(initial=0.0) > 1 + 1e-6:
                raise ShapeError("prob must hold probabilities in [0, 1] (apply a softmax to logits first)")
        group = np.full(n, _UNTYPED, dtype=np.int64)
        if self.agent_types and types is not None:
            t = _numpy(types, "types", dtype=np.int64)
            if t.shape != (n,):
                raise ShapeError(f"types must be [N] = ({n},), got shape {t.shape}")
            bad = ~np.isin(t, [int(a) for a in AgentType])
            if bad.any():
                raise ShapeError(f"types hold codes {sorted(set(t[bad].tolist()))} outside AgentType "
                                 f"{[int(a) for a in AgentType]}")
            group = t
        err = min_ade_fde_mr(pred, target, valid, protocol=self.protocol, miss_threshold=self.miss_threshold,
                             dt=self.dt)
        values = np.stack([err.min_ade, err.min_fde, err.miss], axis=-1)  # [N,(H,)3]
        values = values.reshape(n, self.num_horizons, 3)
        defined = np.isfinite(values)
        scored = defined[:, :, 0].any(axis=1)  # minADE defined somewhere
        g = len(_GROUP_NAMES)
        for h in range(self.num_horizons):
            for m in range(3):
                ok = defined[:, h, m]
                self._sums[:, h, m] += np.bincount(group[ok], weights=values[ok, h, m], minlength=g)
                self._counts[:, h, m] += np.bincount(group[ok], minlength=g)
        self._scored += np.bincount(group[scored], minlength=g)
        self._misc[0] += int((~scored).sum())
        self._misc[2] = max(self._misc[2], k)
        if prob is None:
            self._misc[1] += 1
        else:
            if self.protocol == "devkit":
                best, min_fde = err.best_mode, err.min_fde
            else:
                dev = min_ade_fde_mr(pred, target, valid, protocol="devkit", miss_threshold=self.miss_threshold)
                best, min_fde = dev.best_mode, dev.min_fde
            ok = best >= 0
            p_best = prob[np.flatnonzero(ok), best[ok]]
            brier = min_fde[ok] + (1.0 - p_best) ** 2
            self._brier[:, 0] += np.bincount(group[ok], weights=brier, minlength=g)
            self._brier[:, 1] += np.bincount(group[ok], minlength=g)
        self._global = None

    # ---------------------------------------------------------------- reduction
    def _state(self) -> np.ndarray:
        return np.concatenate([self._sums.ravel(), self._counts.ravel(), self._scored, self._brier.ravel(),
                               self._misc])

    def _unpack(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        sizes = [self._sums.size, self._counts.size, self._scored.size, self._brier.size, self._misc.size]
        parts = np.split(flat, np.cumsum(sizes)[:-1])
        return {"sums": parts[0].reshape(self._sums.shape), "counts": parts[1].reshape(self._counts.shape),
                "scored": parts[2], "brier": parts[3].reshape(self._brier.shape), "misc": parts[4]}

    def reduce_across_processes(self) -> "PredictionMetrics":
        """Sum the accumulators over all processes (``torch.distributed``), when it is initialised.

        A no-op in a single process. Every rank must call it (it is a collective). The
        local accumulators are kept, so calling it again, or after more updates, gives
        the correct global figures; ``compute()`` uses the reduced state until the next
        ``update``. The largest K seen is reduced with a max; every other entry is a sum.
        """
        try:
            import torch
            import torch.distributed as dist
        except ImportError:  # pragma: no cover - torch is a dependency
            return self
        if not (dist.is_available() and dist.is_initialized()):
            return self
        device = torch.device("cpu")
        if dist.get_backend() == "nccl":
            device = torch.device("cuda", torch.cuda.current_device())
        state = torch.as_tensor(self._state(), dtype=torch.float64, device=device)
        k_max = state[-1:].clone()
        dist.all_reduce(state, op=dist.ReduceOp.SUM)
        dist.all_reduce(k_max, op=dist.ReduceOp.MAX)
        state[-1] = k_max[0]
        self._global = state.cpu().numpy()
        return self

    # ------------------------------------------------------------------ compute
    @property
    def skipped(self) -> int:
        """Agents passed to ``update`` with nothing to score (local to this process)."""
        return int(self._misc[0])

    def compute(self) -> dict:
        st = self._unpack(self._global) if self._global is not None else {
            "sums": self._sums, "counts": self._counts, "scored": self._scored, "brier": self._brier,
            "misc": self._misc}
        sums, counts, scored, brier, misc = st["sums"], st["counts"], st["scored"], st["brier"], st["misc"]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_gh = sums / counts  # [G,H,3], NaN where no value
            brier_g = brier[:, 0] / brier[:, 1]
        has_group = scored > 0
        with_brier = misc[1] == 0 and brier[:, 1].sum() > 0
        out: dict = {"protocol": self.protocol, "num_modes": int(misc[2]), "count": int(scored.sum()),
                     "skipped": int(misc[0])}
        by_type: dict[str, dict] = {}
        if self.protocol == "devkit":
            with np.errstate(invalid="ignore", divide="ignore"):
                overall = sums[:, 0].sum(axis=0) / counts[:, 0].sum(axis=0)
                brier_all = brier[:, 0].sum() / brier[:, 1].sum()
            per_group = mean_gh[:, 0]  # [G,3]
        else:
            per_group = _nanmean(mean_gh, axis=1)  # mean over horizons with a value -> [G,3]
            overall = _nanmean(per_group[has_group], axis=0) if has_group.any() else np.full(3, np.nan)
            brier_all = _nanmean(brier_g[has_group], axis=0) if has_group.any() else np.nan
            by_horizon = {}
            for h in range(self.num_horizons):
                vals = _nanmean(mean_gh[has_group, h], axis=0) if has_group.any() else np.full(3, np.nan)
                by_horizon[f"{h + 1}s"] = {**dict(zip(_METRICS, map(float, vals))),
                                           "count": int(counts[:, h, 1].sum())}
        out.update(dict(zip(_METRICS, map(float, overall))))
        if with_brier:
            out["brier_minFDE"] = float(brier_all)
        for gi in np.flatnonzero(has_group):
            entry = {**dict(zip(_METRICS, map(float, per_group[gi]))), "count": int(scored[gi])}
            if with_brier:
                entry["brier_minFDE"] = float(brier_g[gi])
            by_type[_GROUP_NAMES[gi]] = entry
        out["by_type"] = by_type
        if self.protocol != "devkit":
            out["by_horizon"] = by_horizon
        return out


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    """Mean over ``axis`` ignoring NaN; NaN (no warning) where everything is NaN."""
    x = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(x)
    n = ok.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, x, 0.0).sum(axis=axis) / np.where(n > 0, n, np.nan)


# ------------------------------------------------------------------------ evaluation
_TARGETS = ("target_agent", "tagged", "all")


def _target_rows(scene: Scene, targets: str) -> np.ndarray:
    if targets == "target_agent":
        rows = scene.target_indices[:1]
    elif targets == "tagged":
        rows = scene.target_indices
    else:
        rows = predicted_agents(scene)
    rows = np.asarray(rows, dtype=np.int64)
    return rows[rows != scene.ego_index]


def evaluate_predictor(predictor: Predictor, samples: Iterable, protocol: str = "devkit", *,
                       targets: str | None = None, condition_on_ego_plan: bool = False,
                       miss_threshold: float = MISS_THRESHOLD) -> dict:
    """Run ``predictor`` on every sample and score it under ``protocol``.

    Args:
        predictor: anything implementing the ``Predictor`` protocol.
        samples:   ``coplan.data.Sample`` objects (or bare ``Scene``) with ground-truth future.
        protocol:  ``"devkit"`` or ``"comtp-paper"``.
        targets:   which agents are scored: ``"target_agent"`` (the TARGET_AGENT,
                   ``scene.target_indices[0]``), ``"tagged"`` (every ``target_indices``
                   entry: TARGET_AGENT, AGENT_2 ...) or ``"all"`` (every predicted agent).
                   Default: ``"target_agent"`` for devkit, ``"all"`` for comtp-paper (whose
                   figures are averaged over agent types). The ego is never scored.
        condition_on_ego_plan: pass each sample's ``ego_plan`` as a single candidate
                   (``ego_plans = plan[None]``) and score that conditioned prediction.
        miss_threshold: [m].
    Returns:
        ``PredictionMetrics.compute()`` plus ``samples`` (how many were run) and ``targets``.
        Only valid future steps are scored; ``skipped`` counts the target agents with
        nothing to score (no valid future step; for comtp-paper, no valid 1 Hz point).
    """
    _check_protocol(protocol)
    targets = targets or ("target_agent" if protocol == "devkit" else "all")
    if targets not in _TARGETS:
        raise ConfigError(f"targets must be one of {_TARGETS}, got {targets!r}")
    metric: PredictionMetrics | None = None  # built on the first prediction (its F and dt)
    num = 0
    for sample in samples:
        scene = getattr(sample, "scene", sample)
        if scene.future is None:
            raise ShapeError(f"scene {scene.scene_id} has no ground-truth future (test_obs split?); "
                             "evaluation needs it")
        plans = None
        if condition_on_ego_plan:
            plan = getattr(sample, "ego_plan", None)
            if plan is None:
                raise ShapeError(f"scene {scene.scene_id}: condition_on_ego_plan needs Sample.ego_plan, got None")
            plans = plan.states[None] if isinstance(plan, Trajectory) else np.asarray(plan)[None]
        pred = predictor.predict(scene, plans)
        traj, prob = pred.trajectories, pred.probabilities
        if plans is not None:
            traj, prob = traj[0], prob[0]
        rows = _target_rows(scene, targets)
        index = {agent_id: i for i, agent_id in enumerate(pred.agent_ids.tolist())}
        missing = [scene.fused.ids[r] for r in rows if scene.fused.ids[r] not in index]
        if missing:
            raise ShapeError(f"scene {scene.scene_id}: the prediction has no rows for target agent ids {missing}")
        cols = np.array([index[scene.fused.ids[r]] for r in rows], dtype=np.int64)
        future, fvalid = scene.future[rows], scene.future_valid[rows]
        if future.shape[1] != traj.shape[-2]:
            raise ShapeError(f"scene {scene.scene_id}: ground truth has {future.shape[1]} future steps, "
                             f"the predictor {traj.shape[-2]}")
        if metric is None:
            metric = PredictionMetrics(protocol, miss_threshold=miss_threshold, future_steps=traj.shape[-2],
                                       dt=pred.dt)
        metric.update(traj[cols], future, prob[cols], fvalid, scene.fused.types[rows])
        num += 1
    if metric is None:
        metric = PredictionMetrics(protocol, miss_threshold=miss_threshold, future_steps=predictor.future_steps)
    out = metric.compute()
    out["samples"] = num
    out["targets"] = targets
    log.info("evaluated %d samples (%s, targets=%s): minADE %.3f minFDE %.3f MR %.3f, %d skipped", num, protocol,
             targets, out["minADE"], out["minFDE"], out["MR"], out["skipped"])
    return out
