"""Planning quality as the V2X link degrades: delay 0 .. 1 s, position noise 0 .. 0.5 m.

A small simulated dataset (``coplan.sim.dataset.simulate_dataset``, fixed seed, cached under
``out/examples/.data``) gives a few intersection scenes. For every link setting, what the
infrastructure shares goes through ``coplan.data.v2x.apply_link`` before fusion (its tracks
arrive ``delay`` seconds late, stamped as current, with ``noise`` metres of position noise)
and the infrastructure's intentions are the ones made ``delay`` seconds earlier, noised the
same way (``predictors.data.SampleSet(link=...)``). The ego plans at the same instant of each
scene (raw frame 45, 4.5 s into the fragment) and each plan is scored against what every
other road user really did next: the cooperative view of the fragment, the simulator's
ground truth of everyone either sensor saw (``coplan.api.report.truth_metrics``): closest approach,
collisions (oriented boxes), nuPlan time to collision, progress.

    python examples/v2x_delay_noise_study.py                  # shipped Co-MTP checkpoint
    python examples/v2x_delay_noise_study.py --predictor cv   # constant velocity
    python examples/v2x_delay_noise_study.py --scenes 6       # more scenes (slower; default 2)

Lattice: ``LatticeConfig.compact()`` (about 32 candidates), so that Co-MTP plans the 5 x 4
settings x scenes in time on a CPU.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import DEFAULT_OUT, Timer, example_parser, output, predictor_from, pyplot  # noqa: E402

DELAYS = (0.0, 0.25, 0.5, 0.75, 1.0)  # [s]
NOISES = (0.0, 0.1, 0.2, 0.5)  # [m]
FRAME = 45  # the planning instant [raw frame]; the stored intentions start at frame 30, so a 1 s delay works


def dataset(seed: int, scenes: int) -> Path:
    """A small simulated dataset, built once per (seed, scenes) under out/examples/.data."""
    from coplan.sim.dataset import SimDatasetConfig, simulate_dataset

    root = DEFAULT_OUT / ".data" / f"v2x-study-seed{seed}-{scenes}"
    if not (root / "simulation.json").is_file():
        simulate_dataset(root, scenes, seed=seed, config=SimDatasetConfig(scenes_per_run=max(scenes, 1),
                                                                          val_fraction=0.0))
    return root


def cooperative_truth(fragment, frame: int, steps: int = 25, stride: int = 2):
    """(ids [A], xy [A,steps,2], valid [A,steps], sizes [A,2]) of every true road user but the AV
    after raw ``frame``, from the fragment's cooperative view (the simulator's ground truth)."""
    from coplan.data.fusion import frame_index
    from coplan.types import Tag

    coop = fragment.cooperative
    t0 = float(fragment.vehicle["timestamp"].min())
    f = frame_index(coop["timestamp"].to_numpy(), t0, 0.1)
    ids_all = coop["id"].astype(str).to_numpy()
    av = set(ids_all[coop["tag"].to_numpy() == Tag.AV])
    ids = np.array(sorted(set(ids_all) - av))
    row = {i: k for k, i in enumerate(ids)}
    want = frame + stride * np.arange(1, steps + 1)
    xy = np.zeros((len(ids), steps, 2))
    valid = np.zeros((len(ids), steps), bool)
    sizes = np.zeros((len(ids), 2))
    step_of = {int(w): s for s, w in enumerate(want)}
    x, y = coop["x"].to_numpy(), coop["y"].to_numpy()
    length, width = coop["length"].to_numpy(), coop["width"].to_numpy()
    for n in range(len(coop)):
        k = row.get(ids_all[n])
        if k is None:
            continue
        sizes[k] = length[n], width[n]
        s = step_of.get(int(f[n]))
        if s is not None:
            xy[k, s] = x[n], y[n]
            valid[k, s] = True
    return ids, xy, valid, sizes


def main(argv=None) -> int:
    import coplan
    from coplan.api.report import truth_metrics
    from coplan.candidates import LatticeConfig
    from coplan.data import TFDDataset
    from coplan.data.v2x import V2XLinkConfig
    from coplan.viz import save_figure
    from predictors.data import SampleSet

    parser = example_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=2,
                        help="scenes (the first fragments of the dataset with a sample at the planning frame)")
    parser.add_argument("--seed", type=int, default=11, help="simulation and link seed")
    args = parser.parse_args(argv)
    clock = Timer()
    predictor, label = predictor_from(args)
    root = dataset(args.seed, max(args.scenes, 6))
    ds = TFDDataset(root)
    config = coplan.PlanConfig(lattice=LatticeConfig.compact())
    print(f"V2X delay / noise study: {args.scenes} simulated scenes of {root.name} at raw frame {FRAME}, "
          f"predictor {label}, {len(DELAYS)} delays x {len(NOISES)} noises")
    truth_cache: dict = {}
    names = ("min_distance_m", "collision", "min_ttc_s", "progress_m")
    table = {n: np.full((len(DELAYS), len(NOISES)), np.nan) for n in names}
    used = None
    for i, delay in enumerate(DELAYS):
        for j, noise in enumerate(NOISES):
            data = SampleSet(root, "train", link=V2XLinkConfig(delay=delay, position_noise=noise), seed=args.seed,
                             limit=args.scenes)
            picks = [k for k in range(len(data)) if data.key(k)[2] == FRAME][:args.scenes]
            keys = [data.key(k)[1] for k in picks]
            if used is None:
                used = keys
            rows = []
            for k in picks:
                sample = data[k]
                sid = data.key(k)[1]
                if sid not in truth_cache:
                    truth_cache[sid] = cooperative_truth(ds.load(sid, "train"), FRAME)
                ids, xy, valid, sizes = truth_cache[sid]
                scene = sample.scene
                result = coplan.plan(scene, predictor, config)
                rows.append(truth_metrics(result.trajectory, scene.fused.sizes[scene.ego_index, :2], xy, valid, sizes,
                                          scene.dt, others_ids=ids))
            table["min_distance_m"][i, j] = np.mean([r["min_distance_m"] for r in rows])
            table["collision"][i, j] = np.sum([r["collision"] for r in rows])
            table["min_ttc_s"][i, j] = np.mean([min(r["min_ttc_s"], 3.0) for r in rows])
            table["progress_m"][i, j] = np.mean([r["progress_m"] for r in rows])
            print(f"  delay {delay:4.2f} s, noise {noise:3.1f} m: scenes {keys}; min distance "
                  f"{table['min_distance_m'][i, j]:5.2f} m, collisions {int(table['collision'][i, j])}, "
                  f"min TTC (capped 3 s) {table['min_ttc_s'][i, j]:4.2f} s, progress {table['progress_m'][i, j]:5.1f} m",
                  flush=True)
    titles = {"min_distance_m": "mean closest true approach [m]", "collision": f"collisions (of {args.scenes} plans)",
              "min_ttc_s": "mean min TTC, capped at 3 s [s]", "progress_m": "mean plan progress [m]"}
    for n in names:
        print(f"\n{titles[n]}: rows delay [s], columns noise [m]")
        print("        " + " ".join(f"{x:>7.1f}" for x in NOISES))
        for i, d in enumerate(DELAYS):
            print(f"  {d:5.2f} " + " ".join(f"{v:7.2f}" for v in table[n][i]))
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(22, 5))
    for ax, n in zip(axes, names):
        im = ax.imshow(table[n], origin="lower", cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(NOISES)), [f"{x:g}" for x in NOISES])
        ax.set_yticks(range(len(DELAYS)), [f"{d:g}" for d in DELAYS])
        ax.set_xlabel("V2X position noise [m]")
        ax.set_ylabel("V2X delay [s]")
        ax.set_title(titles[n], fontsize=10)
        for (a, b), v in np.ndenumerate(table[n]):
            ax.text(b, a, f"{v:.2f}", ha="center", va="center", color="w", fontsize=8)
        fig.colorbar(im, ax=ax)
    fig.suptitle(f"Planning vs V2X link quality ({label}; {args.scenes} scenes {used}, frame {FRAME}, open loop)")
    fig.tight_layout()
    path = save_figure(fig, output(args, "v2x_delay_noise_study.png"))
    print(f"\nwrote {path} ({clock():.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
