"""The V2X link: what the vehicle receives of what the infrastructure shares.

What the infrastructure shares (its sensor's tracks and its predictions) reaches the vehicle
degraded by the link:

* **Delay.** Every message arrives ``delay`` seconds after it was captured. The
  representation is the *arrival* grid: the row that the vehicle has at its time ``t``
  carries the content captured at ``t - delay`` and is stamped ``t`` (the time it is used
  at). So shifting content by ``delay`` is the same as adding ``delay`` to the
  timestamps, and a consumer that does not know about the delay fuses stale data as if it
  were current, which is the robustness setting of the Co-MTP paper (0.5 s). A scene
  records the delay in ``V2XMeta(timestamp=t - delay, delay)`` (``V2XLinkConfig.meta``).
  Rows whose arrival falls after the end of the data are dropped (they have not arrived
  yet), and the first ``delay`` seconds carry no infrastructure data. Apply the link to a
  whole run before cutting it into scenes, so that only the run's start is empty.
* **Extra noise.** White Gaussian noise per row on x, y (``position_noise``), heading
  (``heading_noise``, wrapped) and vx, vy (``velocity_noise``), on top of the sensor's own.
* **Packet loss.** Every message is one captured frame; each is lost whole with
  probability ``packet_loss``.

``apply_link`` takes a trajectory table (``coplan.data.schema``: recorded or simulated
data, any delay) or sensor data that knows how the link degrades it (``LinkedData``: the
simulator's ``coplan.sim.sensors.Detections``, delays of whole frames, capture frames
kept). ``apply_link_to_prediction`` puts the infrastructure's shared prediction through
the link::

    received = apply_link_to_prediction(pred, link, rng)  # stamped t, positions noised
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np
import pandas as pd

from coplan.config import TimeConfig
from coplan.data.checks import check_number, check_rng, wrap_exact
from coplan.errors import ConfigError, ShapeError
from coplan.types import Prediction, V2XMeta

logger = logging.getLogger(__name__)

__all__ = ["V2XLinkConfig", "LinkedData", "apply_link", "apply_link_to_prediction"]

_STEP_TOL = 1e-6  # [fraction of a frame] a delay this close to a whole number of frames counts as one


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
        check_number(c, "delay", self.delay, 0.0, math.inf, hi_open=True)
        for name in ("position_noise", "heading_noise", "velocity_noise"):
            check_number(c, name, getattr(self, name), 0.0, math.inf, hi_open=True)
        check_number(c, "packet_loss", self.packet_loss, 0.0, 1.0)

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


@runtime_checkable
class LinkedData(Protocol):
    """Data that knows how the link degrades it (``coplan.sim.sensors.Detections``)."""

    def through_link(self, config: V2XLinkConfig, rng: np.random.Generator, dt: float | None = None):
        """The data as the vehicle receives it; ``dt`` [s] frame period (default: the data's own)."""


LinkData = TypeVar("LinkData", LinkedData, pd.DataFrame)


# ----------------------------------------------------------------------------- tracks
def apply_link(data: LinkData, config: V2XLinkConfig, rng: np.random.Generator,
               dt: float | None = None, *, until: float | None = None) -> LinkData:
    """What the vehicle receives of the infrastructure's tracks (see the module docstring).

    Args:
        data:   a trajectory table (``coplan.data.schema``), or ``LinkedData`` (``Detections``,
                the infrastructure view of the simulator).
        config: the link.
        rng:    draws, in this order: one loss draw per message, then the noise of the kept rows.
        dt:     [s] frame period. Table: defaults to ``TimeConfig().raw_dt``; used to group rows
                into messages (frames); any delay works. Detections: defaults to ``data.dt``; the
                delay must be a whole number of frames.
        until:  (tables only) [s] the last arrival time kept; default the table's last timestamp.
    Returns:
        The same type. Detections keep ``capture_frame``; ``status`` and ``visible`` move with
        the content (frames before the first arrival read ``DROPPED``, lost messages too).
    """
    rng = check_rng(rng)
    if not isinstance(config, V2XLinkConfig):
        raise TypeError(f"config must be a V2XLinkConfig, got {type(config).__name__}")
    if isinstance(data, pd.DataFrame):
        return _link_table(data, config, rng, TimeConfig().raw_dt if dt is None else dt, until)
    if isinstance(data, LinkedData):
        if until is not None:
            raise ConfigError("until applies to trajectory tables only; Detections end at their last frame")
        return data.through_link(config, rng, dt)
    raise TypeError(f"apply_link takes Detections or a trajectory DataFrame, got {type(data).__name__}")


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
    out["theta"] = wrap_exact(out["theta"].to_numpy(np.float64) + config.heading_noise * noise[:, 2])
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
    rng = check_rng(rng)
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
