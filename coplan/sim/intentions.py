"""The infrastructure's intentions of the others, made from the simulator's ground truth.

``intentions_from_truth`` is the infrastructure's view of the others' futures "at first"
(issue 3, item 7): each agent's ground-truth future with noise, as a one-mode
``Prediction``; the infrastructure-only Co-MTP later replaces it through the same
``Scene.infra_prediction`` field. ``coplan.data.v2x.apply_link_to_prediction`` puts it
through the V2X link, ``coplan.data.intentions`` stores it and attaches it to a scene::

    n = round(link.delay / truth.dt)                      # prediction made at t - delay
    pred = intentions_from_truth(truth, frame - n, 25, 2, 1.0, rng, exclude={target_id})
    received = apply_link_to_prediction(pred, link, rng)  # stamped t, positions noised
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from coplan.data.checks import check_number, check_rng
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import hold_last_valid
from coplan.sim.sensors import Detections
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, Prediction

__all__ = ["intentions_from_truth"]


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
    rng = check_rng(rng)
    t = truth.num_frames
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= frame < t:
        raise ConfigError(f"frame must be an integer in [0, {t}), got {frame!r}")
    check_number("intentions_from_truth", "horizon_steps", horizon_steps, 1, math.inf, integer=True, hi_open=True)
    check_number("intentions_from_truth", "step", step, 1, math.inf, integer=True, hi_open=True)
    check_number("intentions_from_truth", "noise", noise, 0.0, math.inf, hi_open=True)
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
