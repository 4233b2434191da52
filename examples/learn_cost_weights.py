"""Learn the QP refiner's cost weights from demonstrations, DIPP-style, through the differentiable planner.

    python examples/learn_cost_weights.py [--seed 5] [--scenes 8] [--epochs 12] [--lr 0.15] [--out PNG]

Demonstrations: the ego's recorded future (``scene.future`` of the AV row, 5 s at 5 Hz) in a SUMO
simulation of the ``signalised_4way`` preset (``coplan.sim.dataset.simulate_dataset``, fixed seed),
every fourth sample of each fragment whose future is complete. Fragments are split in two: the
first ~70% of them train, the rest are held out (no sample of a held-out fragment is seen).

For each demonstration ``coplan.plan_differentiable`` runs the planner once (route, candidate
lattice, constant-velocity prediction conditioned on every candidate, scoring, QP refinement of
the best candidate) and keeps the refinement as a differentiable layer
(``DifferentiablePlan.refine``). Training then adjusts the 8 cost weights of the QP
(``planners.refine.problem.CostWeight``: tracking s / d, acceleration, jerk, lateral offset / rate /
acceleration, clearance slack), parameterised as ``exp(log_w)`` so they stay positive, by Adam on

    loss = mean over steps of |refined position - demonstrated position|^2   [m^2]

whose gradient reaches the weights through the QP's KKT conditions (implicit differentiation,
``planners.differentiable``). The scoring and the candidate choice are not learned here (they do
not depend on these weights). Printed: loss and ADE [m] to the demonstration on the training
and held-out scenes before and after, the weights before and after; a PNG of the learning
curve. About a minute on 2 CPU cores (most of it the simulation and the first plans).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import coplan
from coplan.api.differentiable import plan_differentiable
from coplan.candidates import LatticeConfig
from coplan.errors import CoplanError
from planners.refine.problem import CostWeight

from _common import ExampleParser, dataset_root, fragment_samples

REPO = Path(__file__).resolve().parents[1]


def demonstrations(root: Path, stride: int) -> dict[str, list]:
    """{fragment id: [scene, ...]} of the samples whose ego future is complete (every ``stride``-th)."""
    out: dict[str, list] = {}
    for split, sid, samples in fragment_samples(root):
        for sample in samples[::stride]:
            sc = sample.scene
            if sc.future is not None and sc.future_valid[sc.ego_index].all():
                out.setdefault(f"{split}/{sid}", []).append(sc)
    return out


class Demo:
    """One demonstration: the planner's differentiable refinement of its chosen candidate, and the expert."""

    def __init__(self, scene, config: coplan.PlanConfig):
        self.diff = plan_differentiable(scene, config=config)
        self.origin = torch.as_tensor(scene.ego_state[:2])  # positions relative to the ego: metres, not UTM
        self.expert = torch.as_tensor(scene.future[scene.ego_index]) - self.origin  # [F,2]
        self.candidate = torch.as_tensor(self.diff.result.candidates.states[self.diff.result.chosen_index, :, :2]) \
            - self.origin

    @property
    def usable(self) -> bool:
        return self.diff.problem is not None and self.diff.solver.fallback_reason is None

    def refined(self, weights: torch.Tensor) -> torch.Tensor:
        """[F,2] refined positions relative to the ego [m]."""
        xy = self.diff.refine(weights, self.diff.trajectories.detach(), self.diff.probabilities.detach())
        return xy - self.origin


def evaluate(demos: list[Demo], weights: torch.Tensor) -> tuple[float, float]:
    """(mean loss [m^2], mean ADE [m]) of the refined plans against the demonstrations."""
    with torch.no_grad():
        err = [d.refined(weights) - d.expert for d in demos]
    return (float(np.mean([float((e ** 2).sum(-1).mean()) for e in err])),
            float(np.mean([float(e.norm(dim=-1).mean()) for e in err])))


def main() -> None:
    parser = ExampleParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=5, help="simulation seed")
    parser.add_argument("--scenes", type=int, default=8, help="scenes (fragments) to simulate")
    parser.add_argument("--stride", type=int, default=4, help="take every stride-th sample of a fragment")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--lr", type=float, default=0.15, help="Adam step on the log-weights")
    parser.add_argument("--data", type=Path, default=None, help="read this simulated TFD dataset instead")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "examples" / "learn_cost_weights.png")
    args = parser.parse_args()
    torch.manual_seed(0)
    t_start = time.perf_counter()

    with tempfile.TemporaryDirectory() as tmp:
        by_fragment = demonstrations(dataset_root(args.data, tmp, args.scenes, args.seed), args.stride)
    fragments = sorted(by_fragment)
    n_train = max(1, int(round(0.7 * len(fragments))))
    if len(fragments) < 2:
        raise SystemExit("need at least two fragments with complete ego futures; simulate more --scenes")
    config = coplan.PlanConfig(lattice=LatticeConfig.compact())
    split = {"train": [], "held-out": []}
    skipped = 0
    for i, frag in enumerate(fragments):
        for scene in by_fragment[frag]:
            try:
                demo = Demo(scene, config)
            except CoplanError:  # e.g. no route from where the ego stands
                skipped += 1
                continue
            if demo.usable:
                split["train" if i < n_train else "held-out"].append(demo)
            else:
                skipped += 1
    print(f"{len(split['train'])} training and {len(split['held-out'])} held-out demonstrations from "
          f"{n_train} / {len(fragments) - n_train} fragments ({skipped} samples without a refined plan skipped); "
          f"{time.perf_counter() - t_start:.1f} s so far")
    if not split["train"] or not split["held-out"]:
        raise SystemExit("not enough usable demonstrations; simulate more --scenes")

    w0 = config.refine_config.weight_vector()
    log_w = torch.tensor(np.log(w0), dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.Adam([log_w], lr=args.lr)
    before = {k: evaluate(v, log_w.exp().detach()) for k, v in split.items()}
    candidate_ade = {k: float(np.mean([float((d.candidate - d.expert).norm(dim=-1).mean()) for d in v]))
                     for k, v in split.items()}
    curve = {"train": [before["train"][0]], "held-out": [before["held-out"][0]]}
    rng = np.random.default_rng(0)
    for epoch in range(args.epochs):
        epoch_loss = []
        for j in rng.permutation(len(split["train"])):
            demo = split["train"][j]
            loss = ((demo.refined(log_w.exp()) - demo.expert) ** 2).sum(-1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            epoch_loss.append(float(loss.detach()))
        curve["train"].append(evaluate(split["train"], log_w.exp().detach())[0])
        curve["held-out"].append(evaluate(split["held-out"], log_w.exp().detach())[0])
        print(f"epoch {epoch + 1:2d}: running train loss {np.mean(epoch_loss):7.3f} m^2, "
              f"train {curve['train'][-1]:7.3f} m^2, held-out {curve['held-out'][-1]:7.3f} m^2")
    after = {k: evaluate(v, log_w.exp().detach()) for k, v in split.items()}

    print("\n                 loss before   loss after    ADE before   ADE after   (ADE of the unrefined candidate)")
    for k in split:
        print(f"  {k:<10s} {before[k][0]:10.3f} m^2 {after[k][0]:10.3f} m^2 {before[k][1]:9.3f} m "
              f"{after[k][1]:9.3f} m    ({candidate_ade[k]:.3f} m)")
    print("\n  weight            before      after")
    for c in CostWeight:
        print(f"  {c.name:<15s} {w0[c]:9.4g} {float(log_w.detach().exp()[c]):10.4g}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, style in (("train", "-o"), ("held-out", "-s")):
        ax.plot(range(len(curve[k])), curve[k], style, label=f"{k} ({len(split[k])} scenes)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean squared distance to the demonstration [m$^2$]")
    ax.set_title("QP cost weights learned through the differentiable planner")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"\nlearning curve: {args.out}; total {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
