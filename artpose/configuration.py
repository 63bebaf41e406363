"""Typed configurations: nested dataclasses, dotted-key overrides, and a printable description.

A method's configuration is a tree of frozen dataclasses (an estimator holding a registrar and a
child solver, each a dataclass of plain values). Every node validates itself in ``__post_init__``.
:func:`apply_overrides` changes leaves by dotted key (``registrar.polish``); a bare key
(``polish``) names the one leaf of the tree with that name. ``name`` and ``seed`` of nested nodes
belong to the method (its name, its one seed at the top) and are neither listed nor overridable.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import re
import textwrap
from collections.abc import Iterator, Mapping
from functools import lru_cache
from typing import Any

from artpose.errors import ConfigError

__all__ = ["leaves", "as_field_value", "apply_overrides", "parse_value", "parse_assignments", "describe", "field_docs"]

MANAGED = ("name", "seed")
"""fields of nested nodes set by the method itself, not by overrides"""
# a field with ``metadata={"config": False}`` is left out of the configuration: a knob of the class
# for code that builds it itself, not a method setting


def _is_node(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _fields(node: Any, top: bool) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(node)
            if f.init and f.metadata.get("config", True) and (top or f.name not in MANAGED)]


def leaves(config: Any, prefix: str = "", top: bool = True) -> Iterator[tuple[str, Any, Any]]:
    """(dotted key, value, the field's owning node) of every leaf of ``config``, depth first."""
    for f in _fields(config, top):
        value = getattr(config, f.name)
        key = f"{prefix}{f.name}"
        if _is_node(value):
            yield from leaves(value, f"{key}.", top=False)
        else:
            yield key, value, config


def _resolve(config: Any, key: str, keys: list[str]) -> str:
    if key in keys:
        return key
    if "." not in key:
        matches = [k for k in keys if k.rsplit(".", 1)[-1] == key]
        if len(matches) == 1:
            return matches[0]
        if matches:
            raise ConfigError(f"{key!r}: expected a key naming one field, it names {len(matches)}: "
                              f"{', '.join(matches)}")
    if key.rsplit(".", 1)[-1] in MANAGED:
        raise ConfigError(f"{key!r} is set by the method itself (its name; its one seed at the top); "
                          "expected it left out")
    raise ConfigError(f"unknown {key!r}; valid keys: {', '.join(keys)}")


def _replace(node: Any, path: list[str], value: Any) -> Any:
    head, rest = path[0], path[1:]
    new = _replace(getattr(node, head), rest, value) if rest else as_field_value(value)
    return dataclasses.replace(node, **{head: new})


def as_field_value(value: Any) -> Any:
    """Lists (JSON, TOML) become tuples, the configurations' sequence type."""
    if isinstance(value, list):
        return tuple(as_field_value(v) for v in value)
    return value


def apply_overrides(config: Any, overrides: Mapping[str, Any]) -> Any:
    """A copy of ``config`` with the leaves named by ``overrides``' keys (dotted, or bare when only
    one leaf has that name) set to their values; every changed node validates itself again.
    ConfigError for an unknown or ambiguous key (naming the valid ones) or a bad value."""
    keys = [k for k, _, _ in leaves(config)]
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise ConfigError(f"override {key!r}: expected a key string")
        full = _resolve(config, key.strip(), keys)
        try:
            config = _replace(config, full.split("."), value)
        except TypeError as exc:  # a value the node's checks could not even compare
            raise ConfigError(f"{full}: expected a value of the field's kind, got {value!r} ({exc})") from None
    return config


def parse_value(text: str) -> Any:
    """A command-line value: JSON (numbers, true/false, null, lists), ``none``, else the text itself."""
    text = text.strip()
    if text.lower() in ("none", "null"):
        return None
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return as_field_value(json.loads(text))
    except ValueError:
        return text


def parse_assignments(items: list[str] | tuple[str, ...], where: str = "--set") -> dict[str, Any]:
    """``["key=value", ...]`` -> ``{key: parse_value(value)}``; ConfigError for an item without ``=``."""
    out: dict[str, Any] = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"{where} {item!r}: expected KEY=VALUE, e.g. registrar.polish=3")
        out[key.strip()] = parse_value(text)
    return out


# ---------------------------------------------------------------- field documentation
@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The meaning of each field of the dataclass ``cls``: its attribute docstring (a string right
    under the field), else the ``name: text`` entry of the class docstring."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(_class_docstring_entries(klass))
            docs.update(_attribute_docstrings(klass))
    return docs


def _attribute_docstrings(cls: type) -> dict[str, str]:
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    out = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            out[node.target.id] = " ".join(after.value.value.split())
    return out


_SEPARATOR = r"\s*/\s*|\s*,\s*|\s+and\s+"
_ENTRY = re.compile(rf"(?:^|(?<=[;.\n]))\s*((?:\w+(?:{_SEPARATOR}))*\w+):\s")


def _class_docstring_entries(cls: type) -> dict[str, str]:
    """``name: text`` entries of a docstring (``a / b: text`` and ``a, b: text`` name several)."""
    doc = inspect.getdoc(cls) or ""
    names = {f.name for f in dataclasses.fields(cls)}
    found = [(m, re.split(_SEPARATOR, m.group(1))) for m in _ENTRY.finditer(doc)]
    found = [(m, keys) for m, keys in found if all(k in names for k in keys)]
    out = {}
    for (match, keys), nxt in zip(found, [m for m, _ in found[1:]] + [None]):
        text = " ".join(doc[match.end():nxt.start() if nxt else len(doc)].split()).rstrip(";")
        for key in keys:
            out.setdefault(key, text)
    return out


# ---------------------------------------------------------------- description
def _default_of(node: Any, name: str) -> Any:
    f = next(f for f in dataclasses.fields(node) if f.name == name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return json.dumps(value)
    return str(value)


def describe(config: Any, width: int = 100) -> str:
    """Every leaf of ``config``: ``key = value`` (``(default D)`` where it differs from the field's
    default), then the field's meaning, indented; nodes as headers naming their type."""
    lines = [f"{type(config).__name__}"]
    _describe(config, "", True, lines, width)
    return "\n".join(lines)


def _describe(node: Any, prefix: str, top: bool, lines: list[str], width: int) -> None:
    docs = field_docs(type(node))
    for f in _fields(node, top):
        value = getattr(node, f.name)
        key = f"{prefix}{f.name}"
        if _is_node(value):
            lines.append(f"{key}: {type(value).__name__}" + (f" - {docs[f.name]}" if f.name in docs else ""))
            _describe(value, f"{key}.", False, lines, width)
            continue
        default = _default_of(node, f.name)
        changed = default is not dataclasses.MISSING and not _is_node(default) and default != value
        lines.append(f"  {key} = {_show(value)}" + (f"  (default {_show(default)})" if changed else ""))
        if f.name in docs:
            lines.extend(textwrap.wrap(docs[f.name], width, initial_indent="      ", subsequent_indent="      "))
