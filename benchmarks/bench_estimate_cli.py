"""`artpose estimate MODEL OBS1 ... OBSn` in one fresh process: how much of its wall time is spent
outside estimating (interpreter start-up, imports, model loading, the method's construction,
reading the inputs, writing the OUT.json files, the process's end).

One round: one CLI call (a subprocess, one thread) on ``OBSERVATIONS`` observations of the first
bench case (quick: 5), each with its own refine-protocol init (seeded by the case id and the
observation's index), written to ``--output-dir``. ``extra_info``: ``wall_s`` (the call),
``estimate_s`` (the sum of the OUT.json files' ``time_s``) and ``outside_frac`` = 1 - estimate_s /
wall_s. The same measurement by hand::

    python benchmarks/bench_estimate_cli.py [METHOD] [N]
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmark(group="estimate-cli")

OBSERVATIONS = 50
METHODS = ["icp+gtsam", "auto"]
ROOT = Path(__file__).resolve().parents[1]


def write_observations(case, folder: Path, n: int) -> list[Path]:
    """``n`` copies of ``case``'s observation under ``folder``, each with its own refine init."""
    from artpose.observation import Observation
    from evaluation.protocols import Protocol

    model, truth, observation = case.load_model(), case.load_ground_truth(), case.load_observation()
    camera_T_root = truth.camera_T_link[model.root_link]
    paths = []
    for i in range(n):
        init = Protocol("refine").initial_root_pose(f"{case.id}_{i}", camera_T_root, model.diagonal)
        path = folder / f"obs_{i:03d}.npz"
        Observation(observation.points, observation.labels, observation.link_names, init).save(path)
        paths.append(path)
    return paths


def cli_overhead(model_path: Path, observations: list[Path], method: str) -> dict[str, float]:
    """Run `artpose estimate` once on ``observations``; its wall seconds, estimating seconds and the
    fraction outside estimating."""
    with tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
            [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", "from artpose.cli import main; main()", "estimate",
                               str(model_path), *map(str, observations), "--method", method, "--output-dir", out],
                              capture_output=True, text=True, env=env)
        wall = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"artpose estimate failed: {done.stderr.strip()}")
        estimating = sum(json.loads(p.read_text())["time_s"] for p in Path(out).glob("*.json"))
    return {"wall_s": wall, "estimate_s": estimating, "outside_frac": 1.0 - estimating / wall}


@pytest.mark.parametrize("method", METHODS)
def test_estimate_cli_overhead(benchmark, bench_cases, quick, tmp_path, method):
    case = bench_cases[0]
    observations = write_observations(case, tmp_path, 5 if quick else OBSERVATIONS)
    figures = {}

    def call():
        figures.update(cli_overhead(case.model_path, observations, method))

    benchmark.pedantic(call, rounds=1, iterations=1)
    benchmark.extra_info.update(method=method, observations=len(observations), case=case.id, **figures)
    assert 0.0 < figures["estimate_s"] < figures["wall_s"]


if __name__ == "__main__":
    from artpose.data import load_split

    method = sys.argv[1] if len(sys.argv) > 1 else "icp+gtsam"
    n = int(sys.argv[2]) if len(sys.argv) > 2 else OBSERVATIONS
    first = load_split(ROOT / "data" / "builtin", "test")[0]
    with tempfile.TemporaryDirectory() as folder:
        figures = cli_overhead(first.model_path, write_observations(first, Path(folder), n), method)
    print(f"{method}, {n} observations of {first.id}: wall {figures['wall_s']:.2f} s, estimating "
          f"{figures['estimate_s']:.2f} s, outside estimating {100 * figures['outside_frac']:.1f} %")
