"""Co-MTP: cooperative trajectory prediction with multi-temporal fusion (ICRA 2025), for coplan.

Three tiers (QCNet habit): ``layers`` (generic blocks), ``encoders`` / ``fusion`` / ``decoder``
(the model's modules), ``model`` (the wiring) — plus ``graph`` (scenes -> heterogeneous graph
and training targets, numpy -> torch), ``loss`` and ``predictor`` (the ``Predictor`` protocol).

Training step, end to end::

    from predictors.comtp import (CoMTPConfig, CoMTPModel, build_graph, build_targets, comtp_loss,
                                  ground_truth_future)
    cfg = CoMTPConfig.small()                       # or .paper(), or .variant("co_http")
    model = CoMTPModel(cfg)
    scenes = [s.scene for s in samples]
    graph = build_graph(scenes, [s.ego_plan for s in samples], cfg,
                        [ground_truth_future(sc, noise_std=0.2) for sc in scenes])
    loss = comtp_loss(model(graph), build_targets(scenes, graph), cfg)
    loss.total.backward()

Prediction (global frame, conditioned on C candidates in one pass)::

    predictor = CoMTPPredictor(model)
    pred = predictor.predict(scene, ego_plans)      # Prediction [C,A,K,F,2]

Choices where the paper, the reference code (xiaomiaozhang/Co-MTP) and this code differ:

* temporal encoders: two masked self-attention layers (paper), not the reference's
  SE-ResNet 1D CNNs; history nodes pool the last valid token, future nodes max-pool;
* future nodes: the quintic ego plan and infrastructure predictions (paper), not the raw,
  time-reversed ground truth (reference); a ground-truth source drops targets' own futures;
* CTCA: updated edge features are reused by the next layer (the reference's typo lost them);
  edges are updated before the attention in each layer (fusion.py explains why); residuals,
  pre-LayerNorm and a null key/value per relation attention; unread updates pruned;
* polygons (crosswalk, stop line, junction) are graph nodes with polygon2agent edges, like
  lanes (paper: map nodes), not edge features (reference);
* traffic lights are folded into lane features (mean GRU code of a lane's signals) instead of
  a light node type with one-hop edges;
* Γ is (dx, dy, sin, cos); the reference also had dz, here heights enter as the Z node feature;
* no self edges: the residual path carries a node's own state (reference: an agent-self edge);
* loss: winner picked on the last refinement stage (reference) with the paper's criterion
  (mean smooth-L1); regression averaged over all stages; only tagged targets supervised;
* no noise inside the model: robustness noise is a property of the data source
  (``GroundTruthSource(noise_std)``), so validation is clean unless asked (the reference
  applied +0.2 m / +0.2 rad noise in training and validation alike);
* ``map_point_stride`` (small: 2) lets the PointNet read every other map point on CPU;
* ``plan_fusion="decoder"`` (the small preset; the paper preset keeps the paper's "graph"):
  the ego plan is not a graph node; its F states, expressed in each target's frame, are keys
  of the decoder's cross-attention for the targets whose gate the plan enters. The CTCA
  layers then run once per scene instead of once per candidate, and each target reads the
  ego's position at every future step directly instead of a max-pooled plan code.
"""
from predictors.comtp.checkpoint import CheckpointError, load_model, load_pretrained, save_checkpoint
from predictors.comtp.config import VARIANTS, AgentView, CoMTPConfig, GraphConfig
from predictors.comtp.graph import (AgentFeature, EdgeSet, FutureFeature, FutureSource, GraphBatch, LaneAttribute,
                                    LaneFeature, LightFeature, OthersFuture, PlanInputs, RelPose, TargetBatch,
                                    attach_plans, build_graph, build_targets, ground_truth_future)
from predictors.comtp.loss import LossOutput, comtp_loss
from predictors.comtp.model import CoMTPModel, CoMTPOutput, SharedEncoding
from predictors.comtp.predictor import (CoMTPPredictor, GroundTruthSource, InfraModelSource, SharedScene,
                                        output_to_global, scene_future_source)

__all__ = [
    "CheckpointError", "load_model", "load_pretrained", "save_checkpoint",
    "VARIANTS", "AgentView", "CoMTPConfig", "GraphConfig", "AgentFeature", "EdgeSet", "FutureFeature",
    "FutureSource", "GraphBatch", "LaneAttribute", "LaneFeature", "LightFeature", "OthersFuture", "PlanInputs",
    "RelPose", "TargetBatch", "attach_plans", "build_graph", "build_targets", "ground_truth_future", "LossOutput",
    "comtp_loss", "CoMTPModel", "CoMTPOutput", "SharedEncoding", "CoMTPPredictor", "GroundTruthSource",
    "InfraModelSource", "SharedScene", "output_to_global", "scene_future_source",
]
