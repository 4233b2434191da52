"""``CoMTPPredictor``: the ``Predictor`` protocol over a ``CoMTPModel``, with candidate sharing.

    predictor = CoMTPPredictor(CoMTPModel(CoMTPConfig.small()))
    pred = predictor.predict(scene)                      # Prediction [A,K,F,2], global frame
    pred = predictor.predict(scene, plans)               # plans [C,F,k] -> Prediction [C,A,K,F,2]

    shared = predictor.encode_shared(scene)              # graph + encoders + shared fusion, once
    pred_a = predictor.decode_conditioned(shared, plans_a)   # only plan nodes, agent fusion, decoder
    pred_b = predictor.decode_conditioned(shared, plans_b)

The agents predicted are ``predicted_agents(scene)`` (every fused track but the ego), in that
order; probabilities are the softmax over the K modes. Everything runs under
``torch.inference_mode()`` and the C candidates go through one batched pass: the history,
map, light and future encoders and every candidate-independent CTCA part run once (see
``CoMTPModel.encode_shared``).

``refine=False`` returns the decoder's initial regression instead of the last refinement stage
(both are trained; the refinement CNN is ~60% of the cost of decoding 32 candidates on CPU).

A model whose variant takes no ego plan ignores the plans; its prediction is computed once
and repeated C times (so the output shape is still [C,A,K,F,2]).

Others' future sources (``others_future=`` callable ``Scene -> OthersFuture | None``):

* ``scene_future_source()`` (default): ``scene.infra_prediction`` when present, tagged
  ``FutureSource.INFRA_MODEL`` (targets' own futures kept) — whatever filled that field at
  run time (the simulator's intention export, or an infrastructure model offline); pass
  ``scene_future_source(FutureSource.SIMULATOR)`` when it holds the simulator's intentions;
* ``InfraModelSource(infra_predictor)``: an infrastructure-only Co-MTP run on the scene;
* ``GroundTruthSource(noise_std, seed)``: ground truth + noise (training / oracle studies;
  the graph drops the targets' own futures).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from coplan.errors import ShapeError
from coplan.geometry import to_global
from coplan.types import Prediction, Scene, Trajectory
from predictors.base import plan_states, predicted_agents
from predictors.comtp.config import CoMTPConfig
from predictors.comtp.graph import (FutureSource, GraphBatch, OthersFuture, attach_plans, build_graph,
                                    ground_truth_future)
from predictors.comtp.model import CoMTPModel, CoMTPOutput, SharedEncoding

OthersFutureFn = Callable[[Scene], "OthersFuture | None"]


# ------------------------------------------------------------------ others' future sources
def scene_future_source(source: FutureSource = FutureSource.INFRA_MODEL) -> OthersFutureFn:
    """A source reading ``scene.infra_prediction`` (None when absent), tagged with ``source``."""
    source = FutureSource(source)

    def read(scene: Scene) -> OthersFuture | None:
        return None if scene.infra_prediction is None else OthersFuture(scene.infra_prediction, source)

    return read


class GroundTruthSource:
    """Ground truth + i.i.d. Gaussian noise of ``noise_std`` [m] (seeded); targets dropped by the graph."""

    def __init__(self, noise_std: float = 0.0, seed: int = 0):
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(seed)

    def __call__(self, scene: Scene) -> OthersFuture | None:
        return ground_truth_future(scene, self.noise_std, self.rng)


class InfraModelSource:
    """The infrastructure's predictions of the others by an infrastructure-only Co-MTP predictor.

    Only agents the infrastructure tracked (a stitched infrastructure partner) are kept.
    """

    def __init__(self, predictor: "CoMTPPredictor"):
        self.predictor = predictor

    def __call__(self, scene: Scene) -> OthersFuture | None:
        pred = self.predictor.predict(scene)
        rows = predicted_agents(scene)
        seen = scene.infra_partner[rows] >= 0
        if not seen.any():
            return None
        pred = Prediction(pred.trajectories[seen], pred.probabilities[seen], pred.agent_ids[seen], pred.dt, pred.t0)
        return OthersFuture(pred, FutureSource.INFRA_MODEL)


# ------------------------------------------------------------------ predictor
@dataclass(frozen=True)
class SharedScene:
    """The candidate-independent part of one scene's prediction (``CoMTPPredictor.encode_shared``).

    scene; agents [A] rows of ``scene.fused`` predicted (``predicted_agents``); graph (no plan);
    encoding (``SharedEncoding``).
    """

    scene: Scene
    agents: np.ndarray
    graph: GraphBatch
    encoding: SharedEncoding


def output_to_global(output: CoMTPOutput, graph: GraphBatch) -> tuple[np.ndarray, np.ndarray]:
    """Model output -> (trajectories [C,N_t,K,F,2] float64 global, probabilities [C,N_t,K] float64)."""
    traj = output.per_candidate(output.trajectories).detach().to("cpu", torch.float64).numpy()
    pose = graph.pose_agent[graph.target_agent].numpy()  # [N_t,3]
    glob = to_global(traj, pose[None, :, None, None, :2], pose[None, :, None, None, 2])
    prob = output.per_candidate(output.logits).detach().to("cpu", torch.float64).softmax(-1).numpy()
    return glob, prob / prob.sum(-1, keepdims=True)


class CoMTPPredictor:
    """Co-MTP behind the ``Predictor`` protocol (module docstring)."""

    def __init__(self, model: CoMTPModel, *, others_future: OthersFutureFn | None = None,
                 device: str | torch.device = "cpu", refine: bool = True):
        self.model = model.to(device).eval()
        self.refine = refine  # False: the initial regression only (faster for many candidates)
        self.config: CoMTPConfig = model.config
        self.device = torch.device(device)
        self.num_modes = self.config.num_modes
        self.future_steps = self.config.future_steps
        self.others_future = others_future if others_future is not None else scene_future_source()
        self._last_shared: SharedScene | None = None

    @classmethod
    def from_config(cls, config: CoMTPConfig, seed: int = 0, **kwargs) -> "CoMTPPredictor":
        """A predictor with freshly initialised weights (seeded)."""
        torch.manual_seed(seed)
        return cls(CoMTPModel(config), **kwargs)

    def encode_shared(self, scene: Scene) -> SharedScene:
        """Graph (no plan), encoders and candidate-independent fusion of ``scene``, once.

        The last scene's encoding is kept: asking again for the same ``Scene`` object (a planner's
        draft, then its best candidates) returns it without recomputing.
        """
        if self._last_shared is not None and self._last_shared.scene is scene:
            return self._last_shared
        shared = self._encode_shared(scene)
        self._last_shared = shared
        return shared

    def _encode_shared(self, scene: Scene) -> SharedScene:
        cfg = self.config
        agents = predicted_agents(scene)
        others = self.others_future(scene) if cfg.use_others_future else None
        graph = build_graph([scene], None, cfg, [others], targets=[agents]).to(self.device)
        with torch.inference_mode():
            encoding = self.model.encode_shared(graph)
        return SharedScene(scene, agents, graph, encoding)

    def decode_conditioned(self, shared: SharedScene, ego_plans: Trajectory | np.ndarray | None = None, *,
                           refine: bool | None = None) -> Prediction:
        """Predictions conditioned on ``ego_plans`` [C,F,k] (or unconditioned for None), one batched pass.

        ``refine``: run the refinement stages (default ``self.refine``).
        """
        cfg, scene = self.config, shared.scene
        refine = self.refine if refine is None else refine
        plans = plan_states(ego_plans, self.future_steps)
        plan = None
        if plans is not None and cfg.use_ego_plan:
            plan = attach_plans(shared.graph, [plans], cfg).plan
            plan = None if plan is None else plan.to(self.device)
        with torch.inference_mode():
            out = self.model.decode_conditioned(shared.encoding, plan, refine)
        traj, prob = output_to_global(out, shared.graph)
        if plans is None:
            traj, prob = traj[0], prob[0]
        elif plan is None:  # the variant ignores plans: the same prediction for every candidate
            c = plans.shape[0]
            traj = np.broadcast_to(traj, (c,) + traj.shape[1:]).copy()
            prob = np.broadcast_to(prob, (c,) + prob.shape[1:]).copy()
        pred = Prediction(trajectories=traj, probabilities=prob, agent_ids=scene.fused.ids[shared.agents],
                          dt=cfg.dt, t0=scene.timestamp)
        return pred.validate(f"CoMTPPredictor output for scene {scene.scene_id}")

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        """``Predictor.predict``: [A,K,F,2] without plans, [C,A,K,F,2] with plans [C,F,k]; global frame."""
        if not isinstance(scene, Scene):
            raise ShapeError(f"predict expects a Scene, received {type(scene).__name__}")
        plan_states(ego_plans, self.future_steps)  # fail fast on bad plans, before any encoding
        return self.decode_conditioned(self.encode_shared(scene), ego_plans)

    def predict_draft(self, scene: Scene, ego_plans: Trajectory | np.ndarray) -> Prediction:
        """``DraftPredictor.predict_draft``: ``predict`` without the refinement stages (the decoder's
        initial regression, which the loss trains too); the scene's encoding is kept for the
        ``predict`` of the best candidates that follows."""
        if not isinstance(scene, Scene):
            raise ShapeError(f"predict_draft expects a Scene, received {type(scene).__name__}")
        plan_states(ego_plans, self.future_steps)
        return self.decode_conditioned(self.encode_shared(scene), ego_plans, refine=False)
