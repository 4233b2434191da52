"""coplan.sim.online: the planner's Scene built from the co-simulation's truth, as the data path builds it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from coplan.config import SampleConfig  # noqa: E402
from coplan.data import TFDDataset, build_samples  # noqa: E402
from coplan.data.tfd import Fragment, write_fragment  # noqa: E402
from coplan.data.v2x import V2XLinkConfig, apply_link  # noqa: E402
from coplan.errors import ConfigError, ShapeError  # noqa: E402
from coplan.sim.dataset import CITY, INFRA_CLOCK_OFFSET, INTERSECT_ID  # noqa: E402
from coplan.sim.dataset import traffic_light_table as _lights_table  # noqa: E402
from coplan.sim.networks import NETWORKS, build_network  # noqa: E402
from coplan.sim.online import OnlineConfig, OnlineContext, scene_from_truth  # noqa: E402
from coplan.sim.sensors import InfrastructureSensorConfig, infrastructure_view, vehicle_view  # noqa: E402
from coplan.sim.traffic import EgoSpec, record_traffic  # noqa: E402
from coplan.types import Provenance, Tag  # noqa: E402

ROUTE = ("W_approach", "W_in", "N_out")  # left turn through the signalised junction
HISTORY = 36  # frames: the 31-frame window plus a 0.5 s delay
PERFECT_INFRA = InfrastructureSensorConfig(position_noise=0.0, heading_noise=0.0, velocity_noise=0.0, size_noise=0.0,
                                           miss_probability=0.0, frame_drop_probability=0.0,
                                           track_break_probability=0.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(context, truth [80 frames], lights) of a recorded run whose ego is present from frame 0."""
    files = build_network(NETWORKS["signalised_4way"], tmp_path_factory.mktemp("nets"))
    record = record_traffic(files, 8.0, seed=11, warmup=25.0, ego=EgoSpec(route=ROUTE, depart=19.0))
    assert record.truth.present[record.truth.ego_index].all()
    return OnlineContext.from_network(files), record.truth, record.lights


def _history(truth, lights, end=HISTORY):
    return truth.window(end - HISTORY, end), lights.window(end - HISTORY, end)


def test_online_scene_matches_the_offline_data_path(run, tmp_path):
    """Same truth window, same draws: the scene equals the one read back from a written TFD fragment."""
    context, truth, lights = run
    history, hl = _history(truth, lights)
    link = V2XLinkConfig(delay=0.5)
    # the TFD files need a TARGET_AGENT: the road user nearest the ego now (both paths get the tag)
    d = np.linalg.norm(history.xy[:, -1] - history.xy[history.ego_index, -1], axis=1)
    d[~history.present[:, -1] | (np.arange(history.num_agents) == history.ego_index)] = np.inf
    tags = {str(history.ids[int(np.argmin(d))]): Tag.TARGET_AGENT}
    online = scene_from_truth(history, hl, context, link, np.random.default_rng(3), tags=tags)
    # the dataset's path, by hand: infrastructure on the whole history, link, cut; vehicle view on the window
    rng = np.random.default_rng(3)
    cfg = OnlineConfig()
    start = HISTORY - cfg.window_frames
    window = history.window(start, HISTORY)
    rdet = apply_link(infrastructure_view(history, cfg.infra_sensor, rng, context.buildings,
                                          position=context.infra_position), link, rng).window(history, start, HISTORY)
    vdet = vehicle_view(window, history.ego_id, cfg.vehicle_sensor, rng, context.buildings)
    fragment = Fragment(scene_id="000001", split="val", vehicle=vdet.to_table(window, tags, CITY, INTERSECT_ID),
                        infrastructure=rdet.to_table(window, None, CITY, INTERSECT_ID, t_offset=INFRA_CLOCK_OFFSET),
                        traffic_lights=_lights_table(hl, start, HISTORY, context.lane_end))
    write_fragment(fragment, tmp_path)
    read = TFDDataset(tmp_path).load("000001", "val")
    offline = build_samples(read, context.map, SampleConfig(time=cfg.time_config)).samples[0].scene
    for name in ("fused", "vehicle", "infrastructure"):
        a, b = getattr(online, name), getattr(offline, name)
        np.testing.assert_array_equal(a.ids, b.ids, err_msg=name)
        np.testing.assert_array_equal(a.valid, b.valid, err_msg=name)
        np.testing.assert_allclose(a.states, b.states, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(online.provenance, offline.provenance)
    np.testing.assert_array_equal(online.infra_partner, offline.infra_partner)
    np.testing.assert_array_equal(online.traffic_lights.colors, offline.traffic_lights.colors)
    assert online.map.num_lanes == offline.map.num_lanes and online.ego_index == offline.ego_index
    np.testing.assert_array_equal(online.target_indices, offline.target_indices)
    assert online.target_indices.size == 1
    # the shape of a planning scene: 16 steps at 0.2 s ending now, the ego's exact state, fused views
    assert online.fused.num_steps == 16 and online.dt == 0.2
    assert online.timestamp == pytest.approx(history.timestamps[-1])
    np.testing.assert_allclose(online.ego_state, history.states[history.ego_index, -1], atol=1e-9)
    assert online.fused.tags[online.ego_index] == Tag.AV and online.future is None
    assert (online.provenance == Provenance.INFRASTRUCTURE).any() and (online.provenance == Provenance.BOTH).any()
    assert online.v2x.delay == 0.5 and online.v2x.timestamp == pytest.approx(online.timestamp - 0.5)


@pytest.mark.parametrize("delay", [0.0, 0.5])
def test_online_infrastructure_rows_are_delayed_by_the_link(run, delay):
    """With a noise-free roadside sensor, the infrastructure rows at 'now' hold the truth of now - delay."""
    context, truth, lights = run
    history, hl = _history(truth, lights)
    cfg = OnlineConfig(infra_sensor=PERFECT_INFRA)
    scene = scene_from_truth(history, hl, context, V2XLinkConfig(delay=delay), np.random.default_rng(0), config=cfg)
    infra = scene.infrastructure
    now = infra.valid[:, -1]
    assert now.sum() >= 3
    lag = int(round(delay / history.dt))
    true_xy = history.xy[:, -1 - lag][history.present[:, -1 - lag]]  # every road user at the capture frame
    for xy in infra.states[now, -1, :2]:
        assert np.linalg.norm(true_xy - xy, axis=1).min() < 1e-6
    if delay > 0:  # ... and not the truth of now (the others move)
        moving = [np.linalg.norm(history.xy[:, -1][history.present[:, -1]] - xy, axis=1).min() > 0.1
                  for xy in infra.states[now, -1, :2]]
        assert any(moving)
    assert scene.v2x.delay == delay


def test_online_intentions_are_named_by_fused_ids_never_the_ego(run):
    context, truth, lights = run
    history, hl = _history(truth, lights)
    cfg = OnlineConfig(intentions=True, intention_noise=0.0, infra_sensor=PERFECT_INFRA)
    link = V2XLinkConfig(delay=0.5)
    scene = scene_from_truth(history, hl, context, link, np.random.default_rng(1), config=cfg, future_truth=truth)
    pred = scene.infra_prediction
    assert pred is not None and pred.trajectories.shape[1:] == (1, 25, 2)
    ids = pred.agent_ids.tolist()
    assert set(ids) <= set(scene.fused.ids.tolist()) and len(set(ids)) == len(ids)
    assert scene.fused.ids[scene.ego_index] not in ids
    assert pred.t0 == pytest.approx(scene.timestamp)  # stamped with the arrival time (stale content)
    # each intention is the true future of the road user its fused track follows. Where the fused
    # track's current row is the (noise-free) roadside row captured at now - 0.5 s, that road user is
    # the one exactly there at the capture frame, and the intention's first point (capture + 0.2 s)
    # is exactly where it was two frames later
    capture = HISTORY - 1 - 5
    checked = 0
    for k, fid in enumerate(ids):
        row = scene.fused.index_of(fid)
        assert np.linalg.norm(truth.xy[truth.ego_index, capture + 2] - pred.trajectories[k, 0, 0]) > 0.5
        if scene.provenance[row, -1] != Provenance.INFRASTRUCTURE:
            continue
        gap = np.linalg.norm(truth.xy[:, capture] - scene.fused.states[row, -1, :2], axis=1)
        gap[~truth.present[:, capture]] = np.inf
        who = int(np.argmin(gap))
        assert gap[who] < 1e-6
        np.testing.assert_allclose(pred.trajectories[k, 0, 0], truth.xy[who, capture + 2], atol=1e-6)
        checked += 1
    assert checked >= 3


def test_vehicle_only_scene_has_no_infrastructure(run):
    context, truth, lights = run
    history, hl = _history(truth, lights)
    scene = scene_from_truth(history, hl, context, V2XLinkConfig(delay=0.5), np.random.default_rng(0),
                             config=OnlineConfig(use_infrastructure=False))
    assert scene.infrastructure.num_agents == 0 and scene.infra_prediction is None
    assert set(np.unique(scene.provenance).tolist()) <= {Provenance.NONE, Provenance.VEHICLE}
    assert scene.v2x.delay == 0.0 and (scene.infra_partner == -1).all()


def test_online_scene_errors(run):
    context, truth, lights = run
    history, hl = _history(truth, lights)
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match="at least 31 frames"):
        scene_from_truth(history.window(0, 20), hl.window(0, 20), context, V2XLinkConfig(), rng)
    with pytest.raises(ConfigError, match="needs future_truth"):
        scene_from_truth(history, hl, context, V2XLinkConfig(), rng, config=OnlineConfig(intentions=True))
    with pytest.raises(ShapeError, match="lights"):
        scene_from_truth(history, lights.window(0, 30), context, V2XLinkConfig(), rng)
    with pytest.raises(ConfigError, match="whole number of frames"):
        scene_from_truth(history, hl, context, V2XLinkConfig(delay=0.25), rng)
    with pytest.raises(ShapeError, match="capture time"):
        scene_from_truth(history, hl, context, V2XLinkConfig(), rng, config=OnlineConfig(intentions=True),
                         future_truth=truth.window(60, 80))
    with pytest.raises(ConfigError, match="use_infrastructure"):
        OnlineConfig(use_infrastructure=False, intentions=True)
    assert dataclasses.replace(OnlineConfig()).history_frames(V2XLinkConfig(delay=0.5)) == HISTORY
