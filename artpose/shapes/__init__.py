"""Procedural articulated categories written as PartNet-Mobility folders.

``make_instance(category, seed, out_dir)`` draws one instance of a category from ``seed``
(dimensions, thicknesses, handles, proportions within realistic metric sizes) and writes
``out_dir/mobility.urdf``, ``textured_objs/*.obj``, ``semantics.txt`` and ``meta.json``. The folder is
read back with :func:`artpose.urdf.load_model`, the same path real PartNet-Mobility objects take.
Each category lives in its own module with a ``build(rng) -> ObjectSpec`` function.
``EXTRA_CATEGORIES`` are made the same way but are no built-in benchmark category (the default
list of ``artpose data make``); their builders take options (``cabinet``: ``parts``).
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from artpose.errors import ConfigError

__all__ = ["CATEGORIES", "EXTRA_CATEGORIES", "make_instance", "build_spec"]

CATEGORIES: tuple[str, ...] = ("eyeglasses", "oven", "washing_machine", "laptop", "drawer", "dishwasher", "scissors")
#: procedural categories outside the built-in benchmark: many-part cabinets for the speed measurements
EXTRA_CATEGORIES: tuple[str, ...] = ("cabinet",)


def _check(category: str, seed: int) -> None:
    if category not in CATEGORIES + EXTRA_CATEGORIES:
        raise ConfigError(f"category: expected one of {', '.join(CATEGORIES + EXTRA_CATEGORIES)}, got {category!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")


def build_spec(category: str, seed: int, **options):
    """The :class:`~artpose.shapes.writer.ObjectSpec` of one instance (builder frame, zero state);
    ``options`` go to the category's builder (``cabinet``: ``parts``)."""
    _check(category, seed)
    module = importlib.import_module(f"artpose.shapes.{category}")
    return module.build(np.random.default_rng(int(seed)), **options)


def make_instance(category: str, seed: int, out_dir: str | Path, **options) -> Path:
    """Write instance ``seed`` of ``category`` (built with ``options``) as a PartNet-Mobility folder
    at ``out_dir``; the same seed and options give byte-identical files. Returns ``out_dir``."""
    from artpose.shapes.writer import write_instance

    return write_instance(build_spec(category, seed, **options), int(seed), out_dir)
