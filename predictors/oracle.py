"""The oracle: a predictor that returns the scene's ground-truth future, the upper bound of prediction.

``GroundTruthFuture`` implements the ``Predictor`` protocol on scenes that carry their agents'
true future (``Scene.future`` / ``Scene.future_valid``; online scenes get it with
``coplan.sim.online.OnlineConfig.ground_truth_future`` from the closed loop's SUMO look-ahead,
recorded samples from the data path). Each agent gets one mode with probability 1: its true
positions at the scene's future steps. Steps where the truth has no position (the road user
left the net, or its track is not in the truth) hold the last true position; an agent with no
true position at all is extrapolated at its current velocity (``current_states``). Conditioned
on C ego candidates, the same prediction is broadcast to all C: the truth is one future, which
is also why this oracle knows nothing of how the others would react to each candidate (in the
closed loop the look-ahead drives the ego at its current speed).

Example:
    >>> oracle = GroundTruthFuture()
    >>> pred = oracle.predict(scene)                 # [A,1,25,2], probabilities 1
    >>> pred_c = oracle.predict(scene, candidates)   # [C,A,1,25,2]
"""
from __future__ import annotations

import numpy as np

from coplan.config import TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.types import Prediction, Scene, Trajectory
from predictors.base import plan_states, predicted_agents
from predictors.baselines import current_states

__all__ = ["GroundTruthFuture"]


class GroundTruthFuture:
    """The ground-truth future of every predicted agent as a 1-mode ``Prediction`` (module docstring)."""

    num_modes = 1

    def __init__(self, future_steps: int = TimeConfig().future_steps):
        if isinstance(future_steps, bool) or not isinstance(future_steps, int) or future_steps < 1:
            raise ConfigError(f"GroundTruthFuture.future_steps: expected an int >= 1, got {future_steps!r}")
        self.future_steps = future_steps

    def __repr__(self) -> str:
        return f"GroundTruthFuture(future_steps={self.future_steps})"

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        if scene.future is None or scene.future_valid is None:
            raise ConfigError(f"GroundTruthFuture: scene {scene.scene_id} has no ground-truth future (build "
                              f"online scenes with OnlineConfig(ground_truth_future=True))")
        f = self.future_steps
        if scene.future.shape[1] < f:
            raise ShapeError(f"GroundTruthFuture: scene {scene.scene_id} holds {scene.future.shape[1]} future "
                             f"steps, {f} are predicted")
        rows = predicted_agents(scene)
        truth, valid = scene.future[rows, :f], scene.future_valid[rows, :f]
        xy, vel, _ = current_states(scene, rows)
        cv = xy[:, None, :] + vel[:, None, :] * (scene.dt * np.arange(1, f + 1))[None, :, None]  # [A,F,2]
        out = np.empty_like(truth)
        for a in range(rows.shape[0]):
            steps = np.flatnonzero(valid[a])
            if steps.size == 0:
                out[a] = cv[a]
                continue
            # hold the last true position where the truth has none (nearest earlier valid step, else the first)
            idx = np.maximum.accumulate(np.where(valid[a], np.arange(f), -1))
            out[a] = truth[a, np.where(idx < 0, steps[0], idx)]
        traj = out[:, None]  # [A,1,F,2]
        prob = np.ones((rows.shape[0], 1))
        states = plan_states(ego_plans, f)
        if states is not None:
            c = states.shape[0]
            traj = np.broadcast_to(traj, (c,) + traj.shape).copy()
            prob = np.broadcast_to(prob, (c,) + prob.shape).copy()
        return Prediction(trajectories=traj, probabilities=prob, agent_ids=scene.fused.ids[rows], dt=scene.dt,
                          t0=scene.timestamp).validate("GroundTruthFuture")
