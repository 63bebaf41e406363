"""The evaluator: records, failures, determinism across backends, resume, the run lock."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from _eval_helpers import make_cases, register_test_methods, strip_times
from artpose.errors import ConfigError, MethodNotFoundError, OutputError
from evaluation.evaluator import evaluate
from evaluation.run_folder import RESULTS_FILE, RunLock, read_records


@pytest.fixture(scope="module")
def cases(quirks_model, quirks_dir, tmp_path_factory):
    register_test_methods()
    return make_cases(quirks_model, quirks_dir, tmp_path_factory.mktemp("cases"), n=3, points=150)


def test_records_score_the_method_and_failures_are_recorded(cases, tmp_path):
    run = evaluate(cases, ["test-init", "test-raise"], tmp_path / "run", workers=1)
    assert len(run.records) == 6 and run.n_new == 6
    ok = [r for r in run.records if r["method"] == "test-init"]
    assert all(r["status"] == "ok" for r in ok)
    for rec in ok:  # the init method's root error is exactly the protocol's perturbation
        assert rec["parts"][0]["rot_err_deg"] == pytest.approx(rec["init_rot_err_deg"], abs=1e-6)
        assert 0.0 < rec["init_rot_err_deg"] <= 30.0
        assert rec["time_s"] >= 0.0 and rec["eval_time_s"] >= rec["time_s"]
        assert set(rec["estimate"]["camera_T_link"]) == {"base", "link_0", "link_1_helper", "link_1", "link_2"}
    failed = [r for r in run.records if r["method"] == "test-raise"]
    assert all(r["status"] == "failed" and "test-raise always fails" in r["error"] for r in failed)
    lines = (tmp_path / "run" / RESULTS_FILE).read_text().splitlines()
    assert len(lines) == 6 and all(json.loads(line)["case"] for line in lines)


def test_a_method_named_twice_runs_once(cases, tmp_path):
    """`--methods icp+gtsam,icp+gtsam` runs every case once and counts it once."""
    run = evaluate(cases, ["test-init", "test-init"], tmp_path / "run", workers=1)
    assert run.n_new == len(run.records) == len(cases)


def test_method_variants_carry_their_own_options(cases, tmp_path):
    run = evaluate(cases, ["test-shift", "test-shift[shift=0.25]"], tmp_path / "run", workers=2, method_options={"shift": 0.5})
    by = {(r["method"], r["case"]): r for r in run.records}
    assert {m for m, _ in by} == {"test-shift", "test-shift[shift=0.25]"}
    for case in {c for _, c in by}:
        plain = by[("test-shift", case)]["estimate"]["camera_T_link"]["base"]
        variant = by[("test-shift[shift=0.25]", case)]["estimate"]["camera_T_link"]["base"]
        assert plain[0][3] - variant[0][3] == pytest.approx(0.25)  # the variant's own option wins over method_options
    with pytest.raises(ConfigError, match="key=value"):
        evaluate(cases, ["test-shift[shift]"], tmp_path / "bad", workers=1)
    with pytest.raises(MethodNotFoundError):
        evaluate(cases, ["test-shfit[shift=1]"], tmp_path / "bad2", workers=1)
    assert not (tmp_path / "bad" / RESULTS_FILE).exists()
    from artpose.registry import get_method

    assert get_method("test-shift[shift=0.25]", shift=1.0).shift == 0.25  # artpose.estimate takes variants too
    assert get_method("test-shift", shift=1.0).shift == 1.0


def test_same_seed_same_results_whatever_the_backend(cases, tmp_path):
    serial = evaluate(cases, ["test-init", "test-centroid"], tmp_path / "a", workers=1, seed=3)
    pooled = evaluate(cases, ["test-init", "test-centroid"], tmp_path / "b", workers=2, backend="process", seed=3)
    assert strip_times(serial.records) == strip_times(pooled.records)
    other = evaluate(cases, ["test-init"], tmp_path / "c", workers=1, seed=4)
    # the same (method, case) under the two seeds: another seed draws another perturbation of each case
    by_seed = {seed: {r["case"]: r for r in run.records if r["method"] == "test-init"}
               for seed, run in ((3, serial), (4, other))}
    assert set(by_seed[3]) == set(by_seed[4]) == {c.id for c in cases}
    for case, rec in by_seed[4].items():
        assert rec["seed"] == 4 and by_seed[3][case]["seed"] == 3
        assert rec["init_rot_err_deg"] != by_seed[3][case]["init_rot_err_deg"], case


def test_dask_backend_on_a_loopback_cluster(cases, tmp_path):
    distributed = pytest.importorskip("distributed")
    # threads in this process over loopback TCP: nothing leaves the machine
    with distributed.LocalCluster(n_workers=1, processes=False, protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        run = evaluate(cases, ["test-init"], tmp_path / "d", backend="dask", client=client, seed=3)
    serial = evaluate(cases, ["test-init"], tmp_path / "s", workers=1, seed=3)
    assert strip_times(run.records) == strip_times(serial.records)


def test_dask_worker_processes_get_the_methods_registered_at_run_time(cases, tmp_path):
    """Worker processes of a LocalCluster are not forks: a method registered at run time, which
    passes the up-front check, must reach them too, else every case fails with MethodNotFoundError."""
    distributed = pytest.importorskip("distributed")
    from _eval_helpers import InitMethod
    from artpose.registry import register_method

    class RuntimeInit:  # defined here, so it travels by value (the workers cannot import the tests)
        name = "test-init-runtime"

        def estimate(self, model, observation):
            return InitMethod.estimate(self, model, observation)

    register_method("test-init-runtime", RuntimeInit, "the init, registered at run time (tests)")
    with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        run = evaluate(cases[:2], ["test-init-runtime"], tmp_path / "d", backend="dask", client=client)
    assert [r["status"] for r in run.records] == ["ok", "ok"], [r["error"] for r in run.records]


def test_interrupted_run_resumes_and_loses_nothing(cases, tmp_path):
    full = evaluate(cases, ["test-init", "test-centroid"], tmp_path / "full", workers=1)
    out = tmp_path / "resumed"
    out.mkdir()
    lines = (tmp_path / "full" / RESULTS_FILE).read_text().splitlines(keepends=True)
    # a stop after two records, in the middle of writing the third
    (out / RESULTS_FILE).write_text(lines[0] + lines[3] + lines[1][: len(lines[1]) // 2])
    (out / "run.json").write_text((tmp_path / "full" / "run.json").read_text())
    resumed = evaluate(cases, ["test-init", "test-centroid"], out, workers=1)
    assert resumed.n_new == 4
    assert strip_times(resumed.records) == strip_times(full.records)
    again = evaluate(cases, ["test-init", "test-centroid"], out, workers=1)
    assert again.n_new == 0 and len(read_records(out / RESULTS_FILE)) == 6


def test_resume_refuses_other_settings(cases, tmp_path):
    evaluate(cases[:1], ["test-init"], tmp_path / "r", workers=1, seed=0)
    with pytest.raises(ConfigError, match="seed"):
        evaluate(cases[:1], ["test-init"], tmp_path / "r", workers=1, seed=1)


def test_a_run_reports_its_own_cases_and_splits_do_not_mix(cases, tmp_path):
    """Another split or other categories run into the same folder must not join the run's records
    (its tables would compare methods on different cases), and a case of another split with the
    same id is not done. Records are keyed by split too, and a run's records are its own tasks' (the
    file keeps all)."""
    import dataclasses

    out = tmp_path / "r"
    evaluate(cases[:2], ["test-init"], out, workers=1)
    val = evaluate([dataclasses.replace(c, split="val") for c in cases[:2]], ["test-init"], out, workers=1)
    assert val.n_new == 2 and {r["split"] for r in val.records} == {"val"}
    other = evaluate(cases[2:], ["test-centroid"], out, workers=1)
    assert [(r["method"], r["case"]) for r in other.records] == [("test-centroid", cases[2].id)]
    both = evaluate(cases, ["test-init"], out, workers=1)
    assert both.n_new == 1 and sorted(r["case"] for r in both.records) == sorted(c.id for c in cases)
    assert {(r["method"], r["split"]) for r in both.records} == {("test-init", "test")}
    assert len(read_records(out / RESULTS_FILE)) == 6


def test_lock_refuses_a_second_writer_and_takes_over_a_stale_one(cases, tmp_path):
    out = tmp_path / "locked"
    out.mkdir()
    (out / ".lock").write_text(str(os.getppid()))  # a live process
    with pytest.raises(OutputError, match="holds"):
        evaluate(cases[:1], ["test-init"], out, workers=1)
    child = os.fork()
    if child == 0:
        os._exit(0)
    os.waitpid(child, 0)
    (out / ".lock").write_text(str(child))  # a process that is gone
    run = evaluate(cases[:1], ["test-init"], out, workers=1)
    assert run.n_new == 1 and not (out / ".lock").exists()
    with RunLock(out):
        assert (out / ".lock").read_text() == str(os.getpid())


def test_unknown_methods_and_empty_global_runs_are_refused(cases, tmp_path):
    with pytest.raises(MethodNotFoundError):
        evaluate(cases, ["no-such-method"], tmp_path / "x", workers=1)
    with pytest.raises(ConfigError, match="nothing to run"):
        evaluate(cases, ["test-init"], tmp_path / "y", protocols=["global"], workers=1)
    run = evaluate(cases, ["test-init", "test-centroid"], tmp_path / "z", protocols=["global"], workers=1)
    assert {r["method"] for r in run.records} == {"test-centroid"} and run.skipped == ["test-init/global"]
    assert all("init_rot_err_deg" not in r for r in run.records)


def test_fresh_starts_over_and_retry_failed_reruns_failures(cases, tmp_path):
    out = tmp_path / "f"
    first = evaluate(cases, ["test-init", "test-raise"], out, workers=1)
    assert first.n_new == 6
    retried = evaluate(cases, ["test-init", "test-raise"], out, workers=1, retry_failed=True)
    assert retried.n_new == 3 and len(retried.records) == 6  # the three failures ran again, nothing doubled
    fresh = evaluate(cases, ["test-init"], out, workers=1, fresh=True, seed=5)
    assert fresh.n_new == 3 and len(fresh.records) == 3


def test_subsample_spreads_over_instances_and_aliases_are_found():
    from artpose.registry import MethodSpec
    from evaluation.benchmark import distinct_methods, subsample

    class C:
        def __init__(self, i, cat, inst):
            self.id, self.category, self.instance = f"{cat}_{inst}_{i}", cat, inst

    cases = [C(i, cat, inst) for cat in ("a", "b") for inst in ("x", "y") for i in range(3)]
    picked = subsample(cases, 3)
    assert [c.id for c in picked] == ["a_x_0", "a_y_0", "a_x_1", "b_x_0", "b_y_0", "b_x_1"]
    assert subsample(cases, None) == cases
    specs = [MethodSpec("icp", None, "ICP (= icp+gtsam)"), MethodSpec("icp+gtsam", None, "ICP"),
             MethodSpec("odd", None, "(= not-registered)")]
    assert distinct_methods(specs) == (["icp+gtsam", "odd"], ["icp"])


def test_every_registered_root_name_is_an_alias_of_its_gtsam_row():
    """`icp`, `greedy`, `reaper`, ... are their `+gtsam` rows under a short name (aliases):
    the benchmark and robustness runs must not run them twice."""
    from artpose.registry import list_methods
    from evaluation.benchmark import distinct_methods

    specs = list_methods()
    names = {s.name for s in specs}
    short = {n for n in names if f"{n}+gtsam" in names}
    assert {"icp", "greedy", "reaper", "dense"} <= short
    assert set(distinct_methods(specs)[1]) == short


def test_a_method_that_cannot_be_built_fails_each_case_but_is_built_once(cases, tmp_path):
    from artpose.registry import register_method

    calls = []

    def broken():
        calls.append(1)
        raise RuntimeError("no checkpoint")

    register_method("test-broken", broken, "cannot be built (tests)")
    run = evaluate(cases, ["test-broken"], tmp_path / "b", workers=1)
    assert [r["status"] for r in run.records] == ["failed"] * 3 and len(calls) == 1
    assert all("RuntimeError: no checkpoint" == r["error"] for r in run.records)


def test_the_serial_backend_starts_no_orphan_watch_in_the_callers_process(cases, tmp_path):
    """The watch ends a process whose parent went; in the caller's own process (workers=1) it would
    end the user's program once its launcher exits (nohup, a notebook)."""
    import threading

    evaluate(cases[:1], ["test-init"], tmp_path / "serial", workers=1)
    assert "orphan-watch" not in {t.name for t in threading.enumerate()}


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}
    except OSError:
        return set()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc to find the workers")
def test_workers_end_themselves_when_the_run_is_killed(quirks_dir, tmp_path):
    """After `kill -9` of `artpose evaluate --workers 2`, its two workers do not live on (parent pid 1)
    until their tasks end: they exit soon after being orphaned."""
    import signal
    import subprocess
    import sys
    import time

    script = f"""
import sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
from _eval_helpers import make_cases
from artpose.registry import register_method
from artpose.urdf import load_model
from evaluation.evaluator import evaluate

class Sleeper:
    name = "test-sleep"
    def estimate(self, model, observation):
        time.sleep(120)

register_method("test-sleep", Sleeper, "sleeps (tests)")
cases = make_cases(load_model({str(quirks_dir)!r}), {str(quirks_dir)!r}, __import__("pathlib").Path({str(tmp_path / "cases")!r}), n=2, points=60)
evaluate(cases, ["test-sleep"], {str(tmp_path / "run")!r}, workers=2)
"""
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(_children(parent.pid)) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.1)
        workers = _children(parent.pid)
        assert len(workers) >= 2, "the run did not start its two workers"
        time.sleep(0.5)  # the workers' initializer has run: they are sleeping in their tasks
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [w for w in workers if Path(f"/proc/{w}").exists() and "zombie" not in Path(f"/proc/{w}/status").read_text()]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived the killed run"
