"""The Predictor protocol every predictor implements (Co-MTP, its variants, the baselines).

A predictor maps a ``Scene`` (global frame, history at 5 Hz) to a ``Prediction`` of the
scene's other agents (every fused track except the ego), optionally conditioned on C
candidate ego plans:

    predict(scene)                       -> Prediction [A,K,F,2], probabilities [A,K]
    predict(scene, ego_plans)            -> Prediction [C,A,K,F,2], probabilities [C,A,K]

``ego_plans`` is a ``Trajectory`` with states [C,F,k] (``PlanState`` columns) or a bare
array of that shape. The C candidates are predicted in one batched pass: whatever does
not depend on the candidate is computed once.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from coplan.errors import ShapeError
from coplan.types import PlanState, Prediction, Scene, Trajectory


@runtime_checkable
class Predictor(Protocol):
    """Anything with ``num_modes``, ``future_steps`` and ``predict(scene, ego_plans=None)``."""

    num_modes: int
    future_steps: int

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        ...


@runtime_checkable
class DraftPredictor(Predictor, Protocol):
    """A predictor that can also draft its conditioned prediction more cheaply, for ranking candidates.

    ``predict_draft(scene, ego_plans)`` has ``predict``'s shapes ([C,A,K,F,2]); the planner ranks
    every candidate on the draft and predicts only the best few again with ``predict``
    (``coplan.PlanConfig.refined_candidates``). Co-MTP drafts with its decoder's initial
    regression, without the refinement CNN.
    """

    def predict_draft(self, scene: Scene, ego_plans: Trajectory | np.ndarray) -> Prediction:
        ...


def predicted_agents(scene: Scene) -> np.ndarray:
    """[A] indices into ``scene.fused`` of the agents a predictor predicts: all but the ego."""
    rows = np.arange(scene.fused.num_agents)
    return rows[rows != scene.ego_index]


def plan_states(ego_plans: Trajectory | np.ndarray | None, future_steps: int) -> np.ndarray | None:
    """Ego plans as a float64 array [C,F,k] (k >= 4 ``PlanState`` columns), checked; None stays None."""
    if ego_plans is None:
        return None
    states = ego_plans.states if isinstance(ego_plans, Trajectory) else np.asarray(ego_plans, dtype=np.float64)
    if states.ndim == 2:
        raise ShapeError(f"ego_plans must be [C,F,k] (a batch of candidates), got shape {states.shape}; "
                         "use ego_plans[None] for a single plan")
    if states.ndim != 3 or states.shape[1] != future_steps or states.shape[2] < PlanState.SPEED + 1:
        raise ShapeError(f"ego_plans must be [C,{future_steps},k>={PlanState.SPEED + 1}], got shape {states.shape}")
    if not np.isfinite(states).all():
        raise ShapeError("ego_plans hold non-finite values")
    return states
