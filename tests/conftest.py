"""Fixtures shared across the test packages."""
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "tfd_mini"


@pytest.fixture(scope="module")
def scene():
    """The scene of sample 10 of the fixture's train/10001 (a fresh one per test module, which may
    define its own ``scene``)."""
    from coplan.data import TFDDataset, build_samples, segment_map

    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    return build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).sample(10).scene


@pytest.fixture(scope="session")
def fixture_samples():
    """The 80 samples of the hand-made TFD fixture (4 fragments x 20), train then val; built once."""
    from coplan.data import TFDDataset, build_samples, segment_map

    ds = TFDDataset(FIXTURE)
    out = []
    for split in ("train", "val"):
        for sid in ds.scene_ids(split):
            fragment = ds.load(sid, split)
            out += build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).samples
    return out


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory):
    """A tiny simulated TFD dataset (4 scenes, seed 7, train and val, with intentions): (root, SimReport)."""
    pytest.importorskip("libsumo")
    from coplan.sim.dataset import SimDatasetConfig, simulate_dataset

    out = tmp_path_factory.mktemp("sim") / "ds"
    config = SimDatasetConfig(scenes_per_run=2, warmup=40.0, val_fraction=0.5)
    return out, simulate_dataset(out, 4, seed=7, config=config)
