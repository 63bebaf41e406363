"""Faults: an evaluation killed with SIGKILL mid-run and resumed ends with the records
of an uninterrupted run; 1 and 2 worker processes give the same records; a second run on a folder
in use is refused with a clear message (through the CLI); outputs are written whole or not at all.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from _eval_helpers import strip_times, tiny_split
from artpose.errors import OutputError
from evaluation.evaluator import evaluate
from evaluation.run_folder import RESULTS_FILE, read_records

METHODS = ["icp+gtsam", "icp+energy"]
ARTPOSE = Path(sys.executable).with_name("artpose")


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Path:
    return tiny_split(tmp_path_factory)


@pytest.fixture(scope="module")
def cases(split):
    from artpose.data import load_split

    return load_split(split, None)


@pytest.fixture(scope="module")
def reference(cases, split, tmp_path_factory):
    """The uninterrupted run, one worker."""
    return evaluate(cases, METHODS, tmp_path_factory.mktemp("reference") / "run", workers=1, split_dir=str(split))


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_sigkill_mid_run_then_resume_gives_the_uninterrupted_records(cases, split, reference, tmp_path, capfd):
    from artpose import cli

    out = tmp_path / "killed"
    total = len(reference.records)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(ARTPOSE), "evaluate", str(split), "--methods", ",".join(METHODS), "--split", "test",
                             "--out", str(out), "--workers", "1", "--worst", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 120
        while not (out / ".lock").is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert (out / ".lock").is_file(), "the run never took its lock"
        # a second run on the folder in use is refused: one clear line, exit 2, nothing touched
        argv, sys.argv = sys.argv, ["artpose", "evaluate", str(split), "--methods", METHODS[0], "--out", str(out)]
        try:
            with pytest.raises(SystemExit) as exit_info:
                cli.main()
        finally:
            sys.argv = argv
        err = capfd.readouterr().err.strip().splitlines()
        assert exit_info.value.code == 2
        assert len(err) == 1 and err[0].startswith("artpose: error: ") and "no other run is writing" in err[0] \
            and str(proc.pid) in err[0], err
        # kill it once a few records are in, before it is done
        while _lines(out / RESULTS_FILE) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    kept = read_records(out / RESULTS_FILE)
    assert 2 <= len(kept) < total, f"killed with {len(kept)} of {total} records: not mid-run"
    assert (out / ".lock").is_file()  # left behind by the killed run: stale, taken over below
    resumed = evaluate(cases, METHODS, out, workers=1, split_dir=str(split))
    assert resumed.n_new == total - len(kept)
    assert strip_times(resumed.records) == strip_times(reference.records)
    assert not (out / ".lock").exists()


def test_one_and_two_workers_and_a_second_run_give_the_same_records(cases, split, reference, tmp_path):
    two = evaluate(cases, METHODS, tmp_path / "two", workers=2, backend="process", split_dir=str(split))
    again = evaluate(cases, METHODS, tmp_path / "again", workers=1, split_dir=str(split))
    assert strip_times(two.records) == strip_times(reference.records)
    assert strip_times(again.records) == strip_times(reference.records)
    # the files too, line for line in the same order (time fields aside)
    ref_lines = [json.loads(x) for x in (reference.out_dir / RESULTS_FILE).read_text().splitlines()]
    two_lines = [json.loads(x) for x in (tmp_path / "two" / RESULTS_FILE).read_text().splitlines()]
    assert strip_times(ref_lines) == strip_times(two_lines)
    assert all(r["status"] == "ok" for r in reference.records)


def test_atomic_writes_leave_the_old_file_or_the_new_one(tmp_path, monkeypatch):
    """A write that fails before the rename (disk full, a kill) leaves the previous content and no
    temporary file; the estimate and report writers go through atomic_write_*."""
    import artpose.observation as obs_module
    from artpose.errors import OutputError
    from artpose.observation import atomic_write_text
    from artpose.pipeline import Estimate

    target = tmp_path / "out.json"
    atomic_write_text(target, "old")

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(obs_module.os, "replace", fail)
    with pytest.raises(OutputError, match="No space left on device"):
        Estimate("m", {}, {}).save(target)
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    monkeypatch.undo()
    Estimate("m", {}, {}).save(target)
    assert json.loads(target.read_text())["method"] == "m"
    # the permissions a plain open() gives under the umask (not mkstemp's 0600)
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    # every writer of results, reports, curves and checkpoints goes through the atomic helpers
    root = Path(__file__).resolve().parents[1]
    for name in ("evaluation/run_folder.py", "evaluation/report.py", "evaluation/robustness.py",
                 "evaluation/robustness_curves.py",
                 "policies/checkpoint.py", "artpose/pipeline.py"):
        source = (root / name).read_text()
        assert "atomic_write_" in source, name
        assert ".write_text(" not in source and ".write_bytes(" not in source, name

def test_unwritable_run_folder_is_refused(cases, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="expected a folder that can be created"):
        evaluate(cases, METHODS, blocker / "run", workers=1)


def test_robustness_runs_are_deterministic_across_workers(split, tmp_path):
    from evaluation.robustness import run_robustness

    def strip(records):
        return [{k: v for k, v in r.items() if k != "time_s"} for r in records]

    one = run_robustness(split, ["icp+energy"], tmp_path / "one", axes=["combined"], workers=1)
    two = run_robustness(split, ["icp+energy"], tmp_path / "two", axes=["combined"], workers=2)
    assert len(one) == 2 * 2 and all(r["status"] == "ok" for r in one)  # 2 categories x (clean, combined)
    assert strip(one) == strip(two)
    # resuming a finished run adds nothing
    assert strip(run_robustness(split, ["icp+energy"], tmp_path / "one", axes=["combined"])) == strip(one)
