"""Benchmark splits of the user's own PartNet-Mobility objects (:func:`make_model_split`).

A model is given as a PartNet-Mobility folder (its ``mobility.urdf``), a ``.urdf`` file, or a folder
holding such folders (an unpacked download: ``<id>/mobility.urdf``). Its instance name is its
folder's name (a ``.urdf`` file not named ``mobility.urdf``: the file's stem); its category is
meta.json's ``model_cat``, else the name of the folder above the object's folder (for a ``.urdf``
file given alone: the name of the folder holding it). Each model is copied into the split's
``models/<name>/`` (its URDF as ``mobility.urdf``, the meshes it names at the same relative paths,
meta.json, semantics.txt and mobility_v2.json when present), as hard links where the file system
allows, so the split stays self-contained; the manifest's ``config.sources`` records each model's
absolute source path and the SHA-256 of its URDF. Rendering is :func:`artpose.data.write_benchmark`'s,
the same as for the procedural data.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from artpose.data import (SPLITS, PlannedInstance, Progress, RenderSettings, check_settings, instance_split,
                          no_progress, seed_sequence, split_counts, write_benchmark)
from artpose.errors import ArtposeError, DataError
from artpose.render import Camera, RenderNoise

__all__ = ["SourceModel", "find_models", "assign_splits", "model_files", "copy_model", "camera_for", "make_model_split"]

log = logging.getLogger(__name__)

SIDE_FILES = ("meta.json", "semantics.txt", "mobility_v2.json")


@dataclass(frozen=True)
class SourceModel:
    """One model to benchmark: its instance name, category, and URDF file (absolute path)."""

    name: str
    category: str
    urdf: Path


def _category(urdf: Path, given_as_file: bool) -> str:
    """meta.json's ``model_cat`` beside the URDF, else the folder above the object's folder (a
    .urdf file given alone: its own folder's name)."""
    meta = urdf.parent / "meta.json"
    if meta.is_file():
        try:
            category = json.loads(meta.read_text(encoding="utf-8-sig")).get("model_cat")
        except (OSError, ValueError, AttributeError) as exc:
            raise DataError(f"{meta}: expected a JSON object (with model_cat, the category) ({exc})") from None
        if category is not None:
            if not isinstance(category, str) or not category.strip():
                raise DataError(f"{meta}: expected model_cat to be a category name, got {category!r}")
            return category.strip()
    return urdf.parent.name if given_as_file else urdf.parent.parent.name


def _models_at(path: Path) -> list[SourceModel]:
    """The models one ``--models`` path gives (see the module's docstring)."""
    if path.is_file():
        if path.suffix.lower() != ".urdf":
            raise DataError(f"{path}: expected a .urdf file, a PartNet-Mobility folder or a folder of them")
        name = path.parent.name if path.name == "mobility.urdf" else path.stem
        return [SourceModel(name, _category(path, given_as_file=True), path)]
    if not path.is_dir():
        raise DataError(f"{path}: expected a .urdf file, a PartNet-Mobility folder or a folder of them, found nothing")
    if (path / "mobility.urdf").is_file():
        return [SourceModel(path.name, _category(path / "mobility.urdf", False), path / "mobility.urdf")]
    folders = [d for d in sorted(path.iterdir()) if d.is_dir() and not d.name.startswith(".")]
    found = [SourceModel(d.name, _category(d / "mobility.urdf", False), d / "mobility.urdf")
             for d in folders if (d / "mobility.urdf").is_file()]
    if not found:
        raise DataError(f"{path}: expected mobility.urdf in it or in its folders (<id>/mobility.urdf), found none")
    skipped = [d.name for d in folders if not (d / "mobility.urdf").is_file()]
    if skipped:
        log.warning("%s: %d folders without mobility.urdf left out: %s", path, len(skipped), skipped[:10])
    return found


def find_models(paths: Sequence[str | Path]) -> list[SourceModel]:
    """Every model the paths give, sorted by category and name; DataError for a path that gives
    none, or for two models of one name."""
    if not paths:
        raise DataError("--models: expected at least one PartNet-Mobility folder, .urdf file or folder of them")
    models = [m for p in paths for m in _models_at(Path(p).absolute())]
    names: dict[str, list[str]] = {}
    for model in models:
        names.setdefault(model.name, []).append(str(model.urdf))
    twice = {name: urdfs for name, urdfs in names.items() if len(urdfs) > 1}
    if twice:
        raise DataError(f"expected one model per instance name, found several: {twice}")
    bad = [m.name for m in models if m.name.startswith(".") or not m.name.strip()]
    if bad:
        raise DataError(f"instance names {bad}: expected names that do not start with '.'")
    return sorted(models, key=lambda m: (m.category, m.name))


def _read_split_file(path: Path) -> dict[str, str]:
    """{instance name: split} of a split file (JSON: split -> list of folder names)."""
    try:
        given = json.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: expected a readable JSON split file ({exc})") from None
    if not isinstance(given, dict) or not set(given) <= set(SPLITS) or \
            not all(isinstance(v, list) and all(isinstance(n, str) for n in v) for v in given.values()):
        raise DataError(f"{path}: expected a JSON object mapping {', '.join(SPLITS)} to lists of folder names")
    split_of: dict[str, str] = {}
    for split, names in given.items():
        for name in names:
            if split_of.setdefault(name, split) != split:
                raise DataError(f"{path}: {name!r} is listed in both {split_of[name]} and {split}; expected one split")
    return split_of


def assign_splits(models: Sequence[SourceModel], seed: int, split_file: str | Path | None = None) -> dict[str, str]:
    """{instance name: split}. Without a split file, per category the instances (in name order) are
    shuffled by the seed and cut as :func:`artpose.data.split_counts` says (a quarter test, at least
    one; an eighth val when enough remain; 8 -> 5 / 1 / 2). With one, its lists; a name it lists that
    no model has is refused, a model it does not list is left out."""
    if split_file is not None:
        split_of = _read_split_file(Path(split_file))
        known = {m.name for m in models}
        missing = sorted(set(split_of) - known)
        if missing:
            raise DataError(f"{split_file}: names {missing} match no model given; expected folder names from "
                            f"{sorted(known)}")
        left_out = sorted(known - set(split_of))
        if left_out:
            log.info("%s: %d models not listed, left out: %s", split_file, len(left_out), left_out)
        return split_of
    split_of = {}
    for category in sorted({m.category for m in models}):
        names = sorted(m.name for m in models if m.category == category)
        order = np.random.default_rng(seed_sequence(seed, category)).permutation(len(names))
        counts = split_counts(len(names))
        split_of.update({names[i]: instance_split(position, counts) for position, i in enumerate(order)})
    return split_of


def _mesh_files(urdf: Path) -> list[Path]:
    """The mesh files a URDF's visuals and collisions name, resolved as the reader resolves them
    (names that resolve to no file are left out: the reader has accepted the model already)."""
    from artpose.urdf import resolve_mesh_path

    files = []
    for element in ET.parse(urdf).getroot().iter("mesh"):
        try:
            files.append(resolve_mesh_path(element.get("filename") or "", urdf.parent))
        except ArtposeError:
            continue
    return list(dict.fromkeys(files))


def _link_or_copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:  # another file system, or one without hard links
        shutil.copy2(source, target)


def model_files(urdf: Path) -> dict[Path, Path]:
    """{source file: its path in a copy of the model's folder} of what the model is read from: the
    URDF (as ``mobility.urdf``), the side files present and every mesh it names, at its path relative
    to the URDF's folder. DataError for a mesh outside that folder."""
    root = Path(os.path.normpath(urdf.parent.absolute()))  # lexically: a symlinked mesh stays where it is named
    files = {urdf: Path("mobility.urdf")}
    files.update({root / name: Path(name) for name in SIDE_FILES if (root / name).is_file()})
    for mesh in _mesh_files(urdf):
        try:
            files[mesh] = Path(os.path.normpath(mesh.absolute())).relative_to(root)
        except ValueError:
            raise DataError(f"{urdf}: expected every mesh inside the URDF's folder {root}, {mesh} is outside "
                            "(give a folder that holds the model and its meshes)") from None
    return files


def copy_model(urdf: Path, out: Path) -> Path:
    """Copy the model of ``urdf`` (:func:`model_files`) into the new folder ``out``, as hard links
    where the file system allows. Returns ``out``."""
    for source, relative in model_files(urdf).items():
        _link_or_copy(source, out / relative)
    return out


def _checked_model(model: SourceModel) -> dict[str, Any]:
    """The source record of a model (absolute path, SHA-256 of its URDF, category), after loading
    it once and listing its files: a model the reader refuses, or with a mesh outside its folder,
    is refused here (before anything is written), naming its file."""
    from artpose.urdf import load_model

    try:
        load_model(model.urdf)
    except ArtposeError as exc:
        message = str(exc) if str(model.urdf) in str(exc) else f"{model.urdf}: {exc}"
        raise DataError(message) from None
    model_files(model.urdf)
    digest = hashlib.sha256(model.urdf.read_bytes()).hexdigest()
    return {"source": str(model.urdf), "urdf_sha256": digest, "category": model.category}


def make_model_split(
    out: str | Path,
    models: Sequence[str | Path],
    views: int = 3,
    seed: int = 0,
    split_file: str | Path | None = None,
    *,
    max_points: int = 2048,
    camera: Camera | None = None,
    noise: RenderNoise = RenderNoise.default(),
    distance_range: tuple[float, float] = (1.5, 2.5),
    elevation_range: tuple[float, float] = (10.0, 60.0),
    azimuth_range: tuple[float, float] = (0.0, 360.0),
    progress: Progress = no_progress,
) -> dict[str, Any]:
    """Generate a benchmark folder at ``out`` from the models at ``models`` (see the module's
    docstring) and return its manifest: instances split by :func:`assign_splits`, each observed from
    ``views`` viewpoints as :func:`artpose.data.make_split` observes procedural ones; ``camera``
    None is :func:`camera_for` ``max_points``. Resumable; a folder made with other settings or other
    model files is refused."""
    camera = camera_for(max_points) if camera is None else camera
    view_ranges = {"distance_range": distance_range, "elevation_range": elevation_range, "azimuth_range": azimuth_range}
    check_settings(views, seed, max_points, view_ranges)
    found = find_models(models)
    split_of = assign_splits(found, seed, split_file)
    chosen = [m for m in found if m.name in split_of]
    sources = {m.name: {**_checked_model(m), "split": split_of[m.name]} for m in chosen}
    settings = RenderSettings(camera, noise, max_points, view_ranges)
    config = {"categories": sorted({m.category for m in chosen}), "views_per_instance": int(views), "seed": int(seed),
              **settings.to_json(), "sources": sources,
              "split_file": str(Path(split_file).absolute()) if split_file is not None else None}
    planned = [PlannedInstance(m.name, m.category, split_of[m.name], zlib.crc32(m.name.encode()),
                               partial(_copy_into, m.urdf), {}) for m in chosen]
    return write_benchmark(out, config, planned, views, seed, settings, progress)


def camera_for(max_points: int) -> Camera:
    """The default camera (320 x 240 px, about 56 x 44 degrees) with its resolution multiplied by
    ceil(sqrt(max_points / 2048)) on each side and the same field of view, so a view holds as many
    pixels per kept point as the built-in benchmark's at 2048 points (8192 points: 640 x 480 px)."""
    scale = max(1, int(np.ceil(np.sqrt(max(int(max_points), 1) / 2048) - 1e-12)))
    base = Camera()
    return Camera(base.width * scale, base.height * scale, base.fx * scale, base.fy * scale,
                  base.cx * scale, base.cy * scale)


def _copy_into(urdf: Path, tmp: Path) -> Path:
    return copy_model(urdf, Path(tmp) / "model")
