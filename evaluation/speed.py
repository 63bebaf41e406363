"""Speed of whole estimates on real-sized objects: per-stage profiles, scaling, hostile input.

The objects are procedural many-part cabinets (:mod:`artpose.shapes.cabinet`, no built-in
benchmark category) rendered by the data maker (:func:`artpose.data.make_split`) with a
640 x 480 camera seeing their front half (azimuth within 60 degrees of the front) and the
built-in benchmark's sensor noise; methods get the refine protocol's init. Times are thread CPU
seconds (``time.thread_time``) of ``method.estimate`` in one warm process (the method built and
run once on every object before timing), so other processes on a shared machine inflate them
little; medians over the estimates.

- the profile (:func:`profile_method`): per stage of :class:`evaluation.stage_timer.StageTimer`,
  milliseconds per estimate, on 4096-point observations of ``profile_parts``-part cabinets;
- scaling (:func:`scaling`): median time against the points per observation (one part count) and
  against the part count (one point count), with the fitted log-log slope (time ~ size^slope:
  1 is linear) and the linear fit's milliseconds per unit; each case's time the least of its
  repeats (:func:`best_times`);
- hostile input (:func:`hostile`): the robustness curves' ``combined`` level 1 (20 % outliers and
  10 % random label flips, :mod:`evaluation.perturbations`) against its clean level 0, both made
  from the same clean re-render, as the ratio of the median times (least of the repeats per case).

``artpose profile --out FILE.json`` runs all three (:func:`run_speed`); ``artpose docs benchmarks
--profile FILE.json`` puts the figures and the scaling plot on the benchmarks page.
"""
from __future__ import annotations

import datetime as dt
import json
import logging
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from artpose.observation import atomic_write_text

__all__ = ["speed_split", "refine_pairs", "time_estimates", "best_times", "profile_method", "scaling", "hostile", "run_speed",
           "fit_slope", "METHODS"]

log = logging.getLogger(__name__)

METHODS = ("icp+gtsam", "reaper-fast")
CAMERA = dict(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
AZIMUTH_DEG = (-60.0, 60.0)


def _cabinet(category: str, seed: int, out: Path) -> Path:
    """The data maker's instance factory: category ``cabinet-NN`` is a cabinet of NN parts."""
    from artpose.shapes import make_instance

    return make_instance("cabinet", seed, out, parts=int(category.split("-")[1]))


def speed_split(out: str | Path, parts: Sequence[int], points: int, views: int = 4, seed: int = 0) -> Path:
    """A test split at ``out`` of one cabinet per part count, each seen from ``views`` viewpoints
    with at most ``points`` points (resumable, deterministic). Returns ``out``."""
    from artpose.data import make_split
    from artpose.render import Camera

    make_split(out, categories=[f"cabinet-{p:02d}" for p in parts], instances=1, views=views, seed=seed,
               max_points=points, camera=Camera(**CAMERA), azimuth_range=AZIMUTH_DEG, instance_factory=_cabinet)
    return Path(out)


def refine_pairs(split_dir: str | Path, seed: int = 0) -> list[tuple[Any, Any, Any]]:
    """(case, model, observation with the refine protocol's init) of every test case."""
    from artpose.data import load_split
    from evaluation.protocols import Protocol

    protocol = Protocol("refine", seed=seed)
    out = []
    for case in load_split(split_dir, "test"):
        model, truth = case.load_model(), case.load_ground_truth()
        observation = protocol.prepare(case.id, case.load_observation(), truth.camera_T_link[model.root_link],
                                       model.diagonal)
        out.append((case, model, observation))
    return out


def time_estimates(method: Any, pairs: Sequence[tuple[Any, Any]], rounds: int = 3,
                   warm: bool = True) -> list[float]:
    """Thread CPU seconds of ``method.estimate(model, observation)`` for every (model, observation)
    pair, ``rounds`` times over (after one untimed pass when ``warm``)."""
    if warm:
        for model, observation in pairs:
            method.estimate(model, observation)
    times = []
    for _ in range(rounds):
        for model, observation in pairs:
            start = time.thread_time()
            method.estimate(model, observation)
            times.append(time.thread_time() - start)
    return times


def best_times(method: Any, pairs: Sequence[tuple[Any, Any]], rounds: int = 3) -> list[float]:
    """Per (model, observation) pair the least thread CPU seconds of ``rounds`` timed estimates
    (after a warm-up pass): on a shared machine the least of repeats is the steadiest figure."""
    times = np.asarray(time_estimates(method, pairs, rounds)).reshape(rounds, len(pairs))
    return times.min(axis=0).tolist()


def profile_method(name: str, pairs: Sequence[tuple[Any, Any]], rounds: int = 2) -> dict[str, Any]:
    """Per-stage milliseconds per estimate of method ``name`` (mean over the estimates; "other" is
    what no stage covers), the median and 90th percentile of the whole estimate, the median over
    the cases of each one's least time (``best_median_ms``), and the calls per estimate of each stage. The estimates are timed under the stage timer, whose wrappers add a
    few microseconds per timed call."""
    from artpose.registry import get_method
    from evaluation.stage_timer import StageTimer

    method = get_method(name)
    time_estimates(method, pairs, rounds=0)
    with StageTimer() as timer:
        times = time_estimates(method, pairs, rounds, warm=False)
    n = len(times)
    stages = {k: 1000 * v / n for k, v in sorted(timer.seconds.items(), key=lambda kv: -kv[1])}
    stages["other"] = 1000 * sum(times) / n - sum(stages.values())
    best = np.asarray(times).reshape(rounds, len(pairs)).min(axis=0)
    return {"method": name, "estimates": n, "median_ms": 1000 * float(np.median(times)),
            "best_median_ms": 1000 * float(np.median(best)),
            "mean_ms": 1000 * float(np.mean(times)), "p90_ms": 1000 * float(np.percentile(times, 90)),
            "stages_ms": stages, "calls": {k: v / n for k, v in timer.calls.items()}}


def fit_slope(sizes: Sequence[float], times_ms: Sequence[float]) -> dict[str, float]:
    """Least-squares fits of times against sizes: ``loglog_slope`` (time ~ size^slope; 1 is
    linear growth) and the linear fit's ``ms_per_unit`` and ``intercept_ms``."""
    x, y = np.asarray(sizes, dtype=float), np.asarray(times_ms, dtype=float)
    slope = float(np.polyfit(np.log(x), np.log(y), 1)[0])
    per_unit, intercept = np.polyfit(x, y, 1)
    return {"loglog_slope": slope, "ms_per_unit": float(per_unit), "intercept_ms": float(intercept)}


def _medians(methods: Sequence[str], pairs_of: Callable[[int], list], sizes: Sequence[int],
             rounds: int) -> dict[str, list[float]]:
    from artpose.registry import get_method

    out: dict[str, list[float]] = {m: [] for m in methods}
    for size in sizes:
        pairs = [(model, obs) for _, model, obs in pairs_of(size)]
        for name in methods:
            out[name].append(1000 * float(np.median(best_times(get_method(name), pairs, rounds))))
    return out


def scaling(methods: Sequence[str], root: str | Path, point_counts: Sequence[int], part_counts: Sequence[int],
            parts_at: int = 10, points_at: int = 4096, rounds: int = 2, views: int = 4) -> dict[str, Any]:
    """Median milliseconds per estimate (each case the least of ``rounds`` repeats) against the
    points per observation (``parts_at``-part cabinets) and against the parts (``points_at``
    points), with their fits (:func:`fit_slope`); the splits are made under ``root``."""
    root = Path(root)

    def by_points(n: int) -> list:
        return refine_pairs(speed_split(root / f"points-{n}", [parts_at], n, views))

    def by_parts(p: int) -> list:
        return refine_pairs(speed_split(root / f"parts-{p:02d}", [p], points_at, views))

    points = _medians(methods, by_points, point_counts, rounds)
    parts = _medians(methods, by_parts, part_counts, rounds)
    return {"points": {"sizes": list(point_counts), "parts": parts_at, "median_ms": points,
                       "fit": {m: fit_slope(point_counts, t) for m, t in points.items()}},
            "parts": {"sizes": list(part_counts), "points": points_at, "median_ms": parts,
                      "fit": {m: fit_slope(part_counts, t) for m, t in parts.items()}}}


def hostile(methods: Sequence[str], cases: Sequence[tuple[Any, Any, Any]], rounds: int = 2,
            seed: int = 0) -> dict[str, Any]:
    """Median milliseconds of the clean and the hostile observation (the robustness curves'
    ``combined`` axis, levels 0 and 1) of every case (the least of ``rounds`` repeats), and their
    ratio, per method."""
    from artpose.registry import get_method
    from evaluation.perturbations import Perturbation, clean_render, perturb

    made = {0.0: [], 1.0: []}
    for case, model, _ in cases:
        truth = case.load_ground_truth()
        clean = clean_render(model, truth, seed, case.id)
        for level in made:
            obs = perturb(model, clean, truth, Perturbation("combined", level), seed, case.id, model.diagonal)
            made[level].append((model, obs))
    out: dict[str, Any] = {"perturbation": "combined: 20 % uniform outliers + 10 % random label flips",
                           "points": int(np.median([len(o.points) for _, o in made[0.0]])),
                           "hostile_points": int(np.median([len(o.points) for _, o in made[1.0]]))}
    for name in methods:
        method = get_method(name)
        # clean and hostile interleaved case by case, so the machine's load weighs on both alike
        both = best_times(method, [pair for pairs in zip(made[0.0], made[1.0]) for pair in pairs], rounds)
        clean_ms, hostile_ms = (1000 * float(np.median(both[k::2])) for k in (0, 1))
        out[name] = {"clean_ms": clean_ms, "hostile_ms": hostile_ms, "ratio": hostile_ms / clean_ms}
    return out


def run_speed(out: str | Path, work_dir: str | Path = "runs/speed-objects", methods: Sequence[str] = METHODS,
              profile_parts: Sequence[int] = (6, 10, 15), point_counts: Sequence[int] = (1024, 2048, 4096, 8192, 16384),
              part_counts: Sequence[int] = (2, 4, 6, 8, 10, 12, 15), rounds: int = 3,
              progress: Callable[[str], None] = lambda what: None) -> dict[str, Any]:
    """Profile, scaling and hostile-input figures of ``methods``, written as JSON to ``out``; the
    objects are made (once) under ``work_dir``. Returns the document."""
    from evaluation.environment import describe

    environment = describe()
    work_dir = Path(work_dir)
    progress("profile")
    pairs = refine_pairs(speed_split(work_dir / "profile", profile_parts, 4096))
    doc: dict[str, Any] = {
        "date": dt.datetime.now(dt.timezone.utc).date().isoformat(),
        "cpu": environment["cpu"].get("model") or environment["cpu"].get("machine") or "an unknown CPU",
        "python": environment["python"], "timer": "time.thread_time, one warm process",
        "objects": {"parts": list(profile_parts), "points": 4096, "cases": len(pairs)},
        "profile": {name: profile_method(name, [(m, o) for _, m, o in pairs], rounds) for name in methods}}
    progress("scaling")
    doc["scaling"] = scaling(methods, work_dir, point_counts, part_counts, rounds=rounds)
    progress("hostile input")
    doc["hostile"] = hostile(methods, pairs, rounds)
    atomic_write_text(out, json.dumps(doc, indent=1))
    log.info("wrote %s", out)
    return doc
