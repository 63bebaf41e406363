"""Methods found by name, and the configuration kinds they are made of.

A method is a factory returning an object with ``estimate(model, observation) -> Estimate``
(see :mod:`artpose.pipeline`). The named methods are presets of typed configurations
(:mod:`artpose.methods`, ``methods.toml``); their factories take overrides by dotted key. Packages
register the kinds those presets use (:func:`register_kind`) through the ``artpose.methods``
entry-point group (a callable taking no arguments), and may add methods of their own with
:func:`register_method`. The library never imports those packages by name.
"""
from __future__ import annotations

import difflib
import importlib
import inspect
import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from artpose.errors import ConfigError, MethodNotFoundError

__all__ = ["MethodSpec", "register_method", "register_kind", "kind_class", "get_method", "method_spec", "list_methods", "load_plugins", "parse_method",
           "accepted_options", "check_method"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: ``factory(**options)`` builds it; ``global_mode`` says whether it can
    work without an initial root pose; ``family`` groups rows in reports (e.g. 'icp', 'learned')."""

    name: str
    factory: Callable[..., Any]
    description: str
    global_mode: bool = False
    family: str = ""

    @property
    def config(self) -> Any:
        """The method's configuration value (a preset's), or None for a plain factory."""
        return getattr(self.factory, "config", None)

    def __repr__(self) -> str:
        return f"MethodSpec({self.name!r}, global_mode={self.global_mode})"


_METHODS: dict[str, MethodSpec] = {}
_KINDS: dict[tuple[str, str], Any] = {}
_PLUGINS_LOADED = False
_NAME = re.compile(r"[A-Za-z0-9_.+\-]+")


def register_method(name: str, factory: Callable[..., Any], description: str, *,
                    global_mode: bool = False, family: str = "") -> None:
    """Add (or replace) a method under ``name``: letters, digits and ``_ . + -`` (a name with brackets,
    commas, semicolons or spaces could never be selected: those spell variants and lists)."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(f"register_method: expected a name of letters, digits and '_.+-', got {name!r}")
    if not callable(factory):
        raise ConfigError(f"register_method {name!r}: expected a callable factory, got {factory!r}")
    _METHODS[name] = MethodSpec(name, factory, description, global_mode, family)


def register_kind(role: str, kind: str, target: type | str) -> None:
    """Make configuration class ``target`` (or its ``"module:Class"`` path, imported on first use)
    the kind ``kind`` of ``role``: "method" (a whole method, ``build(name)``), "registrar" (a root
    registrar, ``build(seed)``) or "children" (a child solver dataclass)."""
    if role not in ("method", "registrar", "children"):
        raise ConfigError(f"register_kind: expected role 'method', 'registrar' or 'children', got {role!r}")
    _KINDS[(role, kind)] = target


def kind_class(role: str, kind: str) -> type:
    """The configuration class registered as ``kind`` of ``role``."""
    load_plugins()
    target = _KINDS.get((role, kind))
    if target is None:
        known = sorted(k for r, k in _KINDS if r == role)
        raise ConfigError(f"{role} kind {kind!r}: expected one of {', '.join(known) or 'none registered'}")
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        target = getattr(importlib.import_module(module), attr)
        _KINDS[(role, kind)] = target
    return target


def load_plugins() -> None:
    """Register the core's kinds and every preset, then call every ``artpose.methods`` entry point once."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    from artpose.methods import register_core

    register_core()
    for ep in sorted(entry_points(group="artpose.methods"), key=lambda e: e.name):
        try:
            ep.load()()
        except Exception as exc:  # a missing optional package or a broken plugin must not hide the others
            log.warning("methods from %s not available: %s: %s", ep.value, type(exc).__name__, exc)


def list_methods() -> list[MethodSpec]:
    load_plugins()
    return [_METHODS[k] for k in sorted(_METHODS)]


def method_spec(name: str) -> MethodSpec:
    load_plugins()
    if name not in _METHODS:
        close = difflib.get_close_matches(name, list(_METHODS), n=3, cutoff=0.4)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; registered: {', '.join(sorted(_METHODS))}"
        raise MethodNotFoundError(f"method {name!r}: expected a registered method name{hint}")
    return _METHODS[name]


def accepted_options(spec: MethodSpec) -> list[str] | None:
    """The option keys ``spec``'s factory accepts: a preset's configuration keys (dotted), else the
    keyword parameters of the factory's signature; None when it takes ``**options`` (unknown until
    it is built: :func:`get_method` reports a rejected one)."""
    if spec.config is not None:
        from artpose.configuration import leaves

        return [key for key, _, _ in leaves(spec.config)]
    try:
        params = list(inspect.signature(spec.factory).parameters.values())
    except (TypeError, ValueError):  # a builtin or C callable without a signature
        return None
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return sorted(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def _unknown_options(name: str, unknown: Iterable[str], accepted: list[str] | None, why: str = "") -> ConfigError:
    valid = f"; valid options: {', '.join(accepted)}" if accepted else ("; it takes no options" if accepted == [] else "")
    return ConfigError(f"method {name!r}: expected options its factory accepts, got unknown "
                       f"{', '.join(map(repr, unknown))}{valid}{why}")


def check_method(name: str, **options: Any) -> tuple[MethodSpec, dict[str, Any]]:
    """(spec, options) of a method name or variant ``name[key=value;...]`` (its own options win
    over ``options``), without building it: an unknown name raises MethodNotFoundError, an option
    the factory does not accept (when that is known, :func:`accepted_options`) ConfigError."""
    base, own = parse_method(name)
    spec = method_spec(base)
    merged = {**options, **own}
    if spec.config is not None:  # the configuration checks keys and values itself
        from artpose.configuration import apply_overrides

        try:
            apply_overrides(spec.config, merged)
        except ConfigError as exc:
            raise ConfigError(f"method {name!r}: {exc}") from None
        return spec, merged
    accepted = accepted_options(spec)
    unknown = sorted(set(merged) - set(accepted)) if accepted is not None else []
    if unknown:
        raise _unknown_options(name, unknown, accepted)
    return spec, merged


def get_method(name: str, **options: Any) -> Any:
    """Build the method registered under ``name``, or a variant ``name[key=value;...]`` whose own
    options (:func:`parse_method`) win over ``options``; an unknown key or a bad value raises
    ConfigError (a preset's configuration checks them before anything is built)."""
    spec, merged = check_method(name, **options)
    if spec.config is not None or not merged:
        return spec.factory(**merged)
    try:
        return spec.factory(**merged)
    except TypeError as exc:  # a plain factory taking **options: its callee refused one
        raise ConfigError(f"method {name!r}: its factory refused the options "
                          f"{', '.join(map(repr, sorted(merged)))} ({exc})") from None


def parse_method(spec: str) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name[key=value;key=value]`` (a variant: overrides of the method's configuration
    by dotted or bare key, e.g. ``reaper-fast[registrar.polish=5]`` or ``icp+gtsam[kernel_scale=1e9]``)
    -> (name, options). Values are numbers, true/false, none, or text."""
    spec = spec.strip()
    if not spec.endswith("]") or "[" not in spec:
        if "[" in spec or "]" in spec:
            raise ConfigError(f"method {spec!r}: expected NAME or NAME[key=value;...]")
        return spec, {}
    name, _, body = spec[:-1].partition("[")
    options: dict[str, Any] = {}
    for item in filter(None, (x.strip() for x in body.split(";"))):
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"method {spec!r}: expected key=value options, got {item!r}")
        low = text.strip().lower()
        if low in ("none", "null"):
            value: Any = None
        elif low in ("true", "false"):
            value = low == "true"
        else:
            try:
                value = int(text) if text.strip().lstrip("-").isdigit() else float(text)
            except ValueError:
                value = text.strip()
        options[key.strip()] = value
    return name.strip(), options
