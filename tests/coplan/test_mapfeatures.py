"""Maps at real size: batched segmenting, the prefiltered crop, the segmented-map cache.

Every test runs on small maps (the synthetic generator of bench/synthetic_map.py with a few
hundred lanes); bench/bench_map.py measures the real size. No timing is asserted.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from coplan.config import MapConfig
from coplan.data import mapcache, mapfeatures
from coplan.data.hdmap import HDMap, Lane, read_hdmap
from coplan.data.mapfeatures import crop_map, element_distances, segment_map
from coplan.geometry import polyline_heading, resample_at, resample_polygon, resample_polyline, split_polyline
from coplan.types import LaneRelation, LaneType, MapData, TurnDirection

REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "tests" / "fixtures" / "tfd_mini"
CENTER = np.array([417_800.0, 4_731_100.0])


def _synthetic_map_module():
    name = "coplan_bench_synthetic_map"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "bench" / "synthetic_map.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="module")
def synthetic_path(tmp_path_factory) -> Path:
    """A 500-lane synthetic map (9 junctions, 11 points per polyline) around CENTER."""
    out = tmp_path_factory.mktemp("map") / "yizhuang_hdmap4.json"
    return _synthetic_map_module().write_synthetic_map(out, lanes=500, crosswalks=10, junctions=9,
                                                      center=tuple(CENTER)).path


@pytest.fixture(scope="module")
def synthetic(synthetic_path) -> MapData:
    return segment_map(read_hdmap(synthetic_path))


# ------------------------------------------------------- reference: one lane at a time
def _offset(points, offset):
    heading = polyline_heading(points)
    return points + offset * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)


def _reference_segment_map(hdmap: HDMap, cfg: MapConfig = MapConfig()) -> MapData:
    """segment_map as it was before batching: one lane, one neighbour list, one polygon at a time."""
    w = cfg.segment_points
    lanes = list(hdmap.lanes.values())
    centres, lefts, rights, owner, piece = [], [], [], [], []
    for li, lane in enumerate(lanes):
        c, fr = split_polyline(lane.centerline, cfg.segment_length, w)
        grid = np.linspace(fr[:, :1], fr[:, 1:], w, axis=1)[..., 0]
        sides = []
        for b, sign in ((lane.left_boundary, 1.0), (lane.right_boundary, -1.0)):
            b = _offset(lane.centerline, sign * 1.75) if b.shape[0] < 2 else b
            sides.append(resample_at(b, grid))
        centres.append(c), lefts.append(sides[0]), rights.append(sides[1])
        owner.append(np.full(len(c), li)), piece.append(np.arange(len(c)))
    segments, owner, piece = np.concatenate(centres), np.concatenate(owner), np.concatenate(piece)
    counts = np.array([len(c) for c in centres])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    last = first + counts - 1
    index = {lane.id: i for i, lane in enumerate(lanes)}
    mids = segments[:, w // 2]
    inner = np.flatnonzero(piece[1:] > 0) + 1
    src, dst = [inner - 1, inner], [inner, inner - 1]
    rel = [np.full(len(inner), LaneRelation.SUCCESSOR), np.full(len(inner), LaneRelation.PREDECESSOR)]
    pairs = [(index[x.id], index[s]) for x in lanes for s in x.successors if s in index]
    pairs += [(index[p], index[x.id]) for x in lanes for p in x.predecessors if p in index]
    if pairs:
        arr = np.unique(np.asarray(pairs), axis=0)
        a, b = last[arr[:, 0]], first[arr[:, 1]]
        src += [a, b]
        dst += [b, a]
        rel += [np.full(len(a), LaneRelation.SUCCESSOR), np.full(len(a), LaneRelation.PREDECESSOR)]
    for attr, relation in (("l_neighbor_id", LaneRelation.LEFT), ("r_neighbor_id", LaneRelation.RIGHT)):
        for li, lane in enumerate(lanes):
            nid = getattr(lane, attr)
            if nid is None or nid not in index:
                continue
            mine = np.arange(first[li], last[li] + 1)
            theirs = np.arange(first[index[nid]], last[index[nid]] + 1)
            d = np.linalg.norm(mids[mine, None] - mids[None, theirs], axis=-1)
            src.append(mine), dst.append(theirs[d.argmin(axis=1)]), rel.append(np.full(len(mine), relation))
    polys, types, ids = [], [], []
    for kind, items, closed in ((0, hdmap.crosswalks, True), (1, hdmap.stop_lines, False),
                                (2, hdmap.junctions, True)):
        for pid, pts in items.items():
            polys.append(resample_polygon(pts, w) if closed else resample_polyline(pts, w))
            types.append(kind), ids.append(pid)
    attr = lambda name, dtype: np.array([getattr(lanes[i], name) for i in owner], dtype=dtype)  # noqa: E731
    return MapData(
        lane_segments=segments, lane_left=np.concatenate(lefts), lane_right=np.concatenate(rights),
        lane_ids=np.array([lanes[i].id for i in owner], dtype=str), lane_piece=piece.astype(np.int32),
        lane_type=attr("lane_type", np.int8), turn_direction=attr("turn_direction", np.int8),
        is_intersection=attr("is_intersection", bool), has_traffic_control=attr("has_traffic_control", bool),
        lane_edges=np.stack([np.concatenate(src), np.concatenate(dst)], axis=1).astype(np.int32),
        lane_edge_type=np.concatenate(rel).astype(np.int8),
        polygons=np.stack(polys) if polys else np.zeros((0, w, 2)), polygon_type=np.asarray(types, np.int8),
        polygon_ids=np.asarray(ids, dtype=str) if ids else np.zeros(0, dtype=str))


def _assert_same_map(a: MapData, b: MapData) -> None:
    for f in dataclasses.fields(MapData):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype and x.shape == y.shape, (f.name, x.dtype, y.dtype, x.shape, y.shape)
        np.testing.assert_array_equal(x, y, err_msg=f.name)


def _odd_map() -> HDMap:
    """Lanes of many vertex counts and lengths, some without boundaries, repeated points, a
    zero-length lane, tied neighbour distances; polygons closed and open, and stop lines."""
    rng = np.random.default_rng(7)
    lanes = {}
    base = CENTER + np.array([-50.0, 30.0])
    for i in range(40):
        n = int(rng.integers(2, 30))
        pts = base + np.cumsum(rng.normal(0.0, 4.0, (n, 2)), axis=0) + [0.0, 5.0 * i]
        if n > 4:
            pts[2] = pts[1]  # a repeated point
        left = pts + [0.0, 1.7] if i % 3 else np.zeros((0, 2))
        right = (pts[:: 2] - [0.0, 1.7]) if i % 4 else pts[:1].copy()  # other counts; 1 point: fallback
        lanes[f"l{i}"] = Lane(
            id=f"l{i}", has_traffic_control=bool(i % 2), lane_type=LaneType(i % 3),
            turn_direction=TurnDirection(i % 4), is_intersection=bool(i % 5 == 0),
            l_neighbor_id=f"l{(i + 1) % 40}" if i % 2 else "outside",
            r_neighbor_id=f"l{(i + 7) % 40}" if i % 3 else None,
            predecessors=(f"l{i - 1}",) if i else (), successors=(f"l{i + 1}", "gone") if i < 39 else (),
            centerline=pts, left_boundary=left, right_boundary=right)
    point = base + [300.0, 0.0]
    lanes["zero"] = Lane(id="zero", has_traffic_control=False, lane_type=LaneType.CITY_DRIVING,
                         turn_direction=TurnDirection.NONE, is_intersection=False, l_neighbor_id="twin",
                         r_neighbor_id=None, predecessors=(), successors=(), centerline=np.stack([point, point]))
    lanes["twin"] = dataclasses.replace(lanes["zero"], id="twin", l_neighbor_id="zero")
    # Two pieces (midpoints at +10 m and +30 m) equally far from a one-piece neighbour's midpoint
    # (+20 m, 3 m aside): the tie goes to the first piece.
    straight = point + [0.0, 50.0] + np.linspace(0.0, 40.0, 5)[:, None] * [1.0, 0.0]
    lanes["tie_two"] = dataclasses.replace(lanes["zero"], id="tie_two", l_neighbor_id=None, centerline=straight)
    lanes["tie_one"] = dataclasses.replace(lanes["zero"], id="tie_one", l_neighbor_id=None, r_neighbor_id="tie_two",
                                           centerline=straight[1:4] + [0.0, 3.0])
    square = base + np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    return HDMap(lanes=lanes, stop_lines={"s": square[:2], "s3": square[:3]},
                 crosswalks={"open": square, "closed": np.concatenate([square, square[:1]])},
                 junctions={"tri": square[:3], "many": base + rng.normal(0, 20, (37, 2))}).validate()


@pytest.mark.parametrize("cfg", [MapConfig(), MapConfig(segment_points=5, segment_length=3.0)])
def test_segment_map_is_bit_identical_to_one_lane_at_a_time(synthetic_path, cfg):
    for hdmap in (read_hdmap(synthetic_path), read_hdmap(MINI / "maps" / "yizhuang_hdmap1.json"), _odd_map()):
        _assert_same_map(segment_map(hdmap, cfg), _reference_segment_map(hdmap, cfg))


def test_neighbour_ties_go_to_the_first_piece():
    m = segment_map(_odd_map())
    one = np.flatnonzero(m.lane_ids == "tie_one")
    two = np.flatnonzero(m.lane_ids == "tie_two")
    assert len(one) == 1 and len(two) == 2
    right = m.lane_edges[(m.lane_edge_type == LaneRelation.RIGHT) & (m.lane_edges[:, 0] == one[0])]
    assert right.tolist() == [[one[0], two[0]]]


def test_segment_map_batches_cut_anywhere_give_the_same_map(monkeypatch):
    whole = segment_map(_odd_map())
    monkeypatch.setattr(mapfeatures, "_BATCH_ELEMENTS", 50)  # about one polyline per batch
    _assert_same_map(segment_map(_odd_map()), whole)


def test_segment_map_of_a_map_without_lanes():
    hdmap = HDMap(lanes={}, stop_lines={}, crosswalks={"c": CENTER + np.eye(3, 2)}, junctions={})
    m = segment_map(hdmap)
    assert m.num_lanes == 0 and m.num_polygons == 1


# ------------------------------------------------------------------ the prefiltered crop
def _check_prefilter(map_data: MapData, centers: np.ndarray, radius: float) -> None:
    exact = element_distances(map_data, centers)
    fast = element_distances(map_data, centers, max_distance=radius)
    for e, f in zip(exact, fast):
        assert f.shape == e.shape
        within = e <= radius
        np.testing.assert_array_equal(f[within], e[within])  # bit-identical inside the radius
        assert np.isinf(f[~within]).all()


@pytest.fixture(scope="module")
def synthetic_local(tmp_path_factory) -> MapData:
    """The same kind of map in local coordinates around (0, 0): there the subtractions are not
    exact (coordinates differ by orders of magnitude), so the origin of the distances matters."""
    out = tmp_path_factory.mktemp("map") / "local.json"
    path = _synthetic_map_module().write_synthetic_map(out, lanes=500, crosswalks=10, junctions=9, center=(0.0, 0.0),
                                                      seed=3).path
    return segment_map(read_hdmap(path))


@pytest.mark.parametrize("radius", [0.0, 2.0, 40.0, 250.0, 5000.0])
@pytest.mark.parametrize("where", ["utm", "local"])
def test_prefiltered_distances_equal_the_exact_ones(synthetic, synthetic_local, monkeypatch, radius, where):
    monkeypatch.setattr(mapfeatures, "_BRUTE_FORCE_ELEMENTS", 0)  # always go through the index
    map_data, center = (synthetic, CENTER) if where == "utm" else (synthetic_local, np.zeros(2))
    rng = np.random.default_rng(int(radius))
    centers = center + rng.uniform(-400.0, 400.0, (20, 2))
    centers[3] = map_data.lane_segments[17, 4]  # on a lane: distance 0
    _check_prefilter(map_data, centers, radius)
    lanes, _ = element_distances(map_data, centers, max_distance=radius)
    assert lanes[3, 17] == 0.0


def test_prefilter_keeps_large_polygons_and_ignores_nan_centres(synthetic, monkeypatch):
    monkeypatch.setattr(mapfeatures, "_BRUTE_FORCE_ELEMENTS", 0)
    monkeypatch.setattr(mapfeatures, "_LARGE_ELEMENT_RADIUS", 15.0)  # junctions (28 m) leave the tree
    big = dataclasses.replace(synthetic)  # a new object: its own index
    centers = np.array([CENTER, CENTER + [1000.0, 0.0], [np.nan, np.nan]])
    _check_prefilter(big, centers, 30.0)
    lanes, polys = element_distances(big, centers, max_distance=30.0)
    assert np.isinf(lanes[2]).all() and np.isinf(polys[2]).all()
    assert np.isfinite(polys[0]).any() and np.isinf(polys[1]).all()


def test_small_maps_and_empty_inputs_with_max_distance():
    hdmap = _odd_map()
    m = segment_map(hdmap)
    _check_prefilter(m, CENTER + np.random.default_rng(0).uniform(-80, 80, (5, 2)), 20.0)  # brute force
    lanes, polys = element_distances(MapData.empty(), CENTER, max_distance=10.0)
    assert lanes.shape == (1, 0) and polys.shape == (1, 0)
    lanes, polys = element_distances(m, np.zeros((0, 2)), max_distance=10.0)
    assert lanes.shape == (0, m.num_lanes)
    with pytest.raises(ValueError, match="max_distance"):
        element_distances(m, CENTER, max_distance=-1.0)


def test_index_is_kept_per_map_object_and_dropped_with_it(synthetic_path, monkeypatch):
    monkeypatch.setattr(mapfeatures, "_BRUTE_FORCE_ELEMENTS", 0)
    m = segment_map(read_hdmap(synthetic_path))
    element_distances(m, CENTER, max_distance=50.0)
    key = id(m)
    first = mapfeatures._INDEXES[key]
    element_distances(m, CENTER + 5.0, max_distance=50.0)
    assert mapfeatures._INDEXES[key] is first  # built once
    del m, first
    import gc

    gc.collect()
    assert key not in mapfeatures._INDEXES


def test_crop_map_keeps_what_the_exact_distances_keep(synthetic):
    center = CENTER + [30.0, -20.0]
    cropped = crop_map(synthetic, center, 60.0)
    lanes, polys = element_distances(synthetic, center)
    np.testing.assert_array_equal(cropped.lane_segments, synthetic.lane_segments[lanes[0] <= 60.0])
    np.testing.assert_array_equal(cropped.polygon_ids, synthetic.polygon_ids[polys[0] <= 60.0])
    assert 0 < cropped.num_lanes < synthetic.num_lanes


def test_build_samples_crops_a_large_map_as_the_exact_distances_do(tmp_path, monkeypatch):
    from coplan.config import SampleConfig
    from coplan.data.samples import build_samples
    from coplan.data.tfd import TFDDataset

    monkeypatch.setattr(mapfeatures, "_BRUTE_FORCE_ELEMENTS", 0)
    path = _synthetic_map_module().write_synthetic_map(tmp_path / "m.json", lanes=300, crosswalks=8, junctions=4,
                                                      center=(426_000.0, 4_736_000.0)).path
    map_data = segment_map(read_hdmap(path))
    config = SampleConfig(map=MapConfig(crop_radius=60.0))
    result = build_samples(TFDDataset(MINI).load("10001", "train"), map_data, config)
    assert result.samples
    for sample in result.samples:
        lanes, _ = element_distances(map_data, sample.scene.ego_state[:2])
        kept = np.flatnonzero(lanes[0] <= 60.0)
        np.testing.assert_array_equal(sample.scene.map.lane_segments, map_data.lane_segments[kept])


# ----------------------------------------------------------------------- the map cache
@pytest.fixture()
def fresh_memo():
    mapcache.clear_memo()
    yield
    mapcache.clear_memo()


def _count_builds(monkeypatch) -> list:
    calls = []
    real = mapcache._build

    def counting(path, config):
        calls.append(path)
        return real(path, config)

    monkeypatch.setattr(mapcache, "_build", counting)
    return calls


def test_memo_returns_the_same_object_and_builds_once(synthetic_path, fresh_memo, monkeypatch):
    builds = _count_builds(monkeypatch)
    a = mapcache.load_segmented_map(synthetic_path, MapConfig())
    b = mapcache.load_segmented_map(synthetic_path, MapConfig())
    assert a is b and len(builds) == 1
    _assert_same_map(a, segment_map(read_hdmap(synthetic_path)))
    other = mapcache.load_segmented_map(synthetic_path, MapConfig(segment_length=10.0))
    assert other is not a and other.num_lanes > a.num_lanes and len(builds) == 2


def test_files_with_the_same_bytes_share_one_map(synthetic_path, tmp_path, fresh_memo, monkeypatch):
    copy = tmp_path / "yizhuang_hdmap12.json"
    copy.write_bytes(synthetic_path.read_bytes())
    builds = _count_builds(monkeypatch)
    assert mapcache.load_segmented_map(synthetic_path, MapConfig()) is mapcache.load_segmented_map(copy, MapConfig())
    assert len(builds) == 1


def test_changed_file_is_rebuilt_in_process(tmp_path, fresh_memo):
    mod = _synthetic_map_module()
    path = mod.write_synthetic_map(tmp_path / "m.json", lanes=200, junctions=4, crosswalks=2).path
    a = mapcache.load_segmented_map(path, MapConfig())
    mod.write_synthetic_map(path, lanes=250, junctions=4, crosswalks=2)
    b = mapcache.load_segmented_map(path, MapConfig())
    assert b is not a and len(set(b.lane_ids)) == 250


def test_disk_entry_is_written_atomically_and_read_back(synthetic_path, tmp_path, fresh_memo, monkeypatch):
    cache = tmp_path / "maps"
    built = mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    entry = mapcache.entry_path(synthetic_path, MapConfig(), cache)
    assert entry.is_file() and entry.suffix == ".npz"
    assert [p.name for p in cache.iterdir()] == [entry.name]  # no temporary file left behind
    mapcache.clear_memo()
    builds = _count_builds(monkeypatch)
    loaded = mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    assert not builds and loaded is not built
    _assert_same_map(loaded, built)
    with np.load(entry, allow_pickle=False) as archive:  # plain arrays: no pickle needed
        assert str(archive["__key__"]) == mapcache.map_key(mapcache.file_digest(synthetic_path), MapConfig())


def test_stale_entry_is_rebuilt_with_a_warning(synthetic_path, tmp_path, fresh_memo, monkeypatch, caplog):
    cache = tmp_path / "maps"
    mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    mapcache.clear_memo()
    monkeypatch.setattr(mapcache, "code_version", lambda: "another-version")
    builds = _count_builds(monkeypatch)
    with caplog.at_level(logging.WARNING, logger="coplan.data.mapcache"):
        m = mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    assert len(builds) == 1 and m.num_lanes > 0
    assert "stale map cache entry" in caplog.text and synthetic_path.name in caplog.text
    mapcache.clear_memo()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="coplan.data.mapcache"):
        mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)  # rewritten: now current
    assert len(builds) == 1 and not caplog.text


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty"])
def test_partial_entry_is_rebuilt_with_a_warning(synthetic_path, tmp_path, fresh_memo, monkeypatch, caplog, damage):
    cache = tmp_path / "maps"
    good = mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    entry = mapcache.entry_path(synthetic_path, MapConfig(), cache)
    data = bytearray(entry.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[len(data) // 3] ^= 0xFF  # inside an array: the zip CRC no longer matches
    else:
        data = bytearray()
    entry.write_bytes(bytes(data))
    mapcache.clear_memo()
    builds = _count_builds(monkeypatch)
    with caplog.at_level(logging.WARNING, logger="coplan.data.mapcache"):
        m = mapcache.load_segmented_map(synthetic_path, MapConfig(), cache)
    assert len(builds) == 1 and "partial map cache entry" in caplog.text
    _assert_same_map(m, good)
    mapcache.clear_memo()
    _assert_same_map(mapcache.load_segmented_map(synthetic_path, MapConfig(), cache), good)  # whole again
    assert len(builds) == 1


def test_memo_keeps_only_the_most_recent_maps(tmp_path, fresh_memo, monkeypatch):
    mod = _synthetic_map_module()
    monkeypatch.setattr(mapcache, "MEMO_MAPS", 2)
    paths = [mod.write_synthetic_map(tmp_path / f"m{i}.json", lanes=120, junctions=2, crosswalks=1, seed=i).path
             for i in range(3)]
    first = mapcache.load_segmented_map(paths[0], MapConfig())
    mapcache.load_segmented_map(paths[1], MapConfig())
    mapcache.load_segmented_map(paths[2], MapConfig())
    assert len(mapcache._MEMO) == 2
    assert mapcache.load_segmented_map(paths[0], MapConfig()) is not first  # it was dropped, so rebuilt


def test_preprocess_workers_segment_each_map_once(tmp_path, fresh_memo, monkeypatch):
    from coplan.config import SampleConfig
    from coplan.data import cache

    builds = _count_builds(monkeypatch)
    cache._worker_init(str(MINI), SampleConfig())
    a = cache._segmented_map("yizhuang#1-1")
    assert cache._segmented_map("yizhuang#1-2") is a and len(builds) == 1  # one file, one map
    cache._worker_init(str(MINI), SampleConfig(), None, str(tmp_path))
    mapcache.clear_memo()
    cache._segmented_map("yizhuang#1-1")
    assert len(list((tmp_path / "maps").glob("map-*.npz"))) == 1
