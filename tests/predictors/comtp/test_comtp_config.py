"""Config presets, ablation variants, validation, serialisation."""
import dataclasses

import pytest

from coplan.config import TimeConfig
from coplan.errors import ConfigError
from predictors.comtp import VARIANTS, AgentView, CoMTPConfig, GraphConfig


def test_presets():
    small, paper = CoMTPConfig.small(), CoMTPConfig.paper()
    assert (paper.hidden, paper.num_layers, paper.num_heads, paper.refine_stages) == (256, 6, 8, 5)
    assert paper.refine_dilations == (1, 2, 5, 1)
    assert small.hidden == 64 and 2 <= small.num_layers <= 3 and small.num_heads == 4
    assert 1 <= small.refine_stages <= 2
    assert small.num_modes == paper.num_modes == 6
    assert small.history_steps == TimeConfig().history_steps and small.future_steps == TimeConfig().future_steps
    assert (small.cls_weight, small.reg_weight) == (0.1, 10.0)
    assert small.graph.max_in_edges == 16 and paper.graph.max_in_edges == 32
    assert small.plan_fusion == "decoder" and paper.plan_fusion == "graph"  # the paper's plan node in the graph
    assert small.plan_tokens == paper.plan_tokens == 25 and CoMTPConfig.small(plan_patch=5).plan_tokens == 5


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_variant_presets(name):
    cfg = CoMTPConfig.variant(name)
    view, infra, plan, future = VARIANTS[name]
    assert cfg.variant == name and cfg.agent_view is view
    assert (cfg.use_infra_nodes, cfg.use_ego_plan, cfg.use_others_future) == (infra, plan, future)
    assert cfg.hidden == CoMTPConfig.small().hidden
    assert CoMTPConfig.variant(name, base="paper").hidden == 256


def test_variant_rows_of_the_ablation():
    assert CoMTPConfig.variant("vehicle_only").agent_view is AgentView.VEHICLE
    assert CoMTPConfig.variant("infra_only").agent_view is AgentView.INFRASTRUCTURE
    co_http = CoMTPConfig.variant("co_http")
    assert not co_http.use_infra_nodes and co_http.use_ego_plan and co_http.use_others_future
    assert CoMTPConfig.variant("co_mtp") == CoMTPConfig.variant("full")
    assert CoMTPConfig().variant == "full" and CoMTPConfig.variant("stitch", hidden=32).hidden == 32


def test_bad_values_are_rejected():
    with pytest.raises(ConfigError, match="unknown Co-MTP variant 'nope'"):
        CoMTPConfig.variant("nope")
    with pytest.raises(ConfigError, match="divisible by num_heads"):
        CoMTPConfig(hidden=30, num_heads=4)
    with pytest.raises(ConfigError, match="max_in_edges"):
        GraphConfig(max_in_edges=0)
    with pytest.raises(ConfigError, match="future_mode"):
        GraphConfig(future_mode="median")
    with pytest.raises(ConfigError, match="wta_metric"):
        CoMTPConfig(wta_metric="best")
    with pytest.raises(ConfigError, match="plan_fusion must be one of"):
        CoMTPConfig(plan_fusion="both")
    for patch in (0, 4, 2.5, True):  # 25 future steps: a patch must divide them
        with pytest.raises(ConfigError, match="plan_patch must be an int >= 1 that divides future_steps=25"):
            CoMTPConfig.small(plan_patch=patch)


def test_round_trip_and_fingerprint():
    cfg = CoMTPConfig.variant("co_http", base="paper", dropout=0.0)
    again = CoMTPConfig.from_dict(cfg.to_dict())
    assert again == cfg and again.fingerprint() == cfg.fingerprint()
    assert dataclasses.replace(cfg, hidden=128).fingerprint() != cfg.fingerprint()
    with pytest.raises(ConfigError, match="unknown CoMTPConfig fields"):
        CoMTPConfig.from_dict({**cfg.to_dict(), "width": 3})


def test_fingerprint_of_configs_saved_before_plan_fusion_is_unchanged():
    """A config dict without ``plan_fusion`` (checkpoints saved before the field) keeps its hash, and
    the field then takes the value those models had ("graph")."""
    import hashlib
    import json

    legacy = {k: v for k, v in CoMTPConfig.small(plan_fusion="graph").to_dict().items()
              if k not in ("plan_fusion", "plan_patch")}
    old_hash = hashlib.sha256(json.dumps(legacy, sort_keys=True).encode()).hexdigest()[:16]
    cfg = CoMTPConfig.from_dict(legacy)
    assert cfg.plan_fusion == "graph" and cfg.fingerprint() == old_hash
    assert CoMTPConfig.small().fingerprint() != old_hash  # "decoder" is hashed
    # saved after plan_fusion, before plan_patch (the shipped small checkpoint): plan_patch = 1, hash kept
    before_patch = {k: v for k, v in CoMTPConfig.small().to_dict().items() if k != "plan_patch"}
    cfg = CoMTPConfig.from_dict(before_patch)
    assert cfg.plan_patch == 1
    assert cfg.fingerprint() == hashlib.sha256(json.dumps(before_patch, sort_keys=True).encode()).hexdigest()[:16]
    assert CoMTPConfig.small(plan_patch=5).fingerprint() != cfg.fingerprint()
