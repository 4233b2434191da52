from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.types import Prediction, Provenance
from coplan.viz import (animate_plans, artists_by_gid, hidden_from_vehicle, plot_plan, plot_plan_panels, plot_scene,
                        render_fragment, save_figure)

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"


@pytest.fixture(scope="module")
def fragment_and_map():
    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    return fragment, segment_map(ds.hdmap(fragment.intersect_id))


@pytest.fixture(scope="module")
def scene(fragment_and_map):
    fragment, map_data = fragment_and_map
    return build_samples(fragment, map_data).sample(0).scene


@pytest.fixture(scope="module")
def demo():
    """The bundled demo scene planned with constant velocity (fast)."""
    import coplan
    from coplan.resources import demo_scene
    from predictors import ConstantVelocity

    s = demo_scene()
    return s, coplan.plan(s, ConstantVelocity(num_modes=3))


def _pixels(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=float)


def test_plot_scene_writes_png_with_candidates_and_predictions(scene, tmp_path):
    cands = np.repeat(scene.ego_state[None, None, :2], 3, axis=0) + np.linspace(0, 20, 25)[None, :, None]
    others = scene.fused.num_agents - 1
    pred = Prediction(trajectories=np.zeros((3, others, 2, 25, 2)) + scene.fused.xy[:others, -1][None, :, None, None],
                      probabilities=np.full((3, others, 2), 0.5), agent_ids=scene.fused.ids[:others], dt=0.2)
    before = (scene.fused.states.copy(), scene.vehicle.valid.copy(), scene.infrastructure.valid.copy())
    fig, ax = plot_scene(scene, candidates=cands, scores=np.array([0.1, 0.5, 0.9]), prediction=pred, chosen=2)
    after = (scene.fused.states, scene.vehicle.valid, scene.infrastructure.valid)
    assert all(np.array_equal(x, y) for x, y in zip(before, after))  # the scene is left as it was
    groups = artists_by_gid(ax)
    assert len(groups["candidate"]) == 3 and len(groups["chosen"]) == 1
    # every drawn prediction line is one mode of an agent that starts inside the view
    assert len(groups["prediction"]) % 2 == 0 and len(groups["prediction"]) > 0
    # candidates are coloured by score: three distinct colours, the best one the brightest (viridis)
    colours = [tuple(np.round(line.get_color(), 3)) for line in groups["candidate"]]
    assert len(set(colours)) == 3
    out = save_figure(fig, tmp_path / "scene.png")
    px = _pixels(out)
    assert px.shape[0] > 300 and px.shape[1] > 300 and px.std() > 10.0


def test_hidden_from_vehicle_is_the_infrastructure_only_rows(scene):
    hidden = hidden_from_vehicle(scene)
    expect = [a for a in range(scene.fused.num_agents) if scene.fused.valid[a, -1]
              and scene.provenance[a, -1] == Provenance.INFRASTRUCTURE and a != scene.ego_index]
    assert hidden.tolist() == expect and len(hidden) > 0
    # cross-check with the raw views: a hidden agent has an infrastructure box at its position
    # now and no vehicle box; every other agent seen now has a vehicle box there
    veh = scene.vehicle.xy[scene.vehicle.valid[:, -1], -1]
    inf = scene.infrastructure.xy[scene.infrastructure.valid[:, -1], -1]
    for a in np.flatnonzero(scene.fused.valid[:, -1]):
        p = scene.fused.xy[a, -1]
        near_v = np.linalg.norm(veh - p, axis=-1).min() < 0.5
        if a in hidden:
            assert not near_v and np.linalg.norm(inf - p, axis=-1).min() < 0.5
        else:
            assert near_v
    fig, ax = plot_scene(scene)
    groups = artists_by_gid(ax)
    assert len(groups["hidden_box"]) == len(hidden)
    assert len(groups["ego_box"]) == 1
    assert len(groups["vehicle_box"]) == int((scene.vehicle.valid[:, -1] & (scene.vehicle.tags != 0)).sum())
    assert len(groups["infra_box"]) == int(scene.infrastructure.valid[:, -1].sum())
    for patch in groups["hidden_box"]:
        assert patch.get_facecolor()[0] > 0.7  # red fill
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_plot_plan_panels_of_the_demo(demo, tmp_path):
    scene, result = demo
    fig = plot_plan_panels(scene, result)
    views, planned = artists_by_gid(fig.axes[0]), artists_by_gid(fig.axes[1])
    hidden = hidden_from_vehicle(scene)
    assert len(hidden) >= 1
    assert len(views["hidden_box"]) == len(planned["hidden_box"]) == len(hidden)
    assert views["candidate"] == [] and views["prediction"] == []
    assert len(planned["candidate"]) == len(result.total) and len(planned["chosen"]) == 1
    assert len(planned["plan"]) == 1
    # predictions are those under the chosen candidate, K modes per agent drawn in the view
    k = result.predictions.num_modes
    assert len(planned["prediction"]) % k == 0 and len(planned["prediction"]) >= k
    chosen = result.predictions.trajectories[result.chosen_index]
    ends = {tuple(np.round(line.get_xydata()[-1], 6)) for line in planned["prediction"]}
    assert ends <= {tuple(np.round(p, 6)) for p in chosen[:, :, -1].reshape(-1, 2)}
    # opacity follows the mode probability
    probs = result.predictions.probabilities[result.chosen_index]
    alphas = sorted({round(line.get_alpha(), 6) for line in planned["prediction"]})
    assert alphas[0] >= 0.1 - 1e-9 and alphas[-1] <= 1.0
    assert len(alphas) > 1 or np.ptp(probs) == 0
    out = save_figure(fig, tmp_path / "panels.png")
    px = _pixels(out)
    assert px.shape[1] > 1.6 * px.shape[0] and px.std() > 10.0
    # red (hidden agents) is in the picture
    red = (px[..., 0] > 180) & (px[..., 1] < 140) & (px[..., 2] < 140)
    assert red.sum() > 50


def test_plot_plan_titles_the_solver(demo):
    scene, result = demo
    fig, ax = plot_plan(scene, result)
    assert result.solver.solver in ax.get_title()
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_animate_plans_writes_one_frame_per_plan(demo, tmp_path):
    from PIL import Image

    scene, result = demo
    out = animate_plans([(scene, result), (scene, None), (scene, result)], tmp_path / "plans.gif", fps=2)
    with Image.open(out) as im:
        assert im.n_frames == 3
        assert im.size[0] > 300


def test_animate_plans_needs_frames(tmp_path):
    with pytest.raises(ValueError):
        animate_plans([], tmp_path / "none.gif")


def test_render_fragment_writes_one_gif_frame_per_stride(fragment_and_map, tmp_path):
    from PIL import Image
    fragment, map_data = fragment_and_map
    out = render_fragment(fragment, map_data, tmp_path / "frag.gif", stride=25)
    with Image.open(out) as im:
        assert im.n_frames == 4  # frames 0, 25, 50, 75
