"""Methods found by name.

A method is a factory returning an object with ``estimate(model, observation) -> Estimate``
(see :mod:`artpose.pipeline`). Packages register theirs through the ``artpose.methods`` entry-point
group (a callable taking no arguments that calls :func:`register_method`), or by calling
:func:`register_method` on import. The library never imports those packages by name.
"""
from __future__ import annotations

import difflib
import inspect
import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from artpose.errors import ConfigError, MethodNotFoundError

__all__ = ["MethodSpec", "register_method", "get_method", "method_spec", "list_methods", "load_plugins", "parse_method",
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

    def __repr__(self) -> str:
        return f"MethodSpec({self.name!r}, global_mode={self.global_mode})"


_METHODS: dict[str, MethodSpec] = {}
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


def load_plugins() -> None:
    """Call every ``artpose.methods`` entry point once."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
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
    """The option names ``spec``'s factory accepts, the keyword parameters of its signature; None
    when it takes ``**options`` (unknown until it is built: :func:`get_method` reports a rejected one)."""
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
    accepted = accepted_options(spec)
    unknown = sorted(set(merged) - set(accepted)) if accepted is not None else []
    if unknown:
        raise _unknown_options(name, unknown, accepted)
    return spec, merged


def get_method(name: str, **options: Any) -> Any:
    """Build the method registered under ``name``, or a variant ``name[key=value;...]`` whose own
    options (:func:`parse_method`) win over ``options``; an option the factory does not accept
    raises ConfigError."""
    spec, merged = check_method(name, **options)
    try:
        return spec.factory(**merged)
    except TypeError as exc:  # an option passed on through **options to a callee that lacks it, or one the
        # method fixes itself (an alias's name, a row's solver): "got multiple values for argument 'x'"
        found = re.search(r"unexpected keyword argument '(\w+)'", str(exc))
        if found is not None and found.group(1) in merged:
            raise _unknown_options(name, [found.group(1)], accepted_options(spec), f" ({exc})") from None
        fixed = re.search(r"multiple values for (?:keyword )?argument '(\w+)'", str(exc))
        if fixed is not None and fixed.group(1) in merged:
            raise ConfigError(f"method {name!r}: option {fixed.group(1)!r} is set by the method itself; "
                              "expected it left out") from None
        raise


def parse_method(spec: str) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name[key=value;key=value]`` (a variant: options given to the method's
    factory, e.g. ``icp+gtsam[kernel_scale=1e9;robust_kernel=none]`` or ``reaper[ensemble=3]``)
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
