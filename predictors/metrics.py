"""Prediction metrics: minADE, minFDE and miss rate under three evaluation protocols.

Three protocols (``shared/docs/v2x-seq-tfd.md``, "Evaluation protocols"); label every
number with the one that produced it. Only ``"v2x-seq"`` gives figures comparable with
published V2X-Seq numbers.

``"v2x-seq"`` (the V2X-Seq benchmark). One sample per scene: raw frames 0-49 observed,
50-99 predicted, at 10 Hz; only the TARGET_AGENT is scored, with K = 6, by the devkit rule
below on the 50 raw frames where its ground truth is valid. The ground truth is the
vehicle file as it is (``FragmentSamples.raw_future(i, include_jumps=True)``: the sample
builder's jump check, which masks implausible steps in every other use, is not applied).
The model sees the sample whose current frame is raw frame 49 with its usual history:
Co-MTP at 5 Hz takes 3 s (16 points, raw frames 19, 21, ..., 49), although the benchmark
makes 5 s available. Its 25 predictions (raw frames 51, 53, ..., 99) are interpolated
linearly to the 50 raw frames (``upsample_prediction``; frame 50 lies halfway between the
agent's current position at frame 49 and its first prediction). A scene is not scored when
its frame-49 sample does not exist (the TARGET_AGENT not observed at frame 49, a corrupt
scene, ...) or its TARGET_AGENT has no ground truth in frames 50-99; such scenes are counted
by reason in the report (``not_scored``), never dropped silently. Data: ``V2XSeqSamples``
(``predictors.data.SampleSet.v2x_seq_samples``).

``"devkit-windows"`` (the default; called ``"devkit"`` before: that name is refused). The
devkit's metric on coplan's own windows: 3 s + 5 s at 5 Hz, sliding over each scene (a
sample per current frame 30..49: about 20 per scene), not the benchmark's split. Per scored
agent, with its K modes and the valid future steps V (every step where the ground truth is valid):
    * ADE_k = mean over V of ||pred_k(t) - gt(t)||; FDE_k = that error at the last step of V;
    * best mode k* = argmin_k FDE_k (smallest endpoint error);
    * minADE = ADE_k*, minFDE = FDE_k*, miss = [minFDE > miss_threshold (2.0 m)].
Reported: each is the mean over scored agents (per agent type: over agents of that type;
overall: over all scored agents, whatever their type). By default only the TARGET_AGENT is
scored, with K = 6; minADE averages 25 points at 5 Hz. ``"v2x-seq"`` uses the same rule.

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

Agents with nothing to score (devkit-windows, v2x-seq: no valid future step; comtp-paper:
no valid 1 Hz point) are not scored; ``PredictionMetrics`` counts them as ``skipped``.

The pure functions (``ade_fde``, ``min_ade_fde_mr``, ``upsample_prediction``) take numpy
arrays (or torch tensors) and return numpy arrays; ``PredictionMetrics`` accumulates them
batch by batch with the shared ``update(pred, target, prob, valid)`` signature and reduces
across processes. ``evaluate_predictor`` runs a predictor over samples and scores it.

Example:
    >>> metric = PredictionMetrics("devkit-windows")
    >>> for batch in loader:
    ...     metric.update(pred, target, prob, valid, types)   # [N,K,F,2], [N,F,2], [N,K], [N,F], [N]
    >>> metric.reduce_across_processes()                     # no-op unless torch.distributed is up
    >>> metric.compute()["minFDE"]
    >>> evaluate_predictor(ConstantVelocity(6), SampleSet(roots, ("train", "val")), "v2x-seq")
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Iterable, NamedTuple, Sequence

import numpy as np

from coplan.config import TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.types import AgentType, Scene, Tag, Trajectory
from predictors.base import Predictor, predicted_agents

log = logging.getLogger(__name__)

__all__ = ["PROTOCOLS", "RENAMED_PROTOCOLS", "check_protocol", "ProtocolErrors", "ade_fde", "min_ade_fde_mr",
           "one_hz_steps", "upsample_prediction", "PredictionMetrics", "evaluate_predictor", "V2XSeqSample",
           "V2XSeqSamples", "NO_FUTURE", "v2x_seq_current_frame", "v2x_seq_samples_of", "score_v2x_seq_sample",
           "v2x_seq_report"]

PROTOCOLS = ("devkit-windows", "comtp-paper", "v2x-seq")
RENAMED_PROTOCOLS = {"devkit": "devkit-windows"}  # old name -> new name (old names are refused, never mapped)
_ENDPOINT_PROTOCOLS = ("devkit-windows", "v2x-seq")  # best mode by endpoint error, ADE of that mode
# The V2X-Seq benchmark's split: raw frames 0..49 observed, 50..99 scored, at 10 Hz.
V2X_SEQ_RAW_DT = 0.1  # [s]
V2X_SEQ_OBSERVED_FRAMES = 50
V2X_SEQ_FUTURE_FRAMES = 50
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


def check_protocol(protocol: str) -> str:
    """``protocol`` when it is one of ``PROTOCOLS``; ``ConfigError`` otherwise (saying so for a renamed one)."""
    if protocol in RENAMED_PROTOCOLS:
        raise ConfigError(f"protocol {protocol!r} was renamed {RENAMED_PROTOCOLS[protocol]!r} (coplan's sliding "
                          f"5 Hz windows, not the V2X-Seq benchmark's split, which is 'v2x-seq'); protocols are "
                          f"{', '.join(PROTOCOLS)}")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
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


def upsample_prediction(pred, current, stride: int = 2) -> np.ndarray:
    """Positions predicted every ``stride`` raw frames -> every raw frame, by linear interpolation.

    How a 5 Hz model is scored at the benchmark's 10 Hz (``"v2x-seq"``).

    Args:
        pred:    [...,F,2] [m] positions at raw frames t + stride, t + 2*stride, ..., t + F*stride
                 (5 Hz predictions of 10 Hz data, stride 2: raw frames 51, 53, ..., 99 for t = 49).
        current: [...,2] [m] the agent's position at the current raw frame t, which anchors the
                 first interval; ``current[..., None, :]`` is broadcast against ``pred`` (so
                 [2] serves a [K,F,2] prediction, [N,1,2] a [N,K,F,2] one).
        stride:  raw frames per predicted step (an integer >= 1; 1 returns ``pred``).
    Returns:
        [...,stride*F,2] [m] positions at raw frames t+1 .. t + stride*F: every stride-th one
        is ``pred``'s own point, the ones between lie on the straight segment between its
        neighbours (at stride 2, frame t+1 is halfway between ``current`` and ``pred[0]``).

    Example: current (0, 0), pred [(2, 0), (4, 2)], stride 2 -> [(1, 0), (2, 0), (3, 1), (4, 2)].
    """
    pred = _numpy(pred, "pred")
    current = _numpy(current, "current")
    if pred.ndim < 2 or pred.shape[-1] != 2:
        raise ShapeError(f"pred must be [...,F,2], got shape {pred.shape}")
    if current.ndim < 1 or current.shape[-1] != 2:
        raise ShapeError(f"current must be [...,2], got shape {current.shape}")
    if int(stride) != stride or stride < 1:
        raise ConfigError(f"stride must be an integer >= 1, got {stride!r}")
    stride = int(stride)
    try:
        anchor = np.broadcast_to(current[..., None, :], pred.shape[:-2] + (1, 2))
    except ValueError:
        raise ShapeError(f"current {current.shape} does not broadcast against pred {pred.shape} "
                         f"(current[..., None, :] must broadcast to {pred.shape[:-2] + (1, 2)})") from None
    points = np.concatenate([anchor, pred], axis=-2)  # [...,F+1,2] at raw offsets 0, s, 2s, ..., Fs
    j = np.arange(1, stride * pred.shape[-2] + 1)  # raw offsets 1..sF
    lo = (j - 1) // stride  # the point before (or at) offset j - 1
    w = ((j - stride * lo) / stride)[:, None]  # (0, 1]: 1 exactly at pred's own points
    return points[..., lo, :] * (1.0 - w) + points[..., lo + 1, :] * w


class ProtocolErrors(NamedTuple):
    """Per-agent errors under one protocol (NaN where undefined).

    devkit-windows, v2x-seq: min_ade, min_fde, miss, best_mode [...]
    comtp-paper:  min_ade, min_fde, miss [...,H] (one column per 1 Hz horizon, 1..H s);
                  best_mode [...,H] (the endpoint-best mode at each horizon)
    ``miss`` is 1.0 / 0.0 (NaN where min_fde is undefined); ``best_mode`` is -1 there.
    """

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    best_mode: np.ndarray


def min_ade_fde_mr(pred, target, valid=None, *, protocol: str = "devkit-windows",
                   miss_threshold: float = MISS_THRESHOLD, dt: float = TimeConfig.dt) -> ProtocolErrors:
    """Per-agent minADE, minFDE and miss under ``protocol`` (see the module docstring).

    Args:
        pred [...,K,F,2], target [...,F,2], valid [...,F] | None: as ``ade_fde``.
        protocol: ``"devkit-windows"`` or ``"v2x-seq"`` (the same rule on whatever steps
            pred/target hold: best mode by endpoint error; ADE of that mode) or
            ``"comtp-paper"`` (1 Hz points, per horizon; minADE and minFDE each the min over
            modes, independently).
        miss_threshold: [m] a miss is a minFDE above it.
        dt: [s] step of pred/target (comtp-paper uses it to find the 1 Hz points).
    Returns:
        ``ProtocolErrors``; the mean over agents of ``miss`` is the miss rate.
    """
    check_protocol(protocol)
    pred, target, valid = _prepare(pred, target, valid)
    if protocol in _ENDPOINT_PROTOCOLS:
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
        protocol:       ``"devkit-windows"``, ``"comtp-paper"`` or ``"v2x-seq"`` (module docstring).
        agent_types:    keep per-type sums (needed for comtp-paper's type average). With
                        False, ``types`` is ignored and every agent is in one group.
        miss_threshold: [m] (2.0).
        future_steps:   F of every update (fixes the accumulator shapes, so that processes
                        with no data still reduce); dt: [s] step of pred/target. Defaults:
                        the model's 25 steps of 0.2 s; for v2x-seq the benchmark's 50 of 0.1 s
                        (the only values it accepts).

    ``update(pred, target, prob=None, valid=None, types=None)`` takes numpy arrays or torch
    tensors: pred [N,K,F,2], target [N,F,2], prob [N,K] (probabilities; unused by minADE/
    minFDE/MR, it gives Brier-minFDE = minFDE + (1 - p_best)^2 with the endpoint-best mode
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

    def __init__(self, protocol: str = "devkit-windows", agent_types: bool = True, *,
                 miss_threshold: float = MISS_THRESHOLD, future_steps: int | None = None, dt: float | None = None):
        self.protocol = check_protocol(protocol)
        self.agent_types = bool(agent_types)
        benchmark = protocol == "v2x-seq"
        if future_steps is None:
            future_steps = V2X_SEQ_FUTURE_FRAMES if benchmark else TimeConfig.future_steps
        if dt is None:
            dt = V2X_SEQ_RAW_DT if benchmark else TimeConfig.dt
        if not (math.isfinite(miss_threshold) and miss_threshold > 0):
            raise ConfigError(f"miss_threshold must be > 0 m, got {miss_threshold!r}")
        if int(future_steps) != future_steps or future_steps < 1:
            raise ConfigError(f"future_steps must be an integer >= 1, got {future_steps!r}")
        if benchmark and (future_steps != V2X_SEQ_FUTURE_FRAMES or abs(dt - V2X_SEQ_RAW_DT) > 1e-9):
            raise ConfigError(f"v2x-seq scores {V2X_SEQ_FUTURE_FRAMES} steps of {V2X_SEQ_RAW_DT} s (raw frames "
                              f"50..99 at 10 Hz), got future_steps={future_steps}, dt={dt}")
        self.miss_threshold = float(miss_threshold)
        self.future_steps = int(future_steps)
        self.dt = float(dt)
        self.num_horizons = 1 if protocol in _ENDPOINT_PROTOCOLS else len(one_hz_steps(self.future_steps, self.dt))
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
            if self.protocol in _ENDPOINT_PROTOCOLS:
                best, min_fde = err.best_mode, err.min_fde
            else:
                dev = min_ade_fde_mr(pred, target, valid, protocol="devkit-windows",
                                     miss_threshold=self.miss_threshold)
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
        if self.protocol in _ENDPOINT_PROTOCOLS:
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
        if self.protocol not in _ENDPOINT_PROTOCOLS:
            out["by_horizon"] = by_horizon
        return out


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    """Mean over ``axis`` ignoring NaN; NaN (no warning) where everything is NaN."""
    x = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(x)
    n = ok.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, x, 0.0).sum(axis=axis) / np.where(n > 0, n, np.nan)


# ------------------------------------------------------------- the V2X-Seq benchmark
@dataclass(frozen=True)
class V2XSeqSample:
    """One scene under the V2X-Seq benchmark (``"v2x-seq"``): the model's input and the 10 Hz truth.

    sample:       ``coplan.data.Sample`` whose current frame is raw frame 49 (the model's input,
                  at its own rate: Co-MTP's 3 s of history at 5 Hz)
    target_row:   the TARGET_AGENT's row in ``sample.scene.fused``
    future:       [R,2] [m] global: the TARGET_AGENT at raw frames 50..99 (R = 50), zero where invalid
    future_valid: [R] bool: the frames the vehicle file has a row for (implausible jumps included)
    raw_dt:       [s] step of ``future`` (0.1)
    source:       the scene it comes from, e.g. ``"ROOT:val/1001"``
    """

    sample: object
    target_row: int
    future: np.ndarray
    future_valid: np.ndarray
    raw_dt: float = V2X_SEQ_RAW_DT
    source: str = ""

    @property
    def scene(self) -> Scene:
        return self.sample.scene

    @property
    def ego_plan(self) -> Trajectory | None:
        return self.sample.ego_plan


class V2XSeqSamples:
    """The V2X-Seq benchmark's samples of a data set: one per scene that can be scored; the rest counted.

    ``len``, ``[i]`` -> ``V2XSeqSample`` (``get(i)``: built on access) and iteration.
    ``not_scored`` [(scene, reason)]: the scenes with no benchmark sample, e.g.
    ``target_not_observed_at_current_step`` (the TARGET_AGENT is not observed at raw frame 49);
    ``scenes`` counts both. Made by ``predictors.data.SampleSet.v2x_seq_samples()``, or from a
    list with ``V2XSeqSamples.of``.
    """

    def __init__(self, size: int, get: Callable[[int], V2XSeqSample],
                 not_scored: Sequence[tuple[str, str]] = ()):
        self._size, self._get = int(size), get
        self.not_scored = [(str(scene), str(reason)) for scene, reason in not_scored]

    @classmethod
    def of(cls, items: Sequence[V2XSeqSample], not_scored: Sequence[tuple[str, str]] = ()) -> "V2XSeqSamples":
        items = list(items)
        return cls(len(items), items.__getitem__, not_scored)

    @property
    def scenes(self) -> int:
        """Every scene considered: those with a sample and those not scored."""
        return self._size + len(self.not_scored)

    def __len__(self) -> int:
        return self._size

    def __getitem__(self, i: int) -> V2XSeqSample:
        if not -self._size <= i < self._size:
            raise IndexError(f"benchmark sample {i} outside [0, {self._size})")
        return self._get(i % self._size)

    def __iter__(self):
        return (self[i] for i in range(self._size))


def v2x_seq_current_frame(time: TimeConfig) -> int:
    """The raw frame of the benchmark's sample (49); ``ConfigError`` when ``time`` cannot give it.

    The benchmark observes raw frames 0..49 and scores 50..99 at 10 Hz, so it needs
    ``raw_dt`` 0.1 s, ``observed_frames`` 50, a 5 s future, and frame 49 among the current frames.
    """
    frame = time.observed_frames - 1
    problems = []
    if abs(time.raw_dt - V2X_SEQ_RAW_DT) > 1e-9:
        problems.append(f"raw_dt {V2X_SEQ_RAW_DT} s (10 Hz), got {time.raw_dt}")
    if time.observed_frames != V2X_SEQ_OBSERVED_FRAMES:
        problems.append(f"observed_frames {V2X_SEQ_OBSERVED_FRAMES} (raw frames 0..49), got {time.observed_frames}")
    raw_future = time.future_s / time.raw_dt
    if abs(raw_future - V2X_SEQ_FUTURE_FRAMES) > 1e-6:
        problems.append(f"a future of {V2X_SEQ_FUTURE_FRAMES} raw frames (5 s), got {raw_future:g} "
                        f"({time.future_steps} steps of {time.dt} s)")
    if frame not in time.current_frames:
        problems.append(f"a sample at raw frame observed_frames - 1 = {frame}, got current frames "
                        f"{time.first_current_frame}..{time.last_current_frame}")
    if problems:
        raise ConfigError("the v2x-seq protocol needs " + "; ".join(problems))
    return frame


def v2x_seq_samples_of(samples) -> V2XSeqSamples:
    """``samples`` as the benchmark's samples: a ``V2XSeqSamples`` as it is, a ``SampleSet`` by its
    ``v2x_seq_samples()``; anything else (bare ``Sample`` lists lack the 10 Hz truth) is refused."""
    if isinstance(samples, V2XSeqSamples):
        return samples
    make = getattr(samples, "v2x_seq_samples", None)
    if callable(make):
        return make()
    raise ConfigError(f"v2x-seq scores one sample per scene against its raw 10 Hz ground truth: pass a "
                      f"predictors.data.SampleSet or its v2x_seq_samples(), got {type(samples).__name__}")


NO_FUTURE = "target_agent_has_no_ground_truth_in_frames_50_99"


def score_v2x_seq_sample(metric: PredictionMetrics, item: V2XSeqSample, traj, prob, dt: float) -> bool:
    """Score one TARGET_AGENT prediction under v2x-seq; False when its 10 Hz truth is empty (not scored).

    Args:
        metric: a ``PredictionMetrics("v2x-seq")``.
        item:   the benchmark sample.
        traj:   [K,F,2] [m] global: the TARGET_AGENT's predicted modes, every ``dt`` s after frame 49.
        prob:   [K] their probabilities, or None.
        dt:     [s] the prediction's step: a whole multiple of ``item.raw_dt`` with F * stride = 50
                (5 Hz: 25 steps, interpolated to 10 Hz by ``upsample_prediction``).
    """
    if metric.protocol != "v2x-seq":
        raise ConfigError(f"score_v2x_seq_sample needs a v2x-seq metric, got {metric.protocol!r}")
    traj = _numpy(traj, "traj")
    ratio = dt / item.raw_dt
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-6:
        raise ShapeError(f"{item.source}: prediction step {dt} s is not a whole multiple of the benchmark's "
                         f"{item.raw_dt} s")
    if traj.ndim != 3 or traj.shape[1] * stride != item.future.shape[0]:
        raise ShapeError(f"{item.source}: prediction must be [K,F,2] with F * {stride} = {item.future.shape[0]} "
                         f"raw frames, got shape {traj.shape} every {dt} s")
    scene = item.scene
    if scene.fused.tags[item.target_row] != Tag.TARGET_AGENT:
        raise ShapeError(f"{item.source}: row {item.target_row} ({scene.fused.ids[item.target_row]}) is tagged "
                         f"{Tag(scene.fused.tags[item.target_row]).name}, the benchmark scores the TARGET_AGENT")
    dense = upsample_prediction(traj, scene.fused.xy[item.target_row, -1], stride)  # [K,50,2]
    metric.update(dense[None], item.future[None], None if prob is None else _numpy(prob, "prob")[None],
                  item.future_valid[None], scene.fused.types[[item.target_row]])
    return bool(np.asarray(item.future_valid).any())


def v2x_seq_report(out: dict, samples: V2XSeqSamples, missed: Sequence[tuple[str, str]] = ()) -> dict:
    """``out`` (``PredictionMetrics.compute()``) plus how many scenes were scored, and why not the others.

    Adds ``scenes`` (every scene considered), ``scenes_scored``, ``not_scored`` {reason: count}
    and ``not_scored_scenes`` [[scene, reason], ...]: ``samples.not_scored`` plus ``missed``,
    the (scene, reason) of benchmark samples run but not scored (``NO_FUTURE``: the
    TARGET_AGENT has no ground truth in frames 50..99).
    """
    missed = list(samples.not_scored) + [(str(s), str(r)) for s, r in missed]
    counts: dict[str, int] = {}
    for _, reason in missed:
        counts[reason] = counts.get(reason, 0) + 1
    out = dict(out, scenes=samples.scenes, scenes_scored=int(out["count"]), not_scored=counts,
               not_scored_scenes=[list(m) for m in missed])
    if missed:
        log.warning("v2x-seq: %d of %d scenes not scored (%s)", len(missed), samples.scenes,
                    ", ".join(f"{r}: {n}" for r, n in sorted(counts.items())))
    return out


def _evaluate_v2x_seq(predictor: Predictor, samples: V2XSeqSamples, condition_on_ego_plan: bool,
                      miss_threshold: float) -> dict:
    metric = PredictionMetrics("v2x-seq", miss_threshold=miss_threshold)
    missed = []
    for item in samples:
        scene = item.scene
        plans = _ego_plans(item, scene) if condition_on_ego_plan else None
        pred = predictor.predict(scene, plans)
        traj, prob = pred.trajectories, pred.probabilities
        if plans is not None:
            traj, prob = traj[0], prob[0]
        target_id = scene.fused.ids[item.target_row]
        cols = np.flatnonzero(np.asarray(pred.agent_ids) == target_id)
        if not cols.size:
            raise ShapeError(f"{item.source}: the prediction has no row for the TARGET_AGENT {target_id}")
        if not score_v2x_seq_sample(metric, item, traj[cols[0]], prob[cols[0]], pred.dt):
            missed.append((item.source, NO_FUTURE))
    out = v2x_seq_report(metric.compute(), samples, missed)
    out["samples"] = len(samples)
    out["targets"] = "target_agent"
    log.info("evaluated %d of %d scenes (v2x-seq): minADE %.3f minFDE %.3f MR %.3f", out["count"], out["scenes"],
             out["minADE"], out["minFDE"], out["MR"])
    return out


def _ego_plans(sample, scene: Scene) -> np.ndarray:
    """[1,F,k]: the sample's ego plan as the single candidate of a conditioned prediction."""
    plan = getattr(sample, "ego_plan", None)
    if plan is None:
        raise ShapeError(f"scene {scene.scene_id}: condition_on_ego_plan needs Sample.ego_plan, got None")
    return plan.states[None] if isinstance(plan, Trajectory) else np.asarray(plan)[None]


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


def evaluate_predictor(predictor: Predictor, samples: Iterable, protocol: str = "devkit-windows", *,
                       targets: str | None = None, condition_on_ego_plan: bool = False,
                       miss_threshold: float = MISS_THRESHOLD) -> dict:
    """Run ``predictor`` on every sample and score it under ``protocol``.

    Args:
        predictor: anything implementing the ``Predictor`` protocol.
        samples:   ``coplan.data.Sample`` objects (or bare ``Scene``) with ground-truth future;
                   for ``"v2x-seq"`` a ``predictors.data.SampleSet`` (its one sample per
                   scene is taken) or ``V2XSeqSamples``.
        protocol:  ``"devkit-windows"``, ``"comtp-paper"`` or ``"v2x-seq"`` (module docstring).
        targets:   which agents are scored: ``"target_agent"`` (the TARGET_AGENT,
                   ``scene.target_indices[0]``), ``"tagged"`` (every ``target_indices``
                   entry: TARGET_AGENT, AGENT_2 ...) or ``"all"`` (every predicted agent).
                   Default: ``"target_agent"`` for devkit-windows and v2x-seq (which accepts
                   nothing else), ``"all"`` for comtp-paper (whose figures are averaged over
                   agent types). The ego is never scored.
        condition_on_ego_plan: pass each sample's ``ego_plan`` as a single candidate
                   (``ego_plans = plan[None]``) and score that conditioned prediction.
        miss_threshold: [m].
    Returns:
        ``PredictionMetrics.compute()`` plus ``samples`` (how many were run) and ``targets``.
        Only valid future steps are scored; ``skipped`` counts the target agents with
        nothing to score (no valid future step; for comtp-paper, no valid 1 Hz point).
        For v2x-seq also ``scenes``, ``scenes_scored``, ``not_scored`` {reason: count} and
        ``not_scored_scenes`` (``v2x_seq_report``).
    """
    check_protocol(protocol)
    targets = targets or ("all" if protocol == "comtp-paper" else "target_agent")
    if targets not in _TARGETS:
        raise ConfigError(f"targets must be one of {_TARGETS}, got {targets!r}")
    if protocol == "v2x-seq":
        if targets != "target_agent":
            raise ConfigError(f"v2x-seq scores the TARGET_AGENT only, got targets={targets!r}")
        return _evaluate_v2x_seq(predictor, v2x_seq_samples_of(samples), condition_on_ego_plan, miss_threshold)
    if isinstance(samples, V2XSeqSamples):
        raise ConfigError(f"{protocol} scores coplan's sliding windows (about 20 samples per scene); got the "
                          "V2X-Seq benchmark's one sample per scene: pass the SampleSet")
    metric: PredictionMetrics | None = None  # built on the first prediction (its F and dt)
    num = 0
    for sample in samples:
        scene = getattr(sample, "scene", sample)
        if scene.future is None:
            raise ShapeError(f"scene {scene.scene_id} has no ground-truth future (test_obs split?); "
                             "evaluation needs it")
        plans = _ego_plans(sample, scene) if condition_on_ego_plan else None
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
