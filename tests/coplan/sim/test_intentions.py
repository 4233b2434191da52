"""coplan.data.intentions: infrastructure ids -> fused ids, and the vehicle-only view of a scene."""
import dataclasses

import numpy as np
import pytest

from coplan.errors import ShapeError
from coplan.data.intentions import attach_intentions, fused_rows_of_infra_ids, vehicle_only
from coplan.types import Provenance


@pytest.fixture(scope="module")
def scene():
    from coplan.resources import demo_scene

    return demo_scene(intentions=False)


def test_infra_ids_map_through_the_partner_of_each_fused_track(scene):
    ids = scene.infrastructure.ids
    rows = fused_rows_of_infra_ids(scene, ids)
    for r, (iid, a) in enumerate(zip(ids, rows)):
        if a >= 0:
            assert a != scene.ego_index
            # either the fused track is stitched with this infrastructure track, or it carries its id
            assert scene.infra_partner[a] == r or scene.fused.ids[a] == iid
    assert len(set(rows[rows >= 0].tolist())) == int((rows >= 0).sum())  # one fused row at most once
    assert (rows >= 0).sum() > 0


def test_attach_intentions_names_fused_tracks_and_keeps_the_points(scene):
    ids = scene.infrastructure.ids[:5]
    xy = np.arange(5 * 25 * 2, dtype=float).reshape(5, 25, 2)
    out = attach_intentions(scene, np.append(ids, "no-such-id"), np.concatenate([xy, xy[:1]]))
    pred = out.infra_prediction
    rows = fused_rows_of_infra_ids(scene, ids)
    keep = rows >= 0
    assert pred.trajectories.shape == (int(keep.sum()), 1, 25, 2)
    assert pred.agent_ids.tolist() == scene.fused.ids[rows[keep]].tolist()
    np.testing.assert_allclose(pred.trajectories[:, 0], xy[keep])
    assert pred.t0 == scene.timestamp and pred.dt == 0.2
    assert out.fused is scene.fused  # nothing else changes


def test_attach_intentions_rejects_bad_shapes_and_nan(scene):
    ids = scene.infrastructure.ids[:2]
    with pytest.raises(ShapeError):
        attach_intentions(scene, ids, np.zeros((3, 25, 2)))
    bad = np.zeros((2, 25, 2))
    bad[0, 3, 1] = np.nan
    with pytest.raises(ShapeError):
        attach_intentions(scene, ids, bad)
    assert attach_intentions(scene, np.array(["x"]), np.zeros((1, 25, 2))).infra_prediction is None


def test_the_bundled_intentions_all_find_their_fused_track():
    from coplan.resources import demo_manifest, demo_root
    from coplan.data.intentions import read_intentions
    from coplan.resources import demo_scene

    m = demo_manifest()
    ids, _ = read_intentions(demo_root(), m["split"], m["scene"])[m["frame"]]
    s = demo_scene()
    assert len(s.infra_prediction.agent_ids) == len(ids) > 0


def test_vehicle_only_keeps_what_the_vehicle_observed(scene):
    alone = vehicle_only(scene)
    seen = (scene.provenance == Provenance.VEHICLE) | (scene.provenance == Provenance.BOTH)
    kept = np.flatnonzero(seen.any(axis=1) | (np.arange(scene.fused.num_agents) == scene.ego_index))
    assert alone.fused.ids.tolist() == scene.fused.ids[kept].tolist()
    assert alone.infrastructure.num_agents == 0 and alone.infra_prediction is None
    assert np.all(alone.infra_partner == -1)
    assert set(np.unique(alone.provenance).tolist()) <= {Provenance.NONE, Provenance.VEHICLE}
    assert alone.fused.ids[alone.ego_index] == scene.fused.ids[scene.ego_index]
    # the steps the infrastructure filled are gone, the vehicle's are unchanged
    for new, old in enumerate(kept):
        if old == scene.ego_index:
            continue
        np.testing.assert_array_equal(alone.fused.valid[new], seen[old])
        np.testing.assert_array_equal(alone.fused.states[new][seen[old]], scene.fused.states[old][seen[old]])
    # targets the vehicle never saw are dropped, the others re-indexed
    assert set(alone.fused.ids[alone.target_indices].tolist()) <= set(scene.fused.ids[scene.target_indices].tolist())
    assert alone.future.shape[0] == alone.fused.num_agents


def test_vehicle_only_of_a_scene_with_intentions_drops_them(scene):
    with_pred = attach_intentions(scene, scene.infrastructure.ids[:3], np.zeros((3, 25, 2)) + scene.ego_state[:2])
    assert vehicle_only(with_pred).infra_prediction is None
    assert dataclasses.replace(with_pred, infra_prediction=None).validate()
