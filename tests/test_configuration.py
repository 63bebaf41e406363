"""Methods as typed configurations: presets, overrides by dotted key, descriptions, the auto method."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from artpose.cli import app
from artpose.configuration import apply_overrides, describe, field_docs, leaves, parse_assignments, parse_value
from artpose.errors import ConfigError
from artpose.methods import AutoMethod, load_presets, method_config
from artpose.registry import get_method, list_methods


def test_every_preset_builds_a_configuration_of_registered_kinds():
    presets = load_presets()
    assert {"auto", "icp+gtsam", "reaper-fast", "dense+lsq", "keypoint"} <= set(presets)
    for name, preset in presets.items():
        config = preset.config
        assert dataclasses.is_dataclass(config), name
        assert [key for key, _, _ in leaves(config)], name
    assert presets["icp"].config is presets["icp+gtsam"].config  # an alias is the same value


def test_a_dotted_key_and_a_unique_bare_key_reach_the_same_field():
    config = method_config("reaper-fast")
    dotted = apply_overrides(config, {"registrar.polish": 5})
    bare = apply_overrides(config, {"polish": 5})
    assert dotted == bare and dotted.registrar.polish == 5 and config.registrar.polish == 3
    assert apply_overrides(config, {"children.max_outer": 2}).children.max_outer == 2


def test_unknown_ambiguous_managed_and_bad_values_are_refused_by_the_configuration():
    config = method_config("fpfh-ransac+icp")
    with pytest.raises(ConfigError, match=r"unknown 'bogus'; valid keys: registrar\.fpfh\.scale"):
        apply_overrides(config, {"bogus": 1})
    with pytest.raises(ConfigError, match="names 2: registrar.fpfh.max_iterations, registrar.icp.max_iterations"):
        apply_overrides(config, {"max_iterations": 3})
    with pytest.raises(ConfigError, match="'children.seed' is set by the method"):
        apply_overrides(config, {"children.seed": 3})
    with pytest.raises(ConfigError, match="voxel"):
        apply_overrides(config, {"registrar.fpfh.voxel": -1.0})
    with pytest.raises(ConfigError, match="polish: expected an integer >= 0"):
        apply_overrides(method_config("reaper-fast"), {"polish": "many"})


def test_the_method_seed_seeds_every_part():
    estimator = get_method("fpfh-ransac+icp", seed=7)
    assert estimator.seed == 7 and estimator.child_solver.seed == 7
    assert estimator.root_registrar.global_registrar.seed == 7
    auto = get_method("auto", seed=3)
    assert auto.refine.seed == auto.refine.child_solver.seed == 3 and auto.search.config.seed == 3


def test_command_line_values_parse_as_json_or_text():
    assert parse_value("3") == 3 and parse_value("2.5") == 2.5 and parse_value("true") is True
    assert parse_value("none") is None and parse_value("[16, 8]") == (16, 8) and parse_value("initial") == "initial"
    assert parse_assignments(["registrar.polish=5", "seed=2"]) == {"registrar.polish": 5, "seed": 2}
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_assignments(["polish"])


def test_describe_lists_every_key_with_its_meaning_and_its_default_where_changed():
    config = method_config("reaper-fast")
    text = describe(config)
    for key, _, _ in leaves(config):
        assert f"  {key} = " in text
    assert "registrar.polish = 3  (default 0)" in text
    assert "Gauss-Newton" in text  # the field's meaning
    gtsam_docs = field_docs(type(config.children))
    assert "flip_candidates" in gtsam_docs and "half round" in gtsam_docs["flip_candidates"]


def test_artpose_methods_name_prints_the_configuration_with_overrides_applied():
    result = CliRunner().invoke(app, ["methods", "icp+gtsam", "--set", "children.max_outer=3"])
    assert result.exit_code == 0, result.output
    assert "children.max_outer = 3  (default 8)" in result.output
    listing = CliRunner().invoke(app, ["methods"])
    assert all(spec.name in listing.output for spec in list_methods())


def test_auto_uses_the_refine_method_with_an_init_and_the_global_one_without(quirks_model):
    from artpose.observation import Observation

    method = get_method("auto")
    assert isinstance(method, AutoMethod) and not method.needs_init
    assert method.refine.name == "auto" and method.refine.needs_init and not method.search.needs_init
    calls = []

    class Recorder:
        def __init__(self, name):
            self.name = name

        def estimate(self, model, observation):
            from artpose.pipeline import Estimate

            calls.append(self.name)
            return Estimate(self.name, {}, {})

    auto = AutoMethod(Recorder("refine"), Recorder("search"))
    points = np.zeros((4, 3))
    auto.estimate(quirks_model, Observation(points, np.zeros(4, int), ["base"], np.eye(4)))
    auto.estimate(quirks_model, Observation(points, np.zeros(4, int), ["base"], None))
    assert calls == ["refine", "search"]


def test_experiments_that_never_became_defaults_are_not_method_settings():
    """ICP's and KISS-ICP's direction, ICP's restarts, the greedy agent's two-sided and exact scorers and
    the energy's visible-only term stay options of their classes, not keys of a method."""
    for method, key in (("icp+gtsam", "direction"), ("icp+gtsam", "restart_deg"), ("kiss-icp+gtsam", "direction"),
                        ("greedy+gtsam", "chamfer_mode"), ("greedy+gtsam", "distance"), ("icp+energy", "visible_only")):
        assert key not in {k.rsplit(".", 1)[-1] for k, _, _ in leaves(method_config(method))}
        with pytest.raises(ConfigError, match=f"unknown '{key}'"):
            get_method(method, **{key: None})
