"""Named methods as presets of typed configurations.

Every named method is a preset in ``methods.toml`` (beside this module): a configuration tree of
registered kinds. ``kind = "estimator"`` is :class:`EstimatorConfig` (a root registrar and a child
solver, :class:`~artpose.pipeline.Estimator`); ``kind = "auto"`` is :class:`AutoConfig` (one
method from an initial root pose, another without). Registrar kinds (``icp``, ``reaper``, ...)
and other whole-method kinds (``dense``, ``keypoint``) are registered by the packages that
provide them (:func:`artpose.registry.register_kind`); this module registers the child solvers
``gtsam`` and ``energy`` of :mod:`artpose.kinematics`, whose solver dataclasses are their own
configurations.

A registrar configuration has ``build(seed) -> Registrar``; a whole-method configuration has
``build(name) -> method`` (an object with ``estimate(model, observation) -> Estimate``).
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from artpose.configuration import apply_overrides, as_field_value
from artpose.errors import ConfigError
from artpose.options import check_number

__all__ = ["EstimatorConfig", "AutoConfig", "AutoMethod", "Preset", "PRESETS_FILE", "load_presets",
           "register_presets", "register_core", "method_config", "config_from_data"]

PRESETS_FILE = Path(__file__).with_name("methods.toml")
"""the named methods, as data"""


def _node(role: str, **kwargs: Any) -> Any:
    return field(metadata={"role": role}, **kwargs)


@dataclass(frozen=True)
class EstimatorConfig:
    """A root registrar followed by a child solver (:class:`artpose.pipeline.Estimator`)."""

    registrar: Any = _node("registrar")
    """the root registrar: registers the root part's model samples to its observed points"""
    children: Any = _node("children")
    """the child solver: every joint state (and the root pose, refined) through the kinematics"""
    root_points: int = 1024
    """root-part surface samples given to the registrar (seeded, cached per model)"""
    min_root_points: int = 10
    """fewer observed root points than this and the registrar is skipped: the init is handed on (or,
    in global mode, the whole object is registered) and the child solver fixes the root"""
    max_root_target: int = 800
    """observed root points given to the registrar at most (evenly strided)"""
    seed: int = 0
    """seeds the root samples, the registrar and the child solver"""

    def __post_init__(self) -> None:
        if self.registrar is None or self.children is None:
            raise ConfigError("EstimatorConfig: expected a registrar and a child solver configuration")
        check_number("root_points", self.root_points, integer=True, low=16)
        check_number("min_root_points", self.min_root_points, integer=True, low=0)
        check_number("max_root_target", self.max_root_target, integer=True, low=3)
        check_number("seed", self.seed, integer=True, low=0)

    @property
    def needs_init(self) -> bool:
        return bool(getattr(self.registrar, "needs_init", True))

    def build(self, name: str) -> Any:
        from artpose.pipeline import Estimator

        children = dataclasses.replace(self.children, seed=self.seed)
        return Estimator(self.registrar.build(self.seed), children, name, root_points=self.root_points,
                         min_root_points=self.min_root_points, max_root_target=self.max_root_target,
                         seed=self.seed)


@dataclass(frozen=True)
class AutoConfig:
    """One method for observations with an initial root pose, another for those without."""

    with_init: Any = _node("method")
    """the method of observations that carry ``init_root_pose`` (a refine method)"""
    without_init: Any = _node("method")
    """the method of observations without one (a global method)"""
    seed: int = 0
    """seeds both methods"""

    def __post_init__(self) -> None:
        if self.with_init is None or self.without_init is None:
            raise ConfigError("AutoConfig: expected two method configurations, with_init and without_init")
        if getattr(self.without_init, "needs_init", False):
            raise ConfigError("AutoConfig: expected a global method (one that needs no init) as without_init")
        check_number("seed", self.seed, integer=True, low=0)

    needs_init = False

    def build(self, name: str) -> "AutoMethod":
        refine, search = (dataclasses.replace(c, seed=self.seed) for c in (self.with_init, self.without_init))
        return AutoMethod(partial(refine.build, name), partial(search.build, name), name)


class AutoMethod:
    """Estimates with ``refine`` when the observation carries ``init_root_pose``, else with ``search``.

    Either may be given as a method or as a function of no arguments that builds it; such a one is
    built on first use (building a method loads its packages and checkpoints: a run that sees only
    initialised observations never builds the search). :meth:`prepare` builds the one an observation
    needs ahead of its estimate, so that the build stays out of the estimate's time.
    """

    needs_init = False

    def __init__(self, refine: Any, search: Any, name: str = "auto"):
        self._methods = {True: refine, False: search}
        self.name = name

    def method_for(self, with_init: bool) -> Any:
        """The method of observations with (True) or without (False) an initial root pose, built now
        when it has not been yet."""
        method = self._methods[bool(with_init)]
        if not hasattr(method, "estimate"):
            method = self._methods[bool(with_init)] = method()
        return method

    @property
    def refine(self) -> Any:
        return self.method_for(True)

    @property
    def search(self) -> Any:
        return self.method_for(False)

    def prepare(self, observation: Any) -> None:
        """Build the method ``observation`` needs (with or without its ``init_root_pose``)."""
        self.method_for(observation.init_root_pose is not None)

    def estimate(self, model: Any, observation: Any) -> Any:
        method = self.method_for(observation.init_root_pose is not None)
        result = method.estimate(model, observation)
        result.extras["auto"] = getattr(method, "name", "")
        return result

    def __repr__(self) -> str:
        return f"AutoMethod({self._methods[True]!r}, {self._methods[False]!r})"


# ---------------------------------------------------------------- configurations from data
def config_from_data(role: str, data: Any, presets: dict[str, "Preset"] | None = None) -> Any:
    """The configuration of registered kind ``data["kind"]`` for ``role`` ("method", "registrar",
    "children"), its other keys as fields; nested nodes (fields with a role) from their own tables.
    A string where a method is expected names a preset (its configuration)."""
    from artpose.registry import kind_class

    if role == "method" and isinstance(data, str):
        if presets is None or data not in presets:
            raise ConfigError(f"method preset {data!r}: expected the name of a preset in {PRESETS_FILE.name}")
        return presets[data].config
    if not isinstance(data, dict) or "kind" not in data:
        raise ConfigError(f"{role} configuration: expected a table with a 'kind' key, got {data!r}")
    values = dict(data)
    cls = kind_class(role, values.pop("kind"))
    roles = {f.name: f.metadata.get("role") for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(roles))
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(roles)}")
    for key, value in values.items():
        if roles[key] is not None:
            values[key] = config_from_data(roles[key], value, presets)
        elif isinstance(value, list):
            values[key] = as_field_value(value)
    return cls(**values)


@dataclass
class Preset:
    """A named method: its configuration as data, built into a value on first use."""

    name: str
    description: str
    family: str
    global_mode: bool
    data: Any
    alias_of: str | None = None
    presets: dict[str, "Preset"] | None = field(default=None, repr=False, compare=False)
    _config: Any = field(default=None, repr=False, compare=False)

    @property
    def config(self) -> Any:
        if self._config is None:
            source = self.presets[self.alias_of] if self.alias_of else None
            self._config = source.config if source else config_from_data("method", self.data, self.presets)
        return self._config

    def __getstate__(self) -> dict[str, Any]:  # picklable for worker processes: the value, not the table
        state = dict(self.__dict__)
        state["_config"], state["presets"] = self.config, None
        return state

    def __call__(self, **overrides: Any) -> Any:
        """The method object of this preset with ``overrides`` (dotted or bare keys) applied."""
        return apply_overrides(self.config, overrides).build(self.name)


def load_presets(path: Path = PRESETS_FILE) -> dict[str, Preset]:
    """Every preset of ``path`` by name (configurations are built when first used)."""
    try:
        table = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: expected a TOML file of method presets ({exc})") from None
    presets: dict[str, Preset] = {}
    for name, entry in table.items():
        alias = entry.get("alias")
        base = table.get(alias, {}) if alias else entry
        presets[name] = Preset(name, entry.get("description", base.get("description", "")),
                               base.get("family", ""), bool(base.get("global", False)), base.get("config"),
                               alias, presets)
    return presets


def register_presets(path: Path = PRESETS_FILE) -> None:
    """Add every preset of ``path`` to the method registry."""
    from artpose.registry import register_method

    for preset in load_presets(path).values():
        description = preset.description + (f" (= {preset.alias_of})" if preset.alias_of else "")
        register_method(preset.name, preset, description, global_mode=preset.global_mode, family=preset.family)


def method_config(name: str, overrides: dict[str, Any] | None = None) -> Any:
    """The configuration value of the named method ``name`` (``artpose methods NAME`` prints it),
    with ``overrides`` applied."""
    from artpose.registry import method_spec

    spec = method_spec(name)
    if not isinstance(spec.factory, Preset):
        raise ConfigError(f"method {name!r}: expected a preset method; it is registered by a plain factory")
    return apply_overrides(spec.factory.config, overrides or {})


def register_core() -> None:
    """Register the core's kinds (estimator, auto; the gtsam and energy child solvers) and every preset."""
    from artpose.registry import register_kind

    register_kind("method", "estimator", EstimatorConfig)
    register_kind("method", "auto", AutoConfig)
    register_kind("children", "gtsam", "artpose.kinematics:GtsamJointSolver")
    register_kind("children", "energy", "artpose.kinematics:EnergySolver")
    register_presets()
