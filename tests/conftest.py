"""Fixtures shared across the test packages."""
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "tfd_mini"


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
