"""SampleSet: cached samples of several roots, stored intentions attached, V2X perturbation."""
from pathlib import Path

import numpy as np
import pytest

from coplan.errors import ConfigError
from coplan.data.v2x import V2XLinkConfig
from predictors.data import SampleSet

FIXTURE = "tests/fixtures/tfd_mini"


def test_fixture_root_has_no_intentions_and_matches_the_sample_builder(fixture_samples, tmp_path):
    data = SampleSet(FIXTURE, ("train", "val"), cache_dir=tmp_path)
    assert len(data) == len(fixture_samples)
    assert not data.has_intentions
    for i in (0, len(data) - 1):
        a, b = data[i].scene, fixture_samples[i].scene
        assert a.scene_id == b.scene_id and a.infra_prediction is None
        np.testing.assert_array_equal(a.fused.states, b.fused.states)
    with pytest.raises(IndexError):
        data[len(data)]


def test_several_roots_and_splits_concatenate(sim_dataset, tmp_path):
    root, _ = sim_dataset
    train, val = SampleSet(root, "train"), SampleSet(root, "val")
    both = SampleSet([root, FIXTURE], ("train", "val"), cache_dir=tmp_path)  # one cache folder per root
    fixture = SampleSet(FIXTURE, ("train", "val"), cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2
    assert len(both) == len(train) + len(val) + len(fixture)
    assert both.key(0)[0] == str(root) and both.key(len(both) - 1)[0] == FIXTURE


def test_stored_intentions_are_attached_by_fused_id(sim_dataset):
    root, _ = sim_dataset
    data = SampleSet(root, "train")
    assert data.has_intentions
    with_pred = [data[i].scene for i in range(len(data)) if data[i].scene.infra_prediction is not None]
    assert with_pred, "no sample received intentions"
    for scene in with_pred[:5]:
        ids = set(scene.fused.ids)
        assert set(scene.infra_prediction.agent_ids) <= ids
        assert scene.fused.ids[scene.ego_index] not in set(scene.infra_prediction.agent_ids)
        assert scene.target_ids[0] not in set(scene.infra_prediction.agent_ids)  # never the TARGET_AGENT


def test_delay_uses_older_intentions_and_drops_the_first_frames(sim_dataset):
    root, _ = sim_dataset
    clean = SampleSet(root, "train")
    delayed = SampleSet(root, "train", link=V2XLinkConfig(delay=0.5))
    frames = {delayed.key(i)[2] for i in range(len(delayed))}
    assert min(frames) >= 35  # intentions are stored for frames 30..49; 0.5 s = 5 frames
    assert delayed.dropped > 0 and len(delayed) + delayed.dropped == len(clean)
    # The sample at frame f carries the intentions made at f - 5 (stale content, stamped now).
    from coplan.data.intentions import attach_intentions, read_intentions

    i = next(i for i in range(len(delayed)) if delayed[i].scene.infra_prediction is not None)
    _, sid, frame = delayed.key(i)
    scene = delayed[i].scene
    ids, xy = read_intentions(root, "train", sid)[frame - 5]
    expect = attach_intentions(scene, ids, xy)
    np.testing.assert_array_equal(scene.infra_prediction.trajectories, expect.infra_prediction.trajectories)
    assert scene.infra_prediction.t0 == scene.timestamp


def test_noise_perturbs_only_what_the_infrastructure_shares_and_is_seeded(sim_dataset):
    root, _ = sim_dataset
    clean = SampleSet(root, "train")
    a = SampleSet(root, "train", link=V2XLinkConfig(position_noise=0.2), seed=3)
    b = SampleSet(root, "train", link=V2XLinkConfig(position_noise=0.2), seed=3)
    c = SampleSet(root, "train", link=V2XLinkConfig(position_noise=0.2), seed=4)
    i = next(i for i in range(len(a)) if a[i].scene.infrastructure.num_agents and a[i].scene.infra_prediction)
    sa, sb, sc, s0 = a[i].scene, b[i].scene, c[i].scene, clean[i].scene
    np.testing.assert_array_equal(sa.infrastructure.states, sb.infrastructure.states)
    np.testing.assert_array_equal(sa.infra_prediction.trajectories, sb.infra_prediction.trajectories)
    assert not np.array_equal(sa.infrastructure.states, sc.infrastructure.states)
    np.testing.assert_array_equal(sa.vehicle.states, s0.vehicle.states)  # the vehicle's own view is untouched
    diff = sa.infra_prediction.trajectories - s0.infra_prediction.trajectories
    assert 0.1 < diff.std() < 0.3


def test_no_roots_is_an_error():
    with pytest.raises(ConfigError, match="at least one data root"):
        SampleSet([], "train")


def test_a_scene_that_does_not_read_is_left_out_and_recorded(tmp_path):
    import shutil

    real = Path(__file__).resolve().parents[1] / "fixtures" / "v2x_seq_example"
    root = tmp_path / "real"
    shutil.copytree(real, root)
    path = root / "cooperative-vehicle-infrastructure/vehicle-trajectories/train/data/10002.csv"
    path.write_text(path.read_text().replace(",PEDESTRIAN,", ",DRAGON,", 1))
    for link in (None, V2XLinkConfig(position_noise=0.1)):
        data = SampleSet(root, ("train", "val"), cache_dir=tmp_path / "cache", link=link)
        assert data.num_fragments == 1 and len(data) == 20
        assert [(b["scene"], b["field"]) for b in data.bad_scenes] == [("10002", "type")]
        assert "DRAGON" in data.bad_scenes[0]["message"]
