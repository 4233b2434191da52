from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.viz import plot_scene, render_fragment, save_figure

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"


@pytest.fixture(scope="module")
def fragment_and_map():
    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    return fragment, segment_map(ds.hdmap(fragment.intersect_id))


def test_plot_scene_writes_png_with_candidates_and_predictions(fragment_and_map, tmp_path):
    from PIL import Image

    from coplan.types import Prediction
    fragment, map_data = fragment_and_map
    scene = build_samples(fragment, map_data).sample(0).scene
    cands = np.repeat(scene.ego_state[None, None, :2], 3, axis=0) + np.linspace(0, 20, 25)[None, :, None]
    others = scene.fused.num_agents - 1
    pred = Prediction(trajectories=np.zeros((3, others, 2, 25, 2)) + scene.fused.xy[:others, -1][None, :, None, None],
                      probabilities=np.full((3, others, 2), 0.5), agent_ids=scene.fused.ids[:others], dt=0.2)
    fig, _ = plot_scene(scene, candidates=cands, scores=np.array([0.1, 0.5, 0.9]), prediction=pred, chosen=2)
    out = save_figure(fig, tmp_path / "scene.png")
    with Image.open(out) as im:
        assert im.size[0] > 300 and im.size[1] > 300


def test_render_fragment_writes_one_gif_frame_per_stride(fragment_and_map, tmp_path):
    from PIL import Image
    fragment, map_data = fragment_and_map
    out = render_fragment(fragment, map_data, tmp_path / "frag.gif", stride=25)
    with Image.open(out) as im:
        assert im.n_frames == 4  # frames 0, 25, 50, 75
