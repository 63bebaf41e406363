"""The library side of ``artpose evaluate`` and ``artpose benchmark``: pick cases from a split folder,
run the evaluator, write the report.

Presets of the benchmark: ``default`` (fits 5 minutes on a 2-core machine: a fixed subsample of
test cases per category, spread over instances) and ``full`` (every test case).
"""
from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from artpose.errors import ConfigError

from evaluation.evaluator import EvaluationRun, evaluate
from evaluation.report import Report, write_report

__all__ = ["Preset", "PRESETS", "subsample", "evaluate_split", "run_benchmark", "DEFAULT_DATA"]

log = logging.getLogger(__name__)

DEFAULT_DATA = Path("data/builtin")


@dataclass(frozen=True)
class Preset:
    """``cases_per_category`` None = all test cases; ``worst_k`` pictures per method and protocol;
    ``exclude``: registered methods left out (with the reason, stated in the report)."""

    name: str
    cases_per_category: int | None
    worst_k: int
    exclude: tuple[tuple[str, str], ...] = ()


PRESETS = {
    "default": Preset("default", 3, 1),
    "full": Preset("full", None, 2),
}


def distinct_methods(specs: Sequence[Any]) -> tuple[list[str], list[str]]:
    """Registered names minus aliases, i.e. names whose description says ``(= other registered name)``;
    returns (names, aliases)."""
    import re

    names = {s.name for s in specs}
    aliases = []
    for spec in specs:
        target = re.search(r"\(= ([^)\s]+)\)", spec.description or "")
        if target and target.group(1) in names and target.group(1) != spec.name:
            aliases.append(spec.name)
    return [s.name for s in specs if s.name not in aliases], aliases


def subsample(cases: Sequence[Any], per_category: int | None) -> list[Any]:
    """At most ``per_category`` cases per category, taken round-robin over instances in id order,
    so the choice depends on the split only."""
    if per_category is None:
        return list(cases)
    if isinstance(per_category, bool) or not isinstance(per_category, int) or per_category < 1:
        raise ConfigError(f"cases per category: expected an integer >= 1, got {per_category!r}")
    by_cat: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for case in sorted(cases, key=lambda c: c.id):
        by_cat[case.category][case.instance].append(case)
    chosen = []
    for category in sorted(by_cat):
        queues = [list(v) for _, v in sorted(by_cat[category].items())]
        taken = 0
        while taken < per_category and any(queues):
            for queue in queues:
                if queue and taken < per_category:
                    chosen.append(queue.pop(0))
                    taken += 1
    return chosen


def evaluate_split(split_dir: str | Path, methods: Sequence[str], out_dir: str | Path, *,
                   protocols: Sequence[str] = ("refine",), split: str = "test",
                   categories: Sequence[str] | None = None, per_category: int | None = None,
                   worst_k: int = 2, pictures: bool = True, notes: Sequence[str] = (),
                   **evaluate_options: Any) -> tuple[EvaluationRun, Report]:
    """Load a split, evaluate ``methods`` on it into ``out_dir``, write the report."""
    from artpose.data import load_split

    cases = subsample(load_split(split_dir, split, categories), per_category)
    if not cases:
        raise ConfigError(f"{split_dir}: split {split!r} holds no cases for categories {categories}")
    run = evaluate(cases, methods, out_dir, protocols=protocols, split_dir=str(Path(split_dir).resolve()),
                   **evaluate_options)
    by_protocol: dict[str, list[str]] = defaultdict(list)
    for item in run.skipped:  # "method/protocol"; a method name may hold "/" (a variant's value)
        method, protocol = item.rsplit("/", 1)
        by_protocol[protocol].append(method)
    skipped = {protocol: [f"Not run (no global mode): {', '.join(names)}."] for protocol, names in by_protocol.items()}
    report = write_report(out_dir, run.records, worst_k=worst_k, pictures=pictures, methods_order=list(methods),
                          notes=notes, protocol_notes=skipped)
    return run, report


def run_benchmark(*, preset: str = "default", methods: Sequence[str] | None = None,
                  protocols: Sequence[str] = ("refine", "global"), data_dir: str | Path = DEFAULT_DATA,
                  out_dir: str | Path = "runs/benchmark",
                  on_data_progress: Callable[[int, int, str], None] | None = None,
                  **evaluate_options: Any) -> tuple[EvaluationRun, Report]:
    """Make the built-in benchmark when missing, run every registered method (or ``methods``)
    under ``protocols``, write the report."""
    from artpose.data import MANIFEST, make_split
    from artpose.registry import list_methods

    if preset not in PRESETS:
        raise ConfigError(f"--preset {preset!r}: expected one of {', '.join(PRESETS)}")
    chosen = PRESETS[preset]
    data_dir = Path(data_dir)
    if not (data_dir / MANIFEST).is_file():
        log.info("making the built-in benchmark at %s", data_dir)
        make_split(data_dir, **({"progress": on_data_progress} if on_data_progress else {}))
    per_cat = chosen.cases_per_category
    notes = [f"Preset {chosen.name}: " + ("every test case." if per_cat is None else
                                          f"{per_cat} test cases per category (round-robin over instances).")]
    if methods:
        names = list(methods)
    else:
        names, aliases = distinct_methods(list_methods())
        if aliases:
            notes.append(f"Aliases not run twice: {', '.join(aliases)}.")
        for name, why in chosen.exclude:
            if name in names:
                names.remove(name)
                notes.append(f"Left out of this preset: {name} ({why}); `--preset full` or `--methods {name}` runs it.")
    if not names:
        raise ConfigError("benchmark: no methods are registered (are baselines/ and policies/ installed?)")
    return evaluate_split(data_dir, names, out_dir, protocols=protocols, per_category=per_cat,
                          worst_k=chosen.worst_k, notes=notes, **evaluate_options)
