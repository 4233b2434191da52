"""The restructured attention and decoder compute what the model computed before (to 1e-5).

``tests/fixtures/comtp/reference_outputs.npz`` holds predictions of seeded untrained models (the
decoder and the graph plan fusion, refined and not) on a fixture scene and 6 candidates, written by
``tests/fixtures/make_comtp_reference.py`` with the code before the speed work.
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"


def _maker():
    spec = importlib.util.spec_from_file_location("make_comtp_reference", FIXTURES / "make_comtp_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def reference():
    maker = _maker()
    scene, plans = maker.reference_inputs()
    return maker, scene, plans, np.load(FIXTURES / "comtp" / "reference_outputs.npz")


@pytest.mark.parametrize("name", ["small_decoder", "small_decoder_unrefined", "small_graph"])
def test_predictions_equal_the_pre_restructuring_model(reference, name):
    maker, scene, plans, stored = reference
    torch.set_num_threads(1)
    predictor, refine = maker.reference_models()[name]
    predictor.refine = refine
    for label, p in (("unconditioned", None), ("conditioned", plans)):
        pred = predictor.predict(scene, p)
        np.testing.assert_allclose(pred.trajectories, stored[f"{name}/{label}/trajectories"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(pred.probabilities, stored[f"{name}/{label}/probabilities"], atol=1e-5, rtol=0)
