from __future__ import annotations

import pytest

from artpose.errors import MethodNotFoundError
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
    with pytest.raises(ConfigError, match="unknown 'bogus'"):
        get_method("unit-test-undeclared[bogus=1]")


def test_a_bogus_option_of_a_builtin_method_is_a_config_error():
    from artpose.errors import ConfigError

    with pytest.raises(ConfigError, match="method 'icp\\[bogus=1\\]'.*unknown 'bogus'"):
        get_method("icp[bogus=1]")
