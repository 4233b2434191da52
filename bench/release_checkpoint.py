"""Turn a training run's checkpoint into the shipped one, with its evaluation report.

    python bench/release_checkpoint.py runs/small_full/last.pt --heldout D1 D2 D3 \
        [--out predictors/comtp/pretrained/comtp_small_sim.pt] [--threads 1]
    python bench/release_checkpoint.py runs/infra_only/last.pt --heldout D1 D2 D3 \
        --out predictors/comtp/pretrained/comtp_infra_only_sim.pt

Writes the weights and config without the optimiser state (so it stays small), plus ``meta``:
the training config and history, the training data roots with their simulation seeds
(``simulation.json``), and the held-out evaluation (protocols devkit-windows and comtp-paper,
Co-MTP and constant velocity; data: simulated, every split of the held-out roots).
Checkpoints released before the rename key the devkit-windows figures ``"devkit"``. The same report goes to a
JSON file next to the checkpoint.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from coplan.cli import add_threads_option, set_threads
from predictors.baselines import ConstantVelocity
from predictors.comtp.checkpoint import PRETRAINED, PRETRAINED_DIR, load_model, save_checkpoint
from predictors.comtp.training import evaluate_model, format_report
from predictors.data import SampleSet
from predictors.metrics import evaluate_predictor

PROTOCOLS = ("devkit-windows", "comtp-paper")


def _seeds(root: str) -> dict:
    meta = json.loads((Path(root) / "simulation.json").read_text())
    return {"seed": meta["seed"], "net": meta["net"], "scenes_requested": meta["scenes_requested"]}


def _inputs(cfg) -> str:
    """What the evaluated model reads besides the history and the map."""
    used = [text for on, text in ((cfg.use_ego_plan, "the ego plan (quintic fit of its true future)"),
                                  (cfg.use_others_future, "the stored intentions")) if on]
    return f"{cfg.agent_view.value} history" + (" + " + " and ".join(used) if used else " only")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--heldout", nargs="+", required=True)
    parser.add_argument("--out", default=str(PRETRAINED_DIR / PRETRAINED["small"]))
    add_threads_option(parser)
    args = parser.parse_args()
    print(set_threads(args.threads))
    model, blob = load_model(args.ckpt)
    meta = dict(blob["meta"])
    data = SampleSet(args.heldout, ("train", "val"))
    report = {"data": "simulated (SUMO via coplan.sim), held-out seeds, every split",
              "heldout": {r: _seeds(r) for r in args.heldout}, "samples": len(data),
              "comtp_inputs": _inputs(model.config),
              "comtp": evaluate_model(model, data, protocols=PROTOCOLS, plans=True, progress=False),
              "constant_velocity": {p: evaluate_predictor(ConstantVelocity(6), data, p) for p in PROTOCOLS}}
    print(format_report(report["comtp"], f"Co-MTP {model.config.variant} ({report['comtp_inputs']})"))
    print(format_report(report["constant_velocity"], "constant velocity"))
    meta["eval"] = report
    meta["data_seeds"] = {r: _seeds(r) for r in meta.get("data", [])}
    meta["source_checkpoint"] = str(args.ckpt)
    out = save_checkpoint(args.out, model, meta=meta)
    Path(out).with_suffix(".json").write_text(json.dumps(meta, indent=1, default=float))
    print(f"wrote {out} ({out.stat().st_size / 2 ** 20:.2f} MiB) and {Path(out).with_suffix('.json')}")


if __name__ == "__main__":
    main()
