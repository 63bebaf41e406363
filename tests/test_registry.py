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
