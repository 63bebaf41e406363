"""Speed benchmarks of artpose (pytest-benchmark).

Run every benchmark, timed, and keep the figures::

    OMP_NUM_THREADS=1 pytest benchmarks/ --benchmark-only --benchmark-json runs/speed.json

Compare two runs (of two commits, say)::

    pytest benchmarks/ --benchmark-only --benchmark-save=before     # .benchmarks/<machine>/0001_before.json
    git checkout other-commit
    pytest benchmarks/ --benchmark-only --benchmark-compare=0001     # a side-by-side table
    pytest-benchmark compare 0001 0002 --group-by=group --sort=name  # or later, from the stored runs
    pytest-benchmark compare runs/speed-a.json runs/speed-b.json     # files of --benchmark-json work too

Without ``--benchmark-only`` (or ``--benchmark-enable``) the project's ``--benchmark-disable``
holds: ``pytest benchmarks/`` runs every benchmark once on quick inputs, a smoke test.
``--quick`` gives the quick inputs to a timed run too (to try a benchmark out).
``--benchmark-only`` here implies ``--benchmark-enable``, overriding the ``--benchmark-disable`` of
the project's pytest options. ``pytest benchmarks/bench_render.py -k cast`` picks benchmarks as usual.

Inputs are built outside the timing, from the built-in benchmark folder ``data/builtin`` (made by
``artpose data make --out data/builtin``; a benchmark needing it is skipped when it is missing):
one test-split case per category (quick: the first case only), under the evaluator's refine
protocol (evaluation.protocols) unless a benchmark says otherwise. A round is one pass over those
cases, so a figure is seconds per pass; ``extra_info`` of each benchmark holds its sizes (cases,
observed points, links, method). Each file states what one round does and how many rounds it runs.

Figures are wall-clock seconds of one process on a machine others may share: compare runs made on
the same machine, close in time. Accuracy is not measured here: ``artpose evaluate`` / ``artpose
benchmark`` score every method; analyses the evaluator does not cover stay plain scripts
(``benchmarks/accuracy/``, and ``python benchmarks/bench_registration.py`` for root registrars
that are no method). Peak memory is a figure of its own: ``bench_memory.py`` keeps it in
``extra_info["peak_rss_mb"]``.
"""
from __future__ import annotations

import fnmatch
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per process: figures of a shared machine stay comparable

BUILTIN = Path(__file__).resolve().parents[1] / "data" / "builtin"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--quick", action="store_true", default=False,
                     help="benchmarks: quick inputs (one case, small sizes) also when timing; "
                          "the default whenever benchmarks are disabled (a smoke run)")


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    # before pytest-benchmark's own (trylast) configure reads the options
    if config.getoption("benchmark_only", False):
        config.option.benchmark_enable = True


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Module | None:
    """Collect ``bench_*.py`` as test modules (pytest's own patterns take ``test_*.py``), once."""
    if file_path.suffix != ".py" or not file_path.name.startswith("bench_"):
        return None
    if parent.session.isinitpath(file_path) or any(
            fnmatch.fnmatch(file_path.name, pattern) for pattern in parent.config.getini("python_files")):
        return None  # pytest's python plugin collects it already
    return pytest.Module.from_parent(parent, path=file_path)


def benchmarks_disabled(config: pytest.Config) -> bool:
    """Whether this session only smoke-runs the benchmarks (pytest-benchmark's rule)."""
    return bool(config.getoption("benchmark_disable", False) and not config.getoption("benchmark_enable", False))


@pytest.fixture(scope="session")
def quick(pytestconfig: pytest.Config) -> bool:
    """Small inputs: ``--quick``, or a smoke run (benchmarks disabled)."""
    return bool(pytestconfig.getoption("quick") or benchmarks_disabled(pytestconfig))


@pytest.fixture(scope="session")
def builtin_dir() -> Path:
    """The built-in benchmark folder; skips the benchmark when it has not been made."""
    if not (BUILTIN / "manifest.json").is_file():
        pytest.skip(f"{BUILTIN} missing: make it with `artpose data make --out data/builtin` "
                    "(or run `artpose benchmark` once)")
    return BUILTIN


@pytest.fixture(scope="session")
def bench_cases(builtin_dir: Path, quick: bool) -> list:
    """The first test-split case of every category, in manifest order (quick: the first case)."""
    from artpose.data import load_split

    cases, seen = [], set()
    for case in load_split(builtin_dir, split="test"):
        if case.category not in seen:
            seen.add(case.category)
            cases.append(case)
    return cases[:1] if quick else cases


@dataclass(frozen=True)
class Inputs:
    """Cases ready to estimate: each case's model and its observation as the protocol gives it
    (camera frame, metres; with the seeded init under refine, without one under global)."""

    protocol: str
    cases: list
    models: list
    observations: list

    def sizes(self) -> dict[str, Any]:
        """The sizes benchmarks record in ``extra_info``."""
        return {"protocol": self.protocol, "cases": len(self.cases),
                "points": int(sum(len(o.points) for o in self.observations)),
                "links": int(sum(len(m.link_names) for m in self.models)),
                "case_ids": [c.id for c in self.cases]}


@pytest.fixture(scope="session")
def protocol_inputs(bench_cases: list) -> Callable[[str], Inputs]:
    """``protocol_inputs(name)``: the bench cases under the evaluator's protocol ``name`` (seed 0)."""
    from evaluation.protocols import Protocol

    made: dict[str, Inputs] = {}

    def inputs(name: str) -> Inputs:
        if name not in made:
            protocol = Protocol(name, seed=0)
            models, observations = [], []
            for case in bench_cases:
                model, truth = case.load_model(), case.load_ground_truth()
                camera_T_root = truth.camera_T_link[model.root_link]
                observations.append(protocol.prepare(case.id, case.load_observation(), camera_T_root, model.diagonal))
                models.append(model)
            made[name] = Inputs(name, list(bench_cases), models, observations)
        return made[name]

    return inputs


@dataclass(frozen=True)
class RootProblems:
    """Root-part registration problems, as ``evaluation.protocols.root_problems`` yields them: per
    case (case, source points in the root frame, observed root points in the camera frame,
    camera_T_root, object diagonal in metres, refine init[, source unit normals])."""

    items: list[tuple]

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def sizes(self) -> dict[str, Any]:
        """The sizes benchmarks record in ``extra_info``."""
        return {"problems": len(self.items), "source_points": int(sum(len(p[1]) for p in self.items)),
                "target_points": int(sum(len(p[2]) for p in self.items)), "case_ids": [p[0].id for p in self.items]}


@pytest.fixture(scope="session")
def bench_problems(builtin_dir: Path, bench_cases: list) -> Callable[..., RootProblems]:
    """``bench_problems(source_points, with_normals=False)``: the root-part problems of the bench
    cases whose root is seen well enough to register (``evaluation.protocols.root_problems``)."""
    from evaluation.protocols import root_problems as protocol_root_problems

    wanted = {c.id for c in bench_cases}
    made: dict[tuple[int, bool], RootProblems] = {}

    def problems(source_points: int, with_normals: bool = False) -> RootProblems:
        key = (source_points, with_normals)
        if key not in made:
            made[key] = RootProblems([p for p in protocol_root_problems(builtin_dir, "test", source_points,
                                                                        with_normals=with_normals)
                                      if p[0].id in wanted])
        if not made[key].items:
            pytest.skip("no bench case has enough observed root points to register")
        return made[key]

    return problems
