"""Peak memory (max RSS) and wall time of an ``artpose estimate`` process on large observations.

For each point count an observation of a built-in model (the instance of the first ``oven`` case
of data/builtin's test split) is written: N points sampled uniformly on the posed surface (seeded,
labelled with their links), 2 diagonals in front of the camera, an init 10 degrees / 2 % of the
diagonal off.
One round runs ``artpose estimate MODEL OBS --method icp+gtsam --output OUT.json`` as its own
process, under a small parent process that reports its child's ``resource.getrusage`` maximum
resident set size; ``extra_info["peak_rss_mb"]`` holds it (MiB; imports included: the 2048-point
row is the floor), the timed figure is the whole process's wall time (imports included).
Above ``artpose.pipeline.MAX_OBSERVED_POINTS`` the CLI voxel-downsamples the cloud with a warning;
``extra_info["downsampled_to"]`` holds the count it kept (None when it kept all).
The smoke run (benchmarks disabled, or ``--quick``) takes the 2048-point row only.

A test rather than a script because the figure is one process's own: every round is a fresh
process, so the peak of one row never leaks into another, and pytest-benchmark stores the peaks
beside the times in its JSON for ``pytest-benchmark compare``.
"""
from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.benchmark(group="estimate process (memory)")

METHOD = "icp+gtsam"
CATEGORY = "oven"
ROUNDS = 1
CLI = [sys.executable, "-c", "from artpose.cli import main; main()"]
PEAK = ("import resource, subprocess, sys\n"
        "code = subprocess.call(sys.argv[1:])\n"
        "print('peak_rss_kib', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\n"
        "sys.exit(code)\n")


def write_observation(model, n: int, path, seed: int = 0) -> None:
    """N labelled points on ``model``'s surface at a seeded configuration, 2 diagonals in front of
    the camera, with an init 10 degrees / 2 % of the diagonal off the true root pose."""
    from artpose.geometry import make_pose, perturb_pose, transform_points
    from artpose.observation import Observation

    rng = np.random.default_rng(seed)
    q = model.sample_configuration(rng)
    camera_T_base = make_pose(None, [0.0, 0.0, 2.0 * model.diagonal])
    points_base, part_index = model.sample_surface(n, seed=seed, q=q)
    names = list(model.link_names)
    labels = np.array([names.index(model.parts[p].frame_link) for p in part_index])
    camera_T_root = camera_T_base @ model.forward_kinematics(q)[model.root_link]
    init = perturb_pose(camera_T_root, rng, np.radians(10.0), 0.02 * model.diagonal)
    Observation(transform_points(camera_T_base, points_base), labels, names, init).save(path)


def peak_rss_run(argv: list[str]) -> tuple[float, str]:
    """Run ``argv`` as a child of a fresh parent process; (its peak RSS in MiB, its stderr)."""
    proc = subprocess.run([sys.executable, "-c", PEAK, *argv], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed:\n{proc.stderr[-2000:]}")
    return float(re.search(r"peak_rss_kib (\d+)", proc.stderr).group(1)) / 1024.0, proc.stderr


@pytest.mark.parametrize("points", [2048, 100_000, 1_000_000])
def test_estimate_process(benchmark, builtin_dir, quick, tmp_path, points):
    from artpose.data import load_split

    if quick and points > 2048:
        pytest.skip("large observations only in a timed run without --quick")
    case = load_split(builtin_dir, split="test", categories=[CATEGORY])[0]
    model = case.load_model()
    observation = tmp_path / f"obs_{points}.npz"
    write_observation(model, points, observation)
    argv = [*CLI, "estimate", str(case.model_path), str(observation), "--method", METHOD,
            "--output", str(tmp_path / "out.json")]

    rss_mb, stderr = benchmark.pedantic(peak_rss_run, args=(argv,), rounds=ROUNDS, iterations=1)
    found = re.search(r"voxel-downsampled per label to (\d+) points", stderr)
    benchmark.extra_info.update(method=METHOD, model=case.instance, points=points, links=len(model.link_names),
                                peak_rss_mb=round(rss_mb, 1), downsampled_to=int(found.group(1)) if found else None)
    assert rss_mb > 0 and (tmp_path / "out.json").is_file()
