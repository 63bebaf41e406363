from __future__ import annotations

import re

import pytest

from artpose.errors import ConfigError, MethodNotFoundError
from artpose.registry import get_method, list_methods, method_spec, register_method


def test_register_and_get():
    register_method("unit-test-method", lambda scale=1: ("built", scale), "a test method")
    assert get_method("unit-test-method", scale=3) == ("built", 3)
    assert any(s.name == "unit-test-method" for s in list_methods())


def test_unknown_name_suggests_close_match():
    register_method("unit-test-method", lambda: None, "a test method")
    with pytest.raises(MethodNotFoundError, match="did you mean unit-test-method"):
        method_spec("unit-test-methd")


def test_an_unknown_variant_option_is_a_config_error_naming_the_valid_ones():
    from artpose.errors import ConfigError
    from artpose.registry import check_method

    register_method("unit-test-method", lambda scale=1, offset=0: ("built", scale, offset), "a test method")
    assert get_method("unit-test-method[scale=2]") == ("built", 2, 0)
    with pytest.raises(ConfigError, match=r"unknown 'bogus'; valid options: offset, scale"):
        get_method("unit-test-method[bogus=1]")
    with pytest.raises(ConfigError, match="unknown 'bogus'"):
        check_method("unit-test-method", bogus=1)  # checked without building
    # a factory passing **options on: what its callee refuses

    def undeclared(**options):
        return (lambda scale=1: scale)(**options)

    register_method("unit-test-undeclared", undeclared, "passes **options on")
    assert get_method("unit-test-undeclared[scale=4]") == 4
    with pytest.raises(ConfigError, match="its factory refused the options 'bogus'"):
        get_method("unit-test-undeclared[bogus=1]")


def test_a_bogus_option_of_a_builtin_method_is_a_config_error():
    from artpose.errors import ConfigError

    with pytest.raises(ConfigError, match="method 'icp\\[bogus=1\\]'.*unknown 'bogus'"):
        get_method("icp[bogus=1]")


def test_a_broken_plugin_is_skipped_with_a_warning_and_the_others_still_load(monkeypatch, caplog):
    """One plugin whose register() raises any error (a TypeError, not only an ImportError) must not take
    every method down."""
    import artpose.registry as registry

    class EntryPoint:
        def __init__(self, name, hook):
            self.name, self.value, self._hook = name, f"plugin_{name}:register", hook

        def load(self):
            return self._hook

    def broken():
        raise TypeError("register() missing 1 required positional argument")

    def good():
        registry.register_method("unit-test-plugin", lambda: "built", "from a plugin")

    monkeypatch.setattr(registry, "_PLUGINS_LOADED", False)
    monkeypatch.setattr(registry, "entry_points", lambda group: [EntryPoint("a_broken", broken), EntryPoint("b_good", good)])
    with caplog.at_level("WARNING", logger="artpose.registry"):
        names = [spec.name for spec in registry.list_methods()]
    assert "unit-test-plugin" in names
    assert any("plugin_a_broken:register not available: TypeError" in r.getMessage() for r in caplog.records)
    registry._METHODS.pop("unit-test-plugin", None)


@pytest.mark.parametrize("name", ["fast[k=3]", " spaced ", "a,b", "x;y", "", 3])
def test_a_name_that_could_never_be_selected_is_refused(name):
    with pytest.raises(ConfigError, match="register_method: expected a name of letters, digits"):
        register_method(name, lambda: None, "never selectable")
    with pytest.raises(ConfigError, match="expected a callable factory"):
        register_method("unit-test-not-callable", None, "not callable")


@pytest.mark.parametrize("variant,message", [
    ("icp+gtsam[max_iterations=abc]", "max_iterations: expected an integer >= 1 or none, got 'abc'"),
    ("icp+gtsam[max_iterations=2.5]", "max_iterations: expected an integer >= 1 or none, got 2.5"),
    ("icp+gtsam[root_points=abc]", "root_points: expected an integer >= 16, got 'abc'"),
    ("icp+gtsam[model_points=1]", "model_points: expected values >= 16, got 1"),
    ("icp+gtsam[model_points=0]", "model_points: expected values >= 16, got 0"),
    ("icp+gtsam[kernel_scale=abc]", "kernel_scale: expected a finite number, got 'abc'"),
    ("icp+gtsam[rescan=1]", "rescan: expected true or false, got 1"),
    ("icp+energy[scan_states=0]", "scan_states: expected values >= 2, got 0"),
    ("icp+energy[xatol=0]", "xatol: expected values > 0, got 0"),
])
def test_a_variant_option_of_the_wrong_kind_or_range_is_a_config_error_naming_it(variant, message):
    """Unchecked, they would be tracebacks deep in a solve (max_iterations=abc, model_points=1,
    scan_states=0), or run and give nonsense without a word (model_points=0)."""
    with pytest.raises(ConfigError, match=re.escape(message)):
        get_method(variant)
