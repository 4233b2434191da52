"""The V2X link, and the infrastructure's intentions of the others.

What the vehicle receives from the infrastructure is what the roadside sensor saw
(``coplan.sim.sensors.infrastructure_view``) and what it predicts, degraded by the link:

* **Delay.** Every message arrives ``delay`` seconds after it was captured. The
  representation is the *arrival* grid: the row that the vehicle has at its time ``t``
  carries the content captured at ``t - delay`` and is stamped ``t`` (the time it is used
  at). So shifting content by ``delay`` is the same as adding ``delay`` to the
  timestamps, and a consumer that does not know about the delay fuses stale data as if it
  were current, which is the robustness setting of the Co-MTP paper (0.5 s). The capture
  time is not lost: ``Detections.capture_frame`` keeps it per row, and a scene records the
  delay in ``V2XMeta(timestamp=t - delay, delay)`` (``V2XLinkConfig.meta``). Rows whose
  arrival falls after the end of the data are dropped (they have not arrived yet), and the
  first ``delay`` seconds carry no infrastructure data. Apply the link to a whole run
  before cutting it into scenes, so that only the run's start is empty.
* **Extra noise.** White Gaussian noise per row on x, y (``position_noise``), heading
  (``heading_noise``, wrapped) and vx, vy (``velocity_noise``), on top of the sensor's own.
* **Packet loss.** Every message is one captured frame; each is lost whole with
  probability ``packet_loss``.

``intentions_from_truth`` is the infrastructure's view of the others' futures "at first"
(issue 3, item 7): each agent's ground-truth future with noise, as a one-mode
``Prediction``; the infrastructure-only Co-MTP later replaces it through the same
``Scene.infra_prediction`` field. ``apply_link_to_prediction`` puts such a prediction
through the link::

    n = round(link.delay / truth.dt)                      # prediction made at t - delay
    pred = intentions_from_truth(truth, frame - n, 25, 2, 1.0, rng, exclude={target_id})
    received = apply_link_to_prediction(pred, link, rng)  # stamped t, positions noised
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Iterable, TypeVar

import numpy as np
import pandas as pd

from coplan.config import TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import hold_last_valid
from coplan.sim.sensors import Detections, DetectionStatus, _check_number, _check_rng, _wrap
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, Prediction, V2XMeta

logger = logging.getLogger(__name__)

__all__ = ["V2XLinkConfig", "apply_link", "apply_link_to_prediction", "intentions_from_truth"]

_STEP_TOL = 1e-6  # [fraction of a frame] a delay this close to a whole number of frames counts as one

LinkData = TypeVar("LinkData", Detections, pd.DataFrame)


@dataclass(frozen=True)
class V2XLinkConfig:
    """The infrastructure-to-vehicle link (all zero: a perfect link)."""

    delay: float = 0.0  # [s] latency: data is this old on arrival
    position_noise: float = 0.0  # [m] std of the extra noise on x and y (each)
    packet_loss: float = 0.0  # [0..1] probability that a message (one frame) is lost
    heading_noise: float = 0.0  # [rad] std of the extra heading noise (tracks only)
    velocity_noise: float = 0.0  # [m/s] std of the extra noise on vx and vy (each; tracks only)

    def __post_init__(self):
        c = type(self).__name__
        _check_number(c, "delay", self.delay, 0.0, math.inf, hi_open=True)
        for name in ("position_noise", "heading_noise", "velocity_noise"):
            _check_number(c, name, getattr(self, name), 0.0, math.inf, hi_open=True)
        _check_number(c, "packet_loss", self.packet_loss, 0.0, 1.0)

    def delay_steps(self, dt: float) -> int:
        """The delay in whole steps of ``dt`` [s]; ConfigError naming ``delay`` when it is not one."""
        if not (isinstance(dt, (int, float, np.number)) and dt > 0 and math.isfinite(dt)):
            raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")
        steps = self.delay / dt
        if abs(steps - round(steps)) > _STEP_TOL:
            raise ConfigError(f"V2XLinkConfig.delay={self.delay} s must be a whole number of frames of "
                              f"dt={dt} s to shift Detections (got {steps:.4g} frames); apply the link to the "
                              f"trajectory table instead, which takes any delay")
        return int(round(steps))

    def meta(self, current_time: float) -> V2XMeta:
        """The ``V2XMeta`` of a scene at ``current_time`` [s]: data captured at ``current_time - delay``."""
        return V2XMeta(timestamp=float(current_time) - self.delay, delay=self.delay)


# ----------------------------------------------------------------------------- tracks
def apply_link(data: LinkData, config: V2XLinkConfig, rng: np.random.Generator,
               dt: float | None = None, *, until: float | None = None) -> LinkData:
    """What the vehicle receives of the infrastructure's tracks (see the module docstring).

    Args:
        data:   ``Detections`` (infrastructure view) or a trajectory table (``coplan.data.schema``).
        config: the link.
        rng:    draws, in this order: one loss draw per message, then the noise of the kept rows.
        dt:     [s] frame period. Detections: defaults to ``data.dt``; the delay must be a whole
                number of frames. Table: defaults to ``TimeConfig().raw_dt``; used to group rows
                into messages (frames); any delay works.
        until:  (tables only) [s] the last arrival time kept; default the table's last timestamp.
    Returns:
        The same type. Detections keep ``capture_frame``; ``status`` and ``visible`` move with
        the content (frames before the first arrival read ``DROPPED``, lost messages too).
    """
    rng = _check_rng(rng)
    if not isinstance(config, V2XLinkConfig):
        raise TypeError(f"config must be a V2XLinkConfig, got {type(config).__name__}")
    if isinstance(data, Detections):
        if until is not None:
            raise ConfigError("until applies to trajectory tables only; Detections end at their last frame")
        return _link_detections(data, config, rng, data.dt if dt is None else dt)
    if isinstance(data, pd.DataFrame):
        return _link_table(data, config, rng, TimeConfig().raw_dt if dt is None else dt, until)
    raise TypeError(f"apply_link takes Detections or a trajectory DataFrame, got {type(data).__name__}")


def _link_detections(det: Detections, config: V2XLinkConfig, rng: np.random.Generator, dt: float) -> Detections:
    det.validate("apply_link: detections")
    shift = config.delay_steps(dt)
    t = det.num_frames
    lost = rng.random(t) < config.packet_loss  # [T] one draw per captured frame
    keep = ~lost[det.capture_frame]
    states = det.states[keep].copy()
    n = states.shape[0]
    noise = rng.standard_normal((n, 5))
    states[:, AgentState.X] += config.position_noise * noise[:, 0]
    states[:, AgentState.Y] += config.position_noise * noise[:, 1]
    states[:, AgentState.HEADING] = _wrap(states[:, AgentState.HEADING] + config.heading_noise * noise[:, 2])
    states[:, AgentState.VX] += config.velocity_noise * noise[:, 3]
    states[:, AgentState.VY] += config.velocity_noise * noise[:, 4]
    frame = det.frame[keep] + shift
    arrived = frame < t
    status = det.status.copy()
    lost_rows = np.zeros(status.shape, dtype=bool)
    lost_rows[det.agent[~keep], det.frame[~keep]] = True
    status[lost_rows] = DetectionStatus.DROPPED
    visible = det.visible
    if shift:
        shift = min(shift, t)
        head = np.where(det.status[:, :shift] == DetectionStatus.ABSENT, DetectionStatus.ABSENT,
                        DetectionStatus.DROPPED).astype(np.int8)
        status = np.concatenate([head, status[:, :t - shift]], axis=1)
        visible = np.concatenate([np.full((det.num_agents, shift), np.nan), visible[:, :t - shift]], axis=1)
    ids = det.sensor_id[keep][arrived]
    logger.debug("V2X link: %d of %d rows lost, %d not arrived, delay %d frames", int((~keep).sum()),
                 det.num_rows, int((~arrived).sum()), shift)
    return dataclasses.replace(
        det, frame=frame[arrived], agent=det.agent[keep][arrived], sensor_id=ids, states=states[arrived],
        z=det.z[keep][arrived], sizes=det.sizes[keep][arrived], capture_frame=det.capture_frame[keep][arrived],
        status=status, visible=visible.copy(), truth_of={s: det.truth_of[s] for s in dict.fromkeys(ids.tolist())})


_TABLE_COLUMNS = ("timestamp", "x", "y", "theta", "v_x", "v_y")


def _link_table(table: pd.DataFrame, config: V2XLinkConfig, rng: np.random.Generator, dt: float,
                until: float | None) -> pd.DataFrame:
    missing = [c for c in _TABLE_COLUMNS if c not in table.columns]
    if missing:
        raise ShapeError(f"apply_link: the trajectory table lacks columns {missing} (has {list(table.columns)})")
    if not (isinstance(dt, (int, float, np.number)) and dt > 0 and math.isfinite(dt)):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")
    if len(table) == 0:
        return table.copy()
    ts = table["timestamp"].to_numpy(dtype=np.float64)
    if not np.isfinite(ts).all():
        raise ShapeError("apply_link: the table's timestamps must be finite")
    message = np.rint((ts - ts.min()) / dt).astype(np.int64)
    lost = rng.random(int(message.max()) + 1) < config.packet_loss
    out = table.loc[~lost[message]].copy()
    n = len(out)
    noise = rng.standard_normal((n, 5))
    out["x"] = out["x"].to_numpy(np.float64) + config.position_noise * noise[:, 0]
    out["y"] = out["y"].to_numpy(np.float64) + config.position_noise * noise[:, 1]
    out["theta"] = _wrap(out["theta"].to_numpy(np.float64) + config.heading_noise * noise[:, 2])
    out["v_x"] = out["v_x"].to_numpy(np.float64) + config.velocity_noise * noise[:, 3]
    out["v_y"] = out["v_y"].to_numpy(np.float64) + config.velocity_noise * noise[:, 4]
    arrival = out["timestamp"].to_numpy(np.float64) + config.delay
    out["timestamp"] = arrival
    last = float(ts.max()) if until is None else float(until)
    out = out.loc[arrival <= last + 1e-3 * dt].reset_index(drop=True)
    logger.debug("V2X link: %d of %d rows lost, %d arrived", len(table) - n, len(table), len(out))
    return out


# ------------------------------------------------------------------------ predictions
def apply_link_to_prediction(prediction: Prediction, config: V2XLinkConfig, rng: np.random.Generator,
                             *, realign: bool = False) -> Prediction:
    """The infrastructure's shared prediction as the vehicle receives it.

    ``prediction`` is the one the infrastructure made at its capture time ``t0`` (for a scene
    at ``t``, the prediction made at ``t - delay``). The result is stamped with the arrival
    time ``t0 + delay``, in the arrival-grid representation of the tracks: by default its
    points are unchanged (stale content, labelled as current); with ``realign=True`` they are
    moved onto the arrival time grid instead (linear interpolation along the horizon, the last
    ``delay`` seconds extrapolated linearly from the last two points), for a consumer that
    compensates for the known delay. Then white noise of ``position_noise`` [m] is added to
    every point (a prediction has no heading or velocity: the other noises do not apply,
    and the probabilities are kept). Whole-message loss is not applied here: a lost prediction message is the
    caller's choice (``rng.random() < config.packet_loss``; keep the previous one).
    """
    rng = _check_rng(rng)
    prediction.validate("apply_link_to_prediction: prediction")
    traj = prediction.trajectories
    if realign and config.delay > 0:
        f = traj.shape[-2]
        pos = np.arange(f) + config.delay / prediction.dt  # [F] fractional index into the old points
        if f == 1:
            traj = traj.copy()
        else:
            j0 = np.clip(np.floor(pos).astype(np.int64), 0, f - 2)
            w = (pos - j0)[:, None]
            traj = traj[..., j0, :] + w * (traj[..., j0 + 1, :] - traj[..., j0, :])
    noisy = traj + config.position_noise * rng.standard_normal(traj.shape)
    return dataclasses.replace(prediction, trajectories=noisy, probabilities=prediction.probabilities.copy(),
                               t0=float(prediction.t0) + config.delay)


# ------------------------------------------------------------------------- intentions
def intentions_from_truth(truth: GroundTruth, frame: int, horizon_steps: int, step: int, noise: float,
                          rng: np.random.Generator, exclude: Iterable[str] = (), *,
                          detections: Detections | None = None) -> Prediction:
    """The infrastructure's intentions of the others: their ground-truth futures, noised.

    Args:
        truth:         the run.
        frame:         the current frame (the prediction's ``t0 = truth.timestamps[frame]``).
        horizon_steps: future points F (25 for 5 s at 5 Hz).
        step:          raw frames per point (2 at 10 Hz -> 5 Hz): point i is frame ``frame + step*(i+1)``.
        noise:         [m] std (per axis) of the error at the last point. The error is a random
                       walk along the horizon (independent Gaussian increments of std
                       ``noise / sqrt(F)``), so its std grows like ``noise * sqrt((i+1)/F)`` and the
                       predicted path stays smooth rather than jittering.
        rng:           draws one [A,F,2] block of increments.
        exclude:       true ids left out: the target agents (their future must never leak into
                       an input), and the ego when its own future is the plan being evaluated.
        detections:    when given (the infrastructure's ``Detections``), only agents it has a row
                       for captured at ``frame`` are predicted, named by their sensor id there;
                       otherwise every agent present at ``frame``, named by its true id.
    Returns:
        ``Prediction`` with trajectories [A,1,F,2], probabilities 1, dt = ``step * truth.dt``.
        Where an agent's future leaves the truth (it left the simulation, or the run ends),
        the points continue at constant velocity from its last known state.
    """
    rng = _check_rng(rng)
    t = truth.num_frames
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= frame < t:
        raise ConfigError(f"frame must be an integer in [0, {t}), got {frame!r}")
    _check_number("intentions_from_truth", "horizon_steps", horizon_steps, 1, math.inf, integer=True, hi_open=True)
    _check_number("intentions_from_truth", "step", step, 1, math.inf, integer=True, hi_open=True)
    _check_number("intentions_from_truth", "noise", noise, 0.0, math.inf, hi_open=True)
    if isinstance(exclude, str):
        raise ConfigError(f"exclude must be a collection of ids, got the string {exclude!r}")
    excluded = set(exclude)
    frame, h, step = int(frame), int(horizon_steps), int(step)
    present = truth.present[:, frame] & ~np.isin(truth.ids, list(excluded))
    names: dict[int, str] = {}
    if detections is not None:
        if detections.num_agents != truth.num_agents or detections.num_frames != t:
            raise ShapeError(f"detections cover {detections.num_agents} agents x {detections.num_frames} frames, "
                             f"the truth {truth.num_agents} x {t}")
        rows = np.flatnonzero(detections.capture_frame == frame)
        names = {int(a): str(s) for a, s in zip(detections.agent[rows], detections.sensor_id[rows])}
        tracked = np.zeros(truth.num_agents, dtype=bool)
        tracked[list(names)] = True
        present &= tracked
    agents = np.flatnonzero(present)
    a = agents.size
    frames = frame + step * np.arange(0, h + 1)  # [H+1] current frame first
    inside = frames < t
    clipped = np.minimum(frames, t - 1)
    known = truth.present[agents][:, clipped] & inside[None, :]  # [A,H+1]; the current frame is known
    src = hold_last_valid(np.broadcast_to(frames, known.shape), known).astype(np.int64)  # last known frame
    s = truth.states[agents[:, None], src]  # [A,H+1,5]
    gap = ((frames[None, :] - src) * truth.dt)[..., None]  # [s] since the last known frame
    xy = s[..., AgentState.X:AgentState.Y + 1] + gap * s[..., AgentState.VX:AgentState.VY + 1]
    walk = np.cumsum(rng.standard_normal((a, h, 2)) * (float(noise) / math.sqrt(h)), axis=1)
    traj = (xy[:, 1:] + walk)[:, None]  # [A,1,F,2]
    ids = [names[i] if detections is not None else str(truth.ids[i]) for i in agents.tolist()]
    return Prediction(trajectories=traj, probabilities=np.ones((a, 1)),
                      agent_ids=np.array(ids, dtype=str) if ids else np.zeros(0, dtype="<U1"),
                      dt=step * float(truth.dt), t0=float(truth.timestamps[frame])).validate(
                          "intentions_from_truth")
