"""Checks of option dataclasses (solver settings, training configs): every field of its default's kind,
numbers within their ranges; a ConfigError that names the field otherwise.

Options reach these classes from the command line (``--set num_points=abc``, ``icp+gtsam[model_points=0]``),
so a wrong kind must fail where it is given, not as a TypeError deep in a solve.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import fields
from typing import Any

from artpose.errors import ConfigError

__all__ = ["check_kinds", "check_number", "check_ranges", "kind_name", "same_kind"]


def kind_name(default: Any) -> str:
    """What a value of ``default``'s kind is, in words ("an integer", "a list of finite numbers", ...)."""
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a finite number"
    if isinstance(default, str):
        return "a string"
    plural = {"true or false": "booleans", "an integer": "integers", "a finite number": "finite numbers",
              "a string": "strings"}
    return f"a list of {plural.get(kind_name(default[0]), 'lists') if default else 'strings'}"


def same_kind(value: Any, default: Any) -> bool:
    """Whether ``value`` is of ``default``'s kind: a bool for a bool, an int (not a bool) for an int, a
    finite int or float for a float, a str for a str, a tuple of the first entry's kind for a tuple;
    anything for a default of another kind (None, objects)."""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, tuple):  # entries of the kind of the default's first entry (strings if it is empty)
        return isinstance(value, tuple) and all(same_kind(v, default[0] if default else "") for v in value)
    return True


def check_kinds(options: Any) -> None:
    """ConfigError for a field of the dataclass instance ``options`` whose value is not of its default's kind."""
    for f in fields(options):
        value = getattr(options, f.name)
        if not same_kind(value, f.default):
            raise ConfigError(f"{f.name}: expected {kind_name(f.default)}, got {value!r}")


def check_ranges(options: Any, ranges: Iterable[tuple[Iterable[str], float, str]]) -> None:
    """ConfigError unless every value of the named fields (every entry of a tuple, of a nested tuple)
    is above the bound: ``ranges`` holds (field names, bound, ">" or ">=")."""
    for names, low, op in ranges:
        for name in names:
            value = getattr(options, name)
            for v in value if isinstance(value, tuple) else (value,):
                for x in v if isinstance(v, tuple) else (v,):
                    if not (x > low if op == ">" else x >= low):
                        raise ConfigError(f"{name}: expected values {op} {low}, got {value!r}")


def check_number(name: str, value: Any, *, integer: bool = False, low: float | None = None, op: str = ">=",
                 allow_none: bool = False) -> None:
    """ConfigError unless ``value`` is a finite number (an int, not a bool, when ``integer``) above the bound
    ``low`` (``op`` ">" or ">="), or None when ``allow_none``: the check of a plain keyword option."""
    if value is None and allow_none:
        return
    kinds = (int,) if integer else (int, float)
    ok = isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if op == ">" else value >= low
    if not ok:
        what = "an integer" if integer else "a finite number"
        bound = f" {op} {low}" if low is not None else ""
        raise ConfigError(f"{name}: expected {what}{bound}{' or none' if allow_none else ''}, got {value!r}")
