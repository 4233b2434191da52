"""Training and batched evaluation of Co-MTP (plain torch; DistributedDataParallel under torchrun).

    from predictors.data import SampleSet
    from predictors.comtp import CoMTPConfig
    from predictors.comtp.training import TrainConfig, train, evaluate_model

    result = train(CoMTPConfig.small(), SampleSet(roots, "train"), SampleSet(roots, "val"),
                   TrainConfig(epochs=8), out_dir="runs/small")
    report = evaluate_model(result.model, SampleSet(heldout, "val"))   # {"devkit-windows": {...}, "comtp-paper": {...}}
    bench = evaluate_model(result.model, SampleSet(heldout, ("train", "val")), protocols=("v2x-seq",))

The CLI (``coplan train`` / ``coplan evaluate``) is a thin layer over these. Several
processes or GPUs: ``torchrun --nproc_per_node N -m coplan train ...``; each rank takes every
N-th batch of the same seeded order and gradients are averaged by DDP (gloo on CPU, nccl on
GPU); rank 0 validates, logs and writes the checkpoints.

Per step: a batch of ``batch_size`` samples becomes one ``GraphBatch`` with each sample's
training-time ego plan (the quintic fit of its ground-truth future) and its others' future,
which is the stored intentions (``scene.infra_prediction``) when the data has them, else the
ground truth + ``others_noise`` (targets' own futures are never inputs). With probability
``drop_plan`` / ``drop_others`` a sample is shown without its plan / others' future, so one
model also serves when those inputs are absent (unconditioned prediction, no V2X
intentions). AdamW (lr 2.5e-3, weight decay 1e-6), linear warm-up then cosine decay,
gradient clipping at 10 (paper / reference code). Everything random is seeded from
``TrainConfig.seed``: the sample order per epoch, the input dropout and noise per batch
(independent of the number of loader workers), and the weights.

Outputs in ``out_dir``: ``last.pt`` (weights + optimiser/scheduler/RNG state, written at the
end of each epoch and when ``max_minutes`` stops the run, so ``resume`` continues exactly),
``best.pt`` (lowest validation minFDE, devkit-windows protocol), ``metrics.jsonl`` (one line per
epoch: train loss, lr, samples/s, validation minADE/minFDE/MR).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.distributed as dist

from coplan.errors import ConfigError, ShapeError
from predictors.base import predicted_agents
from predictors.comtp.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from predictors.comtp.config import CoMTPConfig
from predictors.comtp.graph import FutureSource, OthersFuture, build_graph, build_targets, ground_truth_future
from predictors.comtp.loss import comtp_loss
from predictors.comtp.model import CoMTPModel
from predictors.comtp.predictor import output_to_global
from predictors.metrics import (NO_FUTURE, PredictionMetrics, V2XSeqSamples, check_protocol, score_v2x_seq_sample,
                                v2x_seq_report, v2x_seq_samples_of)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (units in the comments)."""

    epochs: int = 8
    batch_size: int = 16  # samples per step (per process)
    lr: float = 2.5e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 300  # linear warm-up from lr / 100
    final_lr_ratio: float = 0.02  # cosine decay to lr * this at the last step
    grad_clip: float = 10.0  # max gradient norm
    seed: int = 0
    others_noise: float = 0.2  # [m] noise of the ground-truth others' future (data without intentions)
    drop_plan: float = 0.2  # probability of a sample without its ego plan
    drop_others: float = 0.2  # probability of a sample without its others' future
    num_workers: int = 0  # DataLoader processes building graphs
    max_minutes: float | None = None  # stop (and save, resumable) after this much wall time
    max_steps: int | None = None  # stop (and save, resumable) after this many steps in this invocation
    val_samples: int | None = 1000  # validation samples per epoch (evenly spaced), None: all
    threads: int | None = 1  # torch intra-op threads of this process (None: leave torch's default); loader workers: 1

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ConfigError("lr and grad_clip must be > 0 and weight_decay >= 0")
        for name in ("drop_plan", "drop_others", "final_lr_ratio"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ConfigError(f"max_minutes must be > 0, got {self.max_minutes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"threads must be >= 1 or None (torch's default), got {self.threads}")


@dataclass
class TrainResult:
    model: CoMTPModel
    out_dir: Path
    history: list[dict] = field(default_factory=list)
    stopped_early: bool = False  # max_minutes / max_steps reached before the last epoch ended
    best_path: Path | None = None
    last_path: Path | None = None


# ------------------------------------------------------------------ batches
OTHERS_INPUTS = ("scene", "ground_truth", "intentions_only", "none")


def batch_inputs(samples: Sequence, config: CoMTPConfig, *, rng: np.random.Generator | None = None,
                 others_noise: float = 0.2, drop_plan: float = 0.0, drop_others: float = 0.0,
                 others: str = "scene", targets: str = "tagged", plans: bool = True):
    """Samples -> (GraphBatch, TargetBatch, target rows per scene).

    others:  "scene" (``scene.infra_prediction`` when present, else ground truth + ``others_noise``),
             "ground_truth" (+ noise), "intentions_only" (``scene.infra_prediction`` or nothing), "none",
             or a source ``Scene -> OthersFuture | None`` (e.g. ``InfraModelSource``: an
             infrastructure model's predictions, which keep the targets' own futures).
    targets: "tagged" (``scene.target_indices``: what training supervises), "target_agent"
             (the TARGET_AGENT only: the devkit-windows and v2x-seq protocols) or "all" (every predicted agent). The
             others' future of every target is withheld (``FutureSource.leaks_targets``).
    plans:   give each sample its ego plan (``Sample.ego_plan``).
    """
    if not callable(others) and others not in OTHERS_INPUTS:
        raise ConfigError(f"others must be one of {OTHERS_INPUTS} or a Scene -> OthersFuture source, got {others!r}")
    rng = rng if rng is not None else np.random.default_rng(0)
    scenes = [s.scene for s in samples]
    ego = []
    fut = []
    for s in samples:
        keep_plan = plans and s.ego_plan is not None and not (drop_plan and rng.random() < drop_plan)
        ego.append(s.ego_plan.states[None] if keep_plan else None)
        of = None
        if callable(others):
            of = None if drop_others and rng.random() < drop_others else others(s.scene)
        elif others != "none" and not (drop_others and rng.random() < drop_others):
            if others in ("scene", "intentions_only") and s.scene.infra_prediction is not None:
                of = OthersFuture(s.scene.infra_prediction, FutureSource.SIMULATOR)
            elif others in ("scene", "ground_truth"):
                of = ground_truth_future(s.scene, others_noise, rng)
        fut.append(of)
    if targets == "tagged":
        rows = None
    elif targets == "all":
        rows = [predicted_agents(sc) for sc in scenes]
    elif targets == "target_agent":
        rows = [sc.target_indices[:1] for sc in scenes]
    else:
        raise ConfigError(f"targets must be 'tagged', 'all' or 'target_agent', got {targets!r}")
    graph = build_graph(scenes, ego, config, fut, targets=rows)
    return graph, build_targets(scenes, graph)


class _Batches(torch.utils.data.Dataset):
    """Map-style dataset of whole batches: item (epoch, batch number, indices) -> (graph, targets)."""

    def __init__(self, data, config: CoMTPConfig, tc: TrainConfig):
        self.data, self.config, self.tc = data, config, tc

    def __len__(self):  # unused: the sampler decides
        return 0

    def __getitem__(self, item):
        epoch, number, indices = item
        rng = np.random.default_rng([self.tc.seed, epoch, number])
        return batch_inputs([self.data[i] for i in indices], self.config, rng=rng, others_noise=self.tc.others_noise,
                            drop_plan=self.tc.drop_plan, drop_others=self.tc.drop_others)


def _identity(x):
    return x


def _one_thread(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: one torch thread per loader worker (several spin-wait on a busy machine)."""
    torch.set_num_threads(1)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1,
                  skip: int = 0) -> list[tuple[int, int, list[int]]]:
    """This rank's batches of one epoch: (epoch, batch number, sample indices), same order on every rank."""
    order = np.random.default_rng([seed, epoch, 7]).permutation(n)
    count = n // batch_size  # the last partial batch is dropped (the order changes every epoch)
    count -= count % world  # every rank gets the same number of steps (DDP needs it)
    out = [(epoch, b, order[b * batch_size:(b + 1) * batch_size].tolist()) for b in range(count)]
    return out[rank::world][skip:]


def lr_factor(step: int, total: int, tc: TrainConfig) -> float:
    """Linear warm-up from 1/100 over ``warmup_steps``, then cosine to ``final_lr_ratio`` at ``total``."""
    if step < tc.warmup_steps:
        return 0.01 + 0.99 * step / max(1, tc.warmup_steps)
    span = max(1, total - tc.warmup_steps)
    frac = min(1.0, (step - tc.warmup_steps) / span)
    return tc.final_lr_ratio + (1.0 - tc.final_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac))


def _dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))
    return 0, 1, 0


# ------------------------------------------------------------------ training
def train(model_config: CoMTPConfig, train_data, val_data=None, tc: TrainConfig = TrainConfig(), *,
          out_dir: str | Path, resume: str | Path | None = None, progress: bool = True,
          meta: dict | None = None, device: str | torch.device | None = None) -> TrainResult:
    """Train a Co-MTP model (module docstring). ``resume``: a ``last.pt`` to continue from."""
    from tqdm import tqdm

    rank, world, local = _dist_info()
    if device is None:
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if tc.threads is not None:
        torch.set_num_threads(tc.threads)
    out = Path(out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    if len(train_data) < tc.batch_size * world:
        raise ConfigError(f"{len(train_data)} training samples cannot fill one batch of {tc.batch_size} x {world} "
                          f"process(es)")
    torch.manual_seed(tc.seed)
    model = CoMTPModel(model_config)
    optim = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    steps_per_epoch = len(epoch_batches(len(train_data), tc.batch_size, tc.seed, 0, rank, world))
    total_steps = steps_per_epoch * tc.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: lr_factor(s, total_steps, tc))
    start_epoch, skip, history, best = 0, 0, [], math.inf
    if resume is not None:
        blob = read_checkpoint(resume)
        if blob["config_object"] != model_config:
            raise CheckpointError(f"{resume}: field 'config' is another model config than the one asked to train")
        state = blob.get("training")
        if state is None:
            raise CheckpointError(f"{resume}: field 'training' is missing (a weights-only checkpoint cannot resume)")
        saved_tc = state.get("train_config", {})
        if saved_tc.get("epochs") != tc.epochs or saved_tc.get("batch_size") != tc.batch_size \
                or saved_tc.get("seed") != tc.seed:
            raise CheckpointError(f"{resume}: field 'training.train_config' has epochs/batch_size/seed "
                                  f"{[saved_tc.get(k) for k in ('epochs', 'batch_size', 'seed')]}, asked "
                                  f"{[tc.epochs, tc.batch_size, tc.seed]}: resume needs the same schedule")
        model.load_state_dict(blob["state_dict"])
        optim.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch, skip = int(state["epoch"]), int(state["batches_done"])
        history, best = list(state.get("history", [])), float(state.get("best", math.inf))
        log.info("resumed %s at epoch %d, batch %d", resume, start_epoch, skip)
    model.to(device)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if device.type == "cuda" else None,
                                                        find_unused_parameters=True)
    batches = _Batches(train_data, model_config, tc)
    meta = dict(meta or {}, train_config=dataclasses.asdict(tc), world_size=world)
    t_start = time.perf_counter()
    result = TrainResult(model=model, out_dir=out, history=history)
    step = int(sched.last_epoch)
    steps_here = 0

    def save(epoch: int, done: int, path: Path) -> Path:
        training = {"optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
                    "torch_rng": torch.get_rng_state(), "epoch": epoch, "batches_done": done,
                    "history": history, "best": best, "train_config": dataclasses.asdict(tc)}
        return save_checkpoint(path, model, meta=dict(meta, history=history), training=training)

    for epoch in range(start_epoch, tc.epochs):
        model.train()
        todo = epoch_batches(len(train_data), tc.batch_size, tc.seed, epoch, rank, world,
                             skip if epoch == start_epoch else 0)
        done0 = skip if epoch == start_epoch else 0
        loader = torch.utils.data.DataLoader(batches, batch_size=None, sampler=todo, num_workers=tc.num_workers,
                                             collate_fn=_identity, worker_init_fn=_one_thread)
        sums = np.zeros(4)  # loss, cls, reg, samples
        t_epoch = time.perf_counter()
        bar = tqdm(loader, total=len(todo), disable=not progress or rank != 0, desc=f"epoch {epoch + 1}/{tc.epochs}",
                   unit="batch")
        limit_hit = False
        for n, (graph, targets) in enumerate(bar, start=1):
            loss = comtp_loss(net(graph.to(device)), targets.to(device), model_config)
            optim.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            optim.step()
            sched.step()
            step += 1
            steps_here += 1
            sums += (float(loss.total.detach()), float(loss.cls.detach()), float(loss.reg.detach()), 1.0)
            if n % 10 == 0:
                bar.set_postfix(loss=f"{sums[0] / sums[3]:.3f}", lr=f"{sched.get_last_lr()[0]:.2e}")
            out_of_time = tc.max_minutes is not None and time.perf_counter() - t_start > 60.0 * tc.max_minutes
            if out_of_time or (tc.max_steps is not None and steps_here >= tc.max_steps):
                limit_hit = True
                break
        if limit_hit and n < len(todo):  # mid-epoch: save where we are, resumable
            result.stopped_early = True
            if rank == 0:
                result.last_path = save(epoch, done0 + n, out / "last.pt")
                log.warning("max_minutes/max_steps reached at epoch %d, batch %d: saved %s (resume to continue)",
                            epoch + 1, done0 + n, out / "last.pt")
            break
        seconds = time.perf_counter() - t_epoch
        mean = sums[:3] / max(sums[3], 1.0)
        row = {"epoch": epoch + 1, "step": step, "lr": float(sched.get_last_lr()[0]),
               "train_loss": float(mean[0]), "train_cls": float(mean[1]), "train_reg": float(mean[2]),
               "seconds": seconds, "samples_per_s": len(todo) * tc.batch_size * world / max(seconds, 1e-9)}
        if rank == 0 and val_data is not None and len(val_data):
            subset = spaced_subset(val_data, tc.val_samples)
            report = evaluate_model(model, subset, protocols=("devkit-windows",), progress=False,
                                    device=device)["devkit-windows"]
            row.update(val_minADE=float(report["minADE"]), val_minFDE=float(report["minFDE"]),
                       val_MR=float(report["MR"]), val_samples=len(subset), val_count=int(report["count"]))
        history.append(row)
        if rank == 0:
            print(json.dumps(row), flush=True)
            with open(out / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")
            score = row.get("val_minFDE", row["train_loss"])
            if score < best:
                best = score
                result.best_path = save(epoch + 1, 0, out / "best.pt")
            result.last_path = save(epoch + 1, 0, out / "last.pt")
        if world > 1:
            dist.barrier()
        if limit_hit:  # at an epoch's end: the epoch is complete and saved
            result.stopped_early = epoch + 1 < tc.epochs
            break
    model.eval()
    return result


class _Subset:
    def __init__(self, data, idx):
        self.data, self.idx = data, list(idx)

    def __len__(self):
        return len(self.idx)

    def __getitem__(self, i):
        return self.data[self.idx[i]]


def spaced_subset(data, n: int | None):
    """At most ``n`` evenly spaced items of ``data`` (all when n is None or larger)."""
    if n is None or n >= len(data):
        return data
    return _Subset(data, np.linspace(0, len(data) - 1, n).round().astype(int))


# ------------------------------------------------------------------ evaluation
def evaluate_model(model, samples, *, protocols: Sequence[str] = ("devkit-windows", "comtp-paper"),
                   batch_size: int = 32, others: str = "scene", plans: bool = False, refine: bool = True,
                   observed_only: bool = False, progress: bool = True, device: str | torch.device = "cpu",
                   rows_filter=None) -> dict:
    """minADE / minFDE / MR of ``model`` (a CoMTPModel or CoMTPPredictor) on ``samples``, batched.

    One forward pass per batch and protocol: devkit-windows and v2x-seq predict and score the
    TARGET_AGENT, comtp-paper every predicted agent (``predictors.metrics``). The scored agents'
    own futures are never inputs (the simulator's intentions are noised ground truth, so an
    agent's own intention would give its answer away): under comtp-paper, where every agent
    is scored, the others'-future input is therefore empty, under the others it holds everyone
    but the TARGET_AGENT.
    samples: the sliding-window samples (``SampleSet``, or anything with ``len`` and ``[i]``);
        v2x-seq takes the benchmark's one sample per scene from them (``SampleSet.v2x_seq_samples``,
        which must exist), or ``samples`` may be ``V2XSeqSamples`` when v2x-seq is the only protocol.
        The 25 predicted 5 Hz steps are interpolated to the benchmark's 50 raw frames.
    others: the others'-future input (``batch_inputs``): "scene" (stored intentions, else
        ground truth + 0.2 m), "intentions_only", "ground_truth", "none", or a source such as
        ``InfraModelSource`` (a model's predictions are no leak: they stay inputs for scored agents).
    plans:  condition on each sample's true ego plan (the quintic fit of its future).
    observed_only: score only agents the model's view observed (``GraphBatch.observed_agent``;
        matters for the vehicle-only / infrastructure-only variants).
    rows_filter: optional ``(sample) -> set of fused rows`` restricting the scored agents.
    Returns {protocol: PredictionMetrics.compute() + "samples"}; v2x-seq adds how many scenes
    were scored and why the others were not (``predictors.metrics.v2x_seq_report``).
    """
    from tqdm import tqdm

    for p in protocols:
        check_protocol(p)
    windows = [p for p in protocols if p != "v2x-seq"]
    if windows and isinstance(samples, V2XSeqSamples):
        raise ConfigError(f"{', '.join(windows)} score coplan's sliding windows (about 20 samples per scene); got "
                          "the V2X-Seq benchmark's one sample per scene: pass the SampleSet")
    bench = v2x_seq_samples_of(samples) if "v2x-seq" in protocols else None
    model = getattr(model, "model", model)
    model = getattr(model, "module", model)
    cfg = model.config
    was_training = model.training
    model.eval()
    metrics = {p: PredictionMetrics(p, future_steps=cfg.future_steps, dt=cfg.dt) for p in windows}
    rng = np.random.default_rng(12345)

    def predict(batch, targets):
        """(traj [N_t,K,F,2], prob [N_t,K], scene of each target [N_t], its fused row [N_t], observed [N_t])."""
        graph, _ = batch_inputs(batch, cfg, rng=rng, others=others, plans=plans, targets=targets)
        graph = graph.to(device)
        out = model.decode_conditioned(model.encode_shared(graph), graph.plan, refine)
        traj, prob = output_to_global(out, graph)
        return (traj[0], prob[0],  # one candidate (the true plan) or none
                graph.target_scene.cpu().numpy(), graph.row_agent[graph.target_agent].cpu().numpy(),
                graph.observed_agent[graph.target_agent].cpu().numpy())

    def picked(sample, rows, seen) -> np.ndarray:
        pick = np.ones(rows.shape, bool)
        if observed_only:
            pick &= seen
        if rows_filter is not None:
            pick &= np.isin(rows, list(rows_filter(sample)))
        return pick

    n = len(samples) if windows else 0
    report = {}
    with torch.inference_mode():
        for start in tqdm(range(0, n, batch_size), disable=not progress, desc="evaluate", unit="batch"):
            batch = [samples[i] for i in range(start, min(n, start + batch_size))]
            for p, metric in metrics.items():
                traj, prob, scene_of, row_of, seen = predict(batch, "all" if p == "comtp-paper" else "target_agent")
                for b, sample in enumerate(batch):
                    scene = sample.scene
                    mine = np.flatnonzero(scene_of == b)
                    pick = picked(sample, row_of[mine], seen[mine])
                    if not pick.any():
                        continue
                    r = row_of[mine[pick]]
                    metric.update(traj[mine[pick]], scene.future[r], prob[mine[pick]], scene.future_valid[r],
                                  scene.fused.types[r])
        if bench is not None:
            metric, missed = PredictionMetrics("v2x-seq"), []
            for start in tqdm(range(0, len(bench), batch_size), disable=not progress, desc="evaluate v2x-seq",
                              unit="batch"):
                batch = [bench[i] for i in range(start, min(len(bench), start + batch_size))]
                traj, prob, scene_of, row_of, seen = predict(batch, "target_agent")
                for b, item in enumerate(batch):
                    mine = np.flatnonzero((scene_of == b) & (row_of == item.target_row))
                    if not mine.size:
                        raise ShapeError(f"{item.source}: the model predicted no row for the TARGET_AGENT "
                                          f"(fused row {item.target_row})")
                    if not picked(item, row_of[mine], seen[mine])[0]:
                        missed.append((item.source, "left_out_by_observed_only_or_rows_filter"))
                    elif not score_v2x_seq_sample(metric, item, traj[mine[0]], prob[mine[0]], cfg.dt):
                        missed.append((item.source, NO_FUTURE))
            report["v2x-seq"] = dict(v2x_seq_report(metric.compute(), bench, missed), samples=len(bench))
    model.train(was_training)
    report.update({p: dict(m.compute(), samples=n) for p, m in metrics.items()})
    return {p: report[p] for p in protocols}


def format_report(report: dict, title: str = "") -> str:
    """Human-readable table of ``evaluate_model`` / ``evaluate_predictor`` output."""
    lines = [title] if title else []
    for protocol, r in report.items():
        lines.append(f"[{protocol}] samples {r.get('samples', '?')}, agents scored {r['count']}: "
                     f"minADE {r['minADE']:.3f} m, minFDE {r['minFDE']:.3f} m, MR {r['MR']:.3f}")
        if "scenes" in r:  # v2x-seq: one sample per scene, and why a scene was not scored
            missed = ", ".join(f"{why}: {k}" for why, k in sorted(r.get("not_scored", {}).items()))
            lines.append(f"    scenes {r['scenes']}: scored {r['scenes_scored']}, not scored "
                         f"{r['scenes'] - r['scenes_scored']}" + (f" ({missed})" if missed else ""))
        for name, t in sorted(r.get("by_type", {}).items()):
            lines.append(f"    {name:<12} n={t['count']:<6} minADE {t['minADE']:.3f}  minFDE {t['minFDE']:.3f}  "
                         f"MR {t['MR']:.3f}")
    return "\n".join(lines)


__all__ = ["TrainConfig", "TrainResult", "batch_inputs", "epoch_batches", "lr_factor", "train", "evaluate_model",
           "format_report", "spaced_subset"]
