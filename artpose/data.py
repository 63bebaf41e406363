"""Benchmark splits: generation (:func:`make_split`), loading (:func:`load_split`) and summaries.

A split folder holds ``manifest.json`` (written last: its presence means the folder is complete),
one PartNet-Mobility-format folder per instance under ``models/`` and, per split, one observation
``<case>.npz`` (the estimate contract's form, without an initial pose: the evaluation protocol adds
one) with its ground truth ``<case>.gt.json`` beside it. Instances are split train / val / test per
category, so test instances are never seen in training. Every file depends on the settings and the
seed only: the same seed gives the same bytes.
"""
from __future__ import annotations

import json
import logging
import numbers
import os
import shutil
import tempfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ConfigError, DataError, ObservationError, OutputError
from artpose.model import ArticulatedObject
from artpose.observation import GroundTruth, Observation, atomic_write_text, load_observation
from artpose.render import Camera, RaycastScene, RenderNoise, render, sample_viewpoint

__all__ = ["SPLITS", "MANIFEST", "MANIFEST_VERSION", "Case", "split_counts", "make_split", "load_manifest", "load_split",
           "PlannedInstance", "RenderSettings", "write_benchmark", "check_settings", "instance_split", "seed_sequence",
           "no_progress", "plan_instances", "start_or_resume", "view_files", "checked_categories", "make_model",
           "finished_manifest", "part_meta", "load_model_cached", "manifest_text", "render_settings",
           "summarise_split", "format_summary", "write_preview"]

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
MANIFEST_VERSION = 1
MANIFEST = "manifest.json"
PARTIAL = ".make-config.json"  # settings of a generation in progress, removed when the manifest lands
FEW_POINTS = 100  # a part with fewer observed points than this counts as poorly observed

InstanceFactory = Callable[[str, int, Path], Path]
Progress = Callable[[int, int, str], None]


def no_progress(done: int, total: int, case_id: str) -> None:
    """The null progress callback."""


# ---------------------------------------------------------------------------- loading
def load_model_cached(path: str | Path) -> ArticulatedObject:
    """The model at ``path``, cached per process by its URDF file's path, mtime, size and inode, so
    a folder written again in the same process (a regenerated benchmark) is read again."""
    from artpose.urdf import load_model, resolve_urdf_path

    urdf = resolve_urdf_path(path)
    try:
        stat = urdf.stat()
    except OSError:  # gone since it was found: the loader says so
        return load_model(urdf)
    return _load_model_keyed(str(urdf), (stat.st_mtime_ns, stat.st_size, stat.st_ino))


@lru_cache(maxsize=128)
def _load_model_keyed(urdf: str, identity: tuple[int, int, int]) -> ArticulatedObject:
    from artpose.urdf import load_model

    return load_model(urdf)


@dataclass(frozen=True)
class Case:
    """One benchmark case: an observation of one instance from one view, with its ground truth."""

    id: str
    split: str
    category: str
    instance: str
    model_path: Path
    observation_path: Path
    ground_truth_path: Path

    def load_model(self) -> ArticulatedObject:
        """The instance's model (cached per process: cases of one instance share it)."""
        return load_model_cached(str(self.model_path))

    def load_observation(self) -> Observation:
        return load_observation(self.observation_path)

    def load_ground_truth(self) -> GroundTruth:
        return GroundTruth.load(self.ground_truth_path)

    def __repr__(self) -> str:
        return f"Case({self.id!r}, {self.split}, {self.category})"


def load_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of a split folder, or DataError saying what is missing."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        hint = " (generation was interrupted: run `artpose data make` again)" if (Path(directory) / PARTIAL).is_file() else ""
        raise DataError(f"{directory}: expected a benchmark folder with {MANIFEST} (made by `artpose data make --out "
                        f"{directory}`), found none{hint}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: expected a readable JSON manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("version") != MANIFEST_VERSION or not isinstance(manifest.get("cases"), list):
        raise DataError(f"{path}: expected a version-{MANIFEST_VERSION} manifest with a list of cases")
    return manifest


def load_split(directory: str | Path, split: str | None = "test", categories: Sequence[str] | None = None) -> list[Case]:
    """Cases of one split (``train``, ``val``, ``test``; None for all) of a benchmark folder,
    optionally only some categories, in manifest order."""
    if split is not None and split not in SPLITS:
        raise ConfigError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    directory = Path(directory)
    manifest = load_manifest(directory)
    known = {c.get("category") for c in manifest["cases"]}
    if categories is not None:
        unknown = sorted(set(categories) - known)
        if unknown:
            raise DataError(f"{directory}: categories {unknown} not in this benchmark; it holds {sorted(known)}")
    cases = []
    for entry in manifest["cases"]:
        try:
            case = Case(entry["id"], entry["split"], entry["category"], entry["instance"],
                        directory / entry["model"], directory / entry["observation"], directory / entry["ground_truth"])
        except (KeyError, TypeError):
            raise DataError(f"{directory / MANIFEST}: expected cases with id, split, category, instance, model, "
                            f"observation, ground_truth; got {entry!r}") from None
        if (split is None or case.split == split) and (categories is None or case.category in categories):
            cases.append(case)
    missing = [c.id for c in cases if not c.observation_path.is_file() or not c.ground_truth_path.is_file()]
    if missing:
        raise DataError(f"{directory}: expected every listed case on disk, {len(missing)} missing (first {missing[0]})")
    return cases


# ---------------------------------------------------------------------------- generation
def split_counts(instances: int) -> tuple[int, int, int]:
    """(train, val, test) instance counts per category: a quarter test (at least one), an eighth
    val when enough remain for training, the rest train. 8 -> (5, 1, 2)."""
    if instances < 1:
        raise ConfigError(f"instances: expected at least 1 per category, got {instances}")
    n_test = max(1, int(np.floor(0.25 * instances + 0.5)))
    n_val = int(np.floor(0.125 * instances + 0.5)) if instances - n_test > 1 else 0
    return instances - n_test - n_val, n_val, n_test


def instance_split(index: int, counts: tuple[int, int, int]) -> str:
    """Instances 0.. go to test first, then val, then train, so test instances stay the same when
    more instances are asked for."""
    _, n_val, n_test = counts
    return "test" if index < n_test else "val" if index < n_test + n_val else "train"


def seed_sequence(seed: int, category: str, *indices: int) -> np.random.SeedSequence:
    """The seed sequence of one generator of a benchmark: keyed by the seed, the category's name and
    the indices (an instance's, a view's)."""
    # crc32 of the name: stable across processes (Python's hash is salted) and category subsets
    return np.random.SeedSequence([int(seed), zlib.crc32(category.encode()), *indices])


def _check_settings(instances, views, seed, max_points, view_ranges: dict[str, Any]) -> tuple[int, int, int]:
    """ConfigError for a generation setting out of range, raised before anything is written;
    returns the split counts."""
    counts = split_counts(instances)
    check_settings(views, seed, max_points, view_ranges)
    return counts


def check_settings(views, seed, max_points, view_ranges: dict[str, Any]) -> None:
    """ConfigError for a rendering setting out of range (views per instance, seed, points per view,
    the viewpoint ranges of :class:`RenderSettings`), raised before anything is written."""
    if views < 1:
        raise ConfigError(f"views: expected at least 1 per instance, got {views}")
    if not isinstance(seed, numbers.Integral) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    if not isinstance(max_points, numbers.Integral) or max_points < 1:
        raise ConfigError(f"max_points: expected an integer of at least 1, got {max_points!r}")
    for name, values in view_ranges.items():
        try:
            low, high = (float(v) for v in values)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected (low, high), got {values!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low <= high):
            raise ConfigError(f"{name}: expected finite (low, high) with low <= high, got {tuple(values)}")
    if float(view_ranges["distance_range"][0]) <= 0:
        raise ConfigError(f"distance_range: expected positive distances, got {tuple(view_ranges['distance_range'])}")


def view_files(out: Path, instances: Sequence["PlannedInstance"], views: int) -> dict[Path, set[str]]:
    """The files of the views' cases that a benchmark folder ``out`` holds, by folder."""
    expected: dict[Path, set[str]] = {}
    for instance in instances:
        expected.setdefault(out / instance.split, set()).update(
            f"{instance.name}_v{view:02d}{ext}" for view in range(views) for ext in (".npz", ".gt.json"))
    return expected


def _remove_temporaries(out: Path, instances: Sequence["PlannedInstance"], case_files: dict[Path, set[str]]) -> None:
    """Remove what an interrupted run of this writer left half-written, so a resumed folder ends up
    as an uninterrupted run's: temporary instance folders (``models/.<instance>.XXXX``) and
    temporary files (``.<file>.XXXX.tmp``) of the manifest, the settings and the cases' files
    (``case_files``: their names by folder)."""
    expected = {out: {MANIFEST, PARTIAL}}
    for instance in instances:
        expected.setdefault(out / "models", set()).add(instance.name)
    for folder, names in case_files.items():
        expected.setdefault(folder, set()).update(names)
    for folder, names in expected.items():
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            stem = path.name[1:].removesuffix(".tmp") if path.is_file() else path.name[1:]
            if not path.name.startswith(".") or "." not in stem or stem.rsplit(".", 1)[0] not in names:
                continue
            log.info("%s: removing a temporary left by an interrupted run", path)
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


def _make_config(categories, instances, views, seed, settings: "RenderSettings") -> dict[str, Any]:
    return {
        "categories": list(categories), "instances_per_category": int(instances), "views_per_instance": int(views),
        "seed": int(seed), **settings.to_json(), "split_counts": dict(zip(SPLITS, split_counts(instances))),
    }


def manifest_text(data: Any) -> str:
    """``data`` as a benchmark folder's JSON files hold it: indented, keys sorted, a final newline."""
    return json.dumps(data, indent=1, sort_keys=True) + "\n"


def make_model(write: Callable[[Path], Path], models_dir: Path, name: str) -> Path:
    """The instance folder ``models_dir/name``, written by ``write(temporary folder)`` (which returns
    the folder it wrote) into a temporary folder and renamed into place so an interrupted run never
    leaves half a model behind; kept when already there."""
    final = models_dir / name
    if (final / "mobility.urdf").is_file():
        return final
    models_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=models_dir))
    try:
        made = Path(write(tmp))
        if not (made / "mobility.urdf").is_file():
            raise DataError(f"instance {name!r}: expected its writer to make a folder with mobility.urdf, got {made}")
        if final.exists():
            shutil.rmtree(final)
        os.replace(made, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def _render_case(model: ArticulatedObject, rng: np.random.Generator, camera: Camera, noise: RenderNoise,
                 max_points: int, view_ranges: dict[str, tuple[float, float]], meta: dict[str, Any], attempts: int = 10):
    """Draw a joint state and a viewpoint and render; a view that sees nothing is drawn again."""
    for _ in range(attempts):
        q = model.sample_configuration(rng)
        scene = RaycastScene(model, q)
        camera_T_base, viewpoint = sample_viewpoint(rng, scene.centre_base, scene.diagonal, **view_ranges)
        try:
            return render(model, q, camera_T_base, camera, rng, noise, max_points, scene=scene,
                          meta={**meta, "viewpoint": viewpoint})
        except ObservationError:
            log.info("%s: a view saw nothing, drawing another", meta.get("case"))
    raise DataError(f"{meta.get('case')}: expected a view that sees the object, {attempts} draws saw nothing")


def part_meta(model: ArticulatedObject, visible_points: dict[str, int]) -> dict[str, Any]:
    # parts without geometry (helper links) can never be seen and are left out of the counts
    per_part = {p.name: int(sum(visible_points.get(n, 0) for n in p.links)) for p in model.parts if not p.mesh.is_empty}
    return {"parts": [p.name for p in model.parts], "root_part": model.root_part.name, "visible_points_part": per_part}


def checked_categories(categories: Sequence[str] | None,
                        instance_factory: InstanceFactory | None) -> tuple[list[str], InstanceFactory]:
    """The categories to make (default: every procedural one) and the factory that makes an
    instance (default: :func:`artpose.shapes.make_instance`), checked: known names, each once."""
    if instance_factory is None:
        from artpose.shapes import CATEGORIES, make_instance

        instance_factory = make_instance
        categories = list(CATEGORIES) if categories is None else list(categories)
        unknown = [c for c in categories if c not in CATEGORIES]
        if unknown:
            raise ConfigError(f"categories {unknown}: expected names from {', '.join(CATEGORIES)}")
    elif categories is None:
        raise ConfigError("categories: expected a list when an instance factory is given")
    if not categories or len(set(categories)) != len(categories):
        raise ConfigError(f"categories: expected at least one category, each once, got {list(categories)}")
    return categories, instance_factory


def finished_manifest(out: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The manifest of the complete benchmark at ``out``, which must have been made with ``config``."""
    existing = load_manifest(out)
    if existing.get("config") != config:
        raise OutputError(f"{out}: holds a benchmark made with other settings; expected an empty folder or one "
                          "made with the same settings (choose another --out)")
    log.info("%s: already complete, nothing to do", out)
    return existing


def start_or_resume(out: Path, config: dict[str, Any], instances: Sequence["PlannedInstance"],
                    case_files: dict[Path, set[str]]) -> None:
    """Mark ``out`` as an unfinished benchmark made with ``config``: a new one in an empty or
    missing folder, or the resume of one made with the same settings (its temporaries removed;
    ``case_files``: the names of the cases' files by folder)."""
    partial_path = out / PARTIAL
    if partial_path.is_file():
        if json.loads(partial_path.read_text()) != config:
            raise OutputError(f"{out}: holds an unfinished benchmark made with other settings; expected the same "
                              "settings to resume it (choose another --out)")
        _remove_temporaries(out, instances, case_files)
    elif out.is_dir() and any(out.iterdir()):
        raise OutputError(f"{out}: expected an empty or missing folder for a new benchmark, it holds other files")
    atomic_write_text(partial_path, manifest_text(config))


def make_split(
    out: str | Path,
    categories: Sequence[str] | None = None,
    instances: int = 8,
    views: int = 3,
    seed: int = 0,
    *,
    max_points: int = 2048,
    camera: Camera = Camera(),
    noise: RenderNoise = RenderNoise.default(),
    distance_range: tuple[float, float] = (1.5, 2.5),
    elevation_range: tuple[float, float] = (10.0, 60.0),
    azimuth_range: tuple[float, float] = (0.0, 360.0),
    progress: Progress = no_progress,
    instance_factory: InstanceFactory | None = None,
) -> dict[str, Any]:
    """Generate a benchmark folder at ``out`` and return its manifest.

    Per category ``instances`` procedural instances (split train / val / test by instance, see
    :func:`split_counts`), each observed from ``views`` viewpoints, each view at its own joint state
    drawn uniformly over every joint's range. Resumable: finished models and cases are kept, the
    manifest is written last; a folder made with other settings is refused.
    """
    categories, instance_factory = checked_categories(categories, instance_factory)
    view_ranges = {"distance_range": distance_range, "elevation_range": elevation_range, "azimuth_range": azimuth_range}
    counts = _check_settings(instances, views, seed, max_points, view_ranges)
    settings = RenderSettings(camera, noise, max_points, view_ranges)
    config = _make_config(categories, instances, views, seed, settings)
    planned = plan_instances(categories, instances, seed, instance_factory, counts)
    return write_benchmark(out, config, planned, views, seed, settings, progress)


def plan_instances(categories: Sequence[str], instances: int, seed: int, instance_factory: InstanceFactory,
                   counts: tuple[int, int, int]) -> list["PlannedInstance"]:
    """Per category ``instances`` procedural instances made by ``instance_factory`` from seeds drawn
    from ``seed``, split by ``counts`` (:func:`split_counts`)."""
    planned = []
    for category in categories:
        for index in range(instances):
            instance_seed = int(seed_sequence(seed, category, index).generate_state(1)[0])
            write = partial(instance_factory, category, instance_seed)
            planned.append(PlannedInstance(f"{category}_{index:03d}", category, instance_split(index, counts), index,
                                           write, {"instance_seed": instance_seed}))
    return planned


@dataclass(frozen=True)
class PlannedInstance:
    """One instance of a benchmark to write: its folder name under ``models/`` (also the prefix of
    its case ids), category, split, the index that keys its views' random generators (with the seed
    and the category), the function that writes its PartNet-Mobility folder into a temporary folder
    given (returning the folder written) and extra ground-truth meta of its cases."""

    name: str
    category: str
    split: str
    key: int
    write: Callable[[Path], Path]
    meta: dict[str, Any]


def render_settings(*, max_points: int = 2048, camera: Camera = Camera(), noise: RenderNoise = RenderNoise.default(),
                    distance_range: tuple[float, float] = (1.5, 2.5), elevation_range: tuple[float, float] = (10.0, 60.0),
                    azimuth_range: tuple[float, float] = (0.0, 360.0)) -> "RenderSettings":
    """The :class:`RenderSettings` of :func:`make_split`'s rendering keywords (its defaults)."""
    return RenderSettings(camera, noise, max_points, {"distance_range": distance_range,
                                                      "elevation_range": elevation_range,
                                                      "azimuth_range": azimuth_range})


@dataclass(frozen=True)
class RenderSettings:
    """How every view is rendered: the camera, the sensor noise, the most points kept, and the
    viewpoint ranges (``distance_range`` in diagonals, ``elevation_range`` / ``azimuth_range`` in
    degrees) of :func:`artpose.render.sample_viewpoint`."""

    camera: Camera
    noise: RenderNoise
    max_points: int
    view_ranges: dict[str, tuple[float, float]]

    def to_json(self) -> dict[str, Any]:
        """The settings as a manifest records them."""
        ranges = self.view_ranges
        return {"max_points": int(self.max_points), "camera": self.camera.to_json(), "noise": self.noise.to_json(),
                "distance_range_diag": [float(v) for v in ranges["distance_range"]],
                "elevation_range_deg": [float(v) for v in ranges["elevation_range"]],
                "azimuth_range_deg": [float(v) for v in ranges["azimuth_range"]]}


def write_benchmark(out: str | Path, config: dict[str, Any], instances: Sequence[PlannedInstance], views: int,
                    seed: int, settings: RenderSettings, progress: Progress = no_progress) -> dict[str, Any]:
    """Write the benchmark folder ``out`` of ``instances`` (each seen from ``views`` viewpoints, each
    view at its own joint state drawn uniformly over every joint's range) and return its manifest,
    which records ``config``. Resumable: finished models and cases are kept, the manifest is written
    last; a folder made with another ``config`` is refused."""
    out = Path(out)
    manifest_path, partial_path = out / MANIFEST, out / PARTIAL
    if manifest_path.is_file():
        return finished_manifest(out, config)
    start_or_resume(out, config, instances, view_files(out, instances, views))
    total, done, entries = len(instances) * views, 0, []
    for instance in instances:
        model_dir = make_model(instance.write, out / "models", instance.name)
        model = None
        for view in range(views):
            case_id = f"{instance.name}_v{view:02d}"
            observation_path = out / instance.split / f"{case_id}.npz"
            gt_path = out / instance.split / f"{case_id}.gt.json"
            entries.append({
                "id": case_id, "split": instance.split, "category": instance.category, "instance": instance.name,
                "model": model_dir.relative_to(out).as_posix(),
                "observation": observation_path.relative_to(out).as_posix(),
                "ground_truth": gt_path.relative_to(out).as_posix(),
            })
            if not (observation_path.is_file() and gt_path.is_file()):  # ground truth is written last
                model = model or load_model_cached(str(model_dir))
                rng = np.random.default_rng(seed_sequence(seed, instance.category, instance.key, view))
                meta = {"case": case_id, "category": instance.category, "instance": instance.name,
                        "split": instance.split, "view": view, **instance.meta}
                rendered = _render_case(model, rng, settings.camera, settings.noise, settings.max_points,
                                        settings.view_ranges, meta)
                rendered.ground_truth.meta.update(part_meta(model, rendered.ground_truth.meta["visible_points"]))
                rendered.observation.save(observation_path)
                rendered.ground_truth.save(gt_path)
            done += 1
            progress(done, total, case_id)
    manifest = {"version": MANIFEST_VERSION, "seed": int(seed), "config": config, "cases": entries}
    atomic_write_text(manifest_path, manifest_text(manifest))
    partial_path.unlink(missing_ok=True)
    log.info("%s: %d cases of %d categories", out, len(entries), len({i.category for i in instances}))
    return manifest


# ---------------------------------------------------------------------------- summaries
def _part_counts(case: Case, gt: GroundTruth) -> tuple[dict[str, int], str]:
    """Observed points per part (true labels) and the root part's name, from the ground truth's
    meta (or from the model when the meta lacks them)."""
    if "visible_points_part" in gt.meta:
        return dict(gt.meta["visible_points_part"]), gt.meta["root_part"]
    model = case.load_model()
    observation = case.load_observation()
    per_link = np.bincount(observation.labels, minlength=len(observation.link_names))
    counts = {p.name: 0 for p in model.parts if not p.mesh.is_empty}
    for name, count in zip(observation.link_names, per_link):
        part = model.parts[model.part_of_link[name]]
        if not part.mesh.is_empty:
            counts[part.name] += int(count)
    return counts, model.root_part.name


def _stats(part_points: list[int], root_points: list[int], n_cases: int, instances: set[str], points: list[int]) -> dict[str, Any]:
    parts = np.asarray(part_points, dtype=float)
    roots = np.asarray(root_points, dtype=float)
    return {
        "cases": n_cases,
        "instances": len(instances),
        "parts_per_object": round(len(parts) / max(n_cases, 1), 3),
        "points_per_case_mean": round(float(np.mean(points)), 1),
        "points_per_part_mean": round(float(parts.mean()), 1),
        "points_per_part_min": int(parts.min()),
        "parts_few_points_frac": round(float(np.mean(parts < FEW_POINTS)), 3),
        "parts_unobserved_frac": round(float(np.mean(parts == 0)), 3),
        "root_points_mean": round(float(roots.mean()), 1),
        "root_few_points_frac": round(float(np.mean(roots < FEW_POINTS)), 3),
        "root_unobserved_frac": round(float(np.mean(roots == 0)), 3),
    }


def summarise_split(directory: str | Path, split: str | None = "test") -> dict[str, Any]:
    """Per category and overall: cases, instances, parts, observed points per part (mean, min), the
    fraction of parts with fewer than 100 points or none (occlusion), and the same for the root part."""
    cases = load_split(directory, split)
    if not cases:
        raise DataError(f"{directory}: expected cases in split {split!r}, found none")
    rows: dict[str, dict[str, list]] = {}
    for case in cases:
        gt = case.load_ground_truth()
        counts, root = _part_counts(case, gt)
        row = rows.setdefault(case.category, {"parts": [], "roots": [], "points": [], "instances": set()})
        row["parts"].extend(counts.values())
        row["roots"].append(counts.get(root, 0))
        row["points"].append(int(sum(gt.meta.get("visible_points", {}).values()) + gt.meta.get("outliers", 0)))
        row["instances"].add(case.instance)
    per_category = {c: _stats(r["parts"], r["roots"], len(r["roots"]), r["instances"], r["points"]) for c, r in rows.items()}
    everything = {k: [v for r in rows.values() for v in r[k]] for k in ("parts", "roots", "points")}
    overall = _stats(everything["parts"], everything["roots"], len(cases),
                     {i for r in rows.values() for i in r["instances"]}, everything["points"])
    return {"directory": str(directory), "split": split or "all", "few_points_threshold": FEW_POINTS,
            "categories": per_category, "overall": overall}


_COLUMNS = [("cases", "cases"), ("instances", "inst"), ("parts_per_object", "parts"),
            ("points_per_part_mean", "pts/part"), ("points_per_part_min", "min"),
            ("parts_few_points_frac", "<100"), ("parts_unobserved_frac", "none"),
            ("root_points_mean", "root pts"), ("root_few_points_frac", "root<100"), ("root_unobserved_frac", "root none")]


def format_summary(summary: dict[str, Any]) -> str:
    """A plain-text table of :func:`summarise_split`'s result."""
    header = f"{'category':<16}" + "".join(f"{title:>10}" for _, title in _COLUMNS)
    lines = [f"split {summary['split']} of {summary['directory']} (points per part: true labels; "
             f"<100 / none: fraction of parts with fewer than {summary['few_points_threshold']} / no points)", header]
    for name, row in [*summary["categories"].items(), ("all", summary["overall"])]:
        lines.append(f"{name:<16}" + "".join(f"{row[key]:>10}" for key, _ in _COLUMNS))
    return "\n".join(lines)


def write_preview(case: Case, out: str | Path) -> Path:
    """A PNG of the case's points coloured by part, seen from two viewpoints (matplotlib, Agg)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from artpose.observation import atomic_write_bytes

    model = case.load_model()
    observation = case.load_observation()
    part_of_point = np.array([model.part_of_link[n] for n in observation.link_names])[observation.labels]
    # camera frame has y down and z forward: plot x right, z into the scene, -y up
    xs, ys, zs = observation.points[:, 0], observation.points[:, 2], -observation.points[:, 1]
    colours = plt.get_cmap("tab10")
    figure = plt.figure(figsize=(10, 5), dpi=100)
    for column, (elevation, azimuth) in enumerate([(10, -90), (35, -35)]):
        axes = figure.add_subplot(1, 2, column + 1, projection="3d")
        for part in (p for p in model.parts if not p.mesh.is_empty):
            mask = part_of_point == part.index
            axes.scatter(xs[mask], ys[mask], zs[mask], s=2, color=colours(part.index % 10),
                         label=f"{part.name} ({int(mask.sum())})")
        axes.view_init(elev=elevation, azim=azimuth)
        axes.set_xlabel("x (m)")
        axes.set_ylabel("z (m)")
        axes.set_zlabel("-y (m)")
        axes.set_title("camera view" if column == 0 else "side view")
        spans = np.ptp(observation.points, axis=0)
        axes.set_box_aspect((spans[0], spans[2], spans[1]) if np.all(spans > 0) else None)
    figure.legend(*figure.axes[0].get_legend_handles_labels(), loc="lower center", ncol=5,
                  markerscale=4, fontsize=8)
    figure.suptitle(f"{case.id} ({case.category}, {case.split}): {len(observation.points)} points")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    out = Path(out)
    atomic_write_bytes(out, buffer.getvalue())
    return out
