"""Plan once in a simulated intersection scene: the score table's top rows, the stage timings and a figure.

    python examples/plan_simulated_scene.py [--seed 3] [--scenes 4] [--agents 30] [--lattice compact]
                                            [--refine osqp] [--predictor cv] [--data DIR] [--out PNG]

1. Simulates a small V2X-Seq-TFD-style dataset with SUMO (``coplan.sim.dataset.simulate_dataset``,
   the ``signalised_4way`` preset; or reads ``--data DIR``) and builds its samples
   (``coplan.data.TFDDataset`` + ``build_samples``);
2. takes the sample whose number of other agents is nearest ``--agents``;
3. runs ``coplan.plan`` (candidates, one conditioned prediction for all of them, scoring,
   refinement) and prints the best rows of the score table (gates and weighted metrics per
   candidate), the solver's report and ``PlanResult.timings``;
4. draws the scene, the candidates coloured by score, the chosen one, the refined plan and
   the others' predictions under it (``coplan.viz.plot_scene``) into a PNG.

``--predictor comtp`` uses ``predictors.load_pretrained()`` when its checkpoint is installed, else
an untrained small Co-MTP (plumbing only; said so in the output). Data: simulated.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

import coplan
from coplan.candidates import LatticeConfig

from _common import ExampleParser, dataset_root, fragment_samples

REPO = Path(__file__).resolve().parents[1]
LATTICES = {"compact": LatticeConfig.compact, "standard": LatticeConfig.standard, "full": LatticeConfig}


def samples_of(root: Path) -> list:
    return [s for _, _, samples in fragment_samples(root) for s in samples]


def make_predictor(name: str):
    if name == "cv":
        from predictors.baselines import ConstantVelocity

        return ConstantVelocity(num_modes=6), "constant velocity, 6 modes"
    try:
        from predictors import load_pretrained

        return load_pretrained(), "Co-MTP small, shipped checkpoint"
    except Exception as exc:  # noqa: BLE001 -- no checkpoint installed: an untrained model still runs the pipeline
        from predictors.comtp import CoMTPConfig, CoMTPPredictor

        return CoMTPPredictor.from_config(CoMTPConfig.small()), \
            f"Co-MTP small with UNTRAINED weights ({type(exc).__name__}); plumbing only"


def main() -> None:
    parser = ExampleParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=3, help="simulation seed")
    parser.add_argument("--scenes", type=int, default=4, help="scenes to simulate")
    parser.add_argument("--agents", type=int, default=30, help="pick the sample nearest this many other agents")
    parser.add_argument("--lattice", choices=sorted(LATTICES), default="compact")
    parser.add_argument("--refine", choices=("osqp", "casadi", "none"), default="osqp")
    parser.add_argument("--predictor", choices=("cv", "comtp"), default="cv")
    parser.add_argument("--data", type=Path, default=None, help="read this simulated TFD dataset instead")
    parser.add_argument("--top", type=int, default=8, help="score-table rows to print")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "examples" / "plan_simulated_scene.png")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        samples = samples_of(dataset_root(args.data, tmp, args.scenes, args.seed))
    scene = min(samples, key=lambda s: (abs(s.scene.fused.num_agents - 1 - args.agents), s.scene.scene_id)).scene
    predictor, label = make_predictor(args.predictor)
    speed = float(np.hypot(*scene.ego_state[3:5]))
    print(f"scene {scene.scene_id}: {scene.fused.num_agents - 1} other agents, ego at {speed:.1f} m/s; "
          f"predictor: {label}")

    config = coplan.PlanConfig(lattice=LATTICES[args.lattice](), refine=args.refine)
    result = coplan.plan(scene, predictor, config)

    c = result.candidates.states.shape[0]
    order = np.argsort(-result.total, kind="stable")[:args.top]
    names = [n[:13] for n in result.metric_names]
    print(f"\n{c} candidates; the best {len(order)} by total score (gates multiply, the rest is a weighted average):")
    print(f"  {'cand':>4s} {'total':>6s} " + " ".join(f"{n:>13s}" for n in names) + f" {'v_end':>6s}")
    for i in order:
        mark = "*" if i == result.chosen_index else " "
        cols = " ".join(f"{v:13.3f}" for v in result.scores[i])
        v_end = result.candidates.states[i, -1, 3]
        note = "  emergency stop (chosen only when nothing else passes the gates)" if i == c - 1 else ""
        print(f" {mark}{i:>4d} {result.total[i]:6.3f} {cols} {v_end:6.1f}{note}")
    print("  (* = chosen; the lattice lists keep candidates, then stops, then the emergency stop)")
    s = result.solver
    print(f"\nrefinement: {s.solver}, status {s.status}, {s.iterations} iterations, "
          f"fallback: {s.fallback_reason or 'none'}")
    shift = np.linalg.norm(result.trajectory.xy - result.candidates.states[result.chosen_index, :, :2], axis=1)
    print(f"the refined plan moves the chosen candidate by {shift.max():.2f} m at most")
    print("timings [ms]: " + ", ".join(f"{k} {1e3 * v:.2f}" for k, v in result.timings.items()))

    from coplan.viz import plot_scene, save_figure

    fig, _ = plot_scene(scene, candidates=result.candidates.states, scores=result.total,
                        prediction=result.predictions, chosen=result.chosen_index, plan=result.trajectory.states,
                        title=f"{scene.scene_id}: {c} candidates, {args.refine} refinement ({label})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"figure: {save_figure(fig, args.out)}")


if __name__ == "__main__":
    main()
