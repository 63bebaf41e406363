"""Accuracy regression: the tolerance rules, and the committed check of a real method on a small split."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from _eval_helpers import register_test_methods, tiny_split
from artpose.errors import ConfigError, DataError
from evaluation.benchmark import evaluate_split
from evaluation.regression import BASELINE_DIR, Tolerances, check_run, compare, make_baseline

SMALL_BASELINE = BASELINE_DIR / "test-small.json"
SMALL_METHOD = "icp+gtsam"


def _summary(rot0=2.0, trans0=0.01, joint=3.0, success=0.8, failed=0):
    stat = lambda v: {"mean": v}  # noqa: E731
    cell = {"n_cases": 5, "n_failed": failed,
            "parts": [{"index": 0, "rot_err_deg": stat(rot0), "trans_err_frac": stat(trans0)},
                      {"index": 1, "rot_err_deg": stat(4.0), "trans_err_frac": stat(0.02)}],
            "joints": [{"index": 0, "unit": "deg", "joint_err_deg": stat(joint)}],
            "success_rate": {"success_5deg_5cm": success}}
    return {"refine": {"oven": {"m": cell}, "all": {"m": cell}}}


def test_identical_figures_pass_and_worse_ones_regress():
    base = make_baseline(_summary())
    assert "all" not in base["figures"]["refine"]
    assert compare(_summary(), base).ok
    # 2.0 deg may rise by max(0.5 deg, 25 %) = 0.5 deg
    assert compare(_summary(rot0=2.49), base).ok
    worse = compare(_summary(rot0=2.51), base)
    assert [r.quantity for r in worse.regressions] == ["rot_err_deg[0]"]
    assert "REGRESSED" in worse.format(only_regressions=True)
    assert not compare(_summary(trans0=0.016), base).ok      # 0.01 + max(0.005, 0.0025)
    assert not compare(_summary(joint=3.8), base).ok         # 3.0 + max(0.5, 0.75)
    assert compare(_summary(joint=3.7), base).ok
    assert not compare(_summary(success=0.65), base).ok      # may drop 0.10
    assert not compare(_summary(failed=1), base).ok
    assert compare(_summary(rot0=1.0, success=1.0), base).ok  # better is fine
    assert compare(_summary(rot0=2.6), base, Tolerances(rel=0.5)).ok


def test_cells_missing_from_the_run_are_listed_and_no_overlap_is_an_error():
    base = make_baseline(_summary())
    other = copy.deepcopy(base)
    other["figures"]["refine"]["laptop"] = other["figures"]["refine"]["oven"]
    other["figures"]["refine"]["oven"]["gone"] = other["figures"]["refine"]["oven"]["m"]
    other["figures"]["refine"]["laptop"]["gone"] = other["figures"]["refine"]["oven"]["m"]
    result = compare(_summary(), other)
    assert result.ok and sorted(result.missing) == ["refine/laptop/gone", "refine/laptop/m", "refine/oven/gone"]
    assert "not in the run (not counted): refine/gone (2 cells), refine/m (1 cells)" in result.format()
    strict = compare(_summary(), other, require_all=True)  # a method dropped from the run fails with --require-all
    assert not strict.ok and not strict.regressions
    assert "not in the run (FAILED: --require-all): refine/gone (2 cells)" in strict.format()
    assert compare(_summary(), base, require_all=True).ok
    with pytest.raises(ConfigError):
        compare({"global": {}}, base)


def test_figures_the_run_lacks_regress_with_a_reason():
    base = make_baseline(_summary())
    lacking = _summary(rot0=None, joint=float("nan"))
    del lacking["refine"]["oven"]["m"]["parts"][1]  # a part the run has no statistics of at all
    result = compare(lacking, base)
    assert {r.quantity for r in result.regressions} == {"rot_err_deg[0]", "rot_err_deg[1]", "trans_err_frac[1]",
                                                         "joint_err_deg[0]"}
    text = result.format(only_regressions=True)
    assert "missing in the run" in text and "nan in the run" in text


def test_another_number_of_cases_than_the_baseline_is_an_error():
    base = make_baseline(_summary())
    more = _summary()
    more["refine"]["oven"]["m"]["n_cases"] = 10
    with pytest.raises(DataError, match="number of cases.*refine/oven/m: 10 in the run, 5 in the baseline"):
        compare(more, base)


@pytest.mark.parametrize("content", [None, "{not json", '{"version": 1}', "[1, 2]"],
                         ids=["missing", "invalid", "no-summary", "not-an-object"])
def test_a_missing_or_corrupt_summary_is_a_data_error(tmp_path, content):
    (tmp_path / "base.json").write_text(json.dumps(make_baseline(_summary())))
    if content is not None:
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / "summary.json").write_text(content)
    with pytest.raises(DataError, match="summary"):
        check_run(tmp_path / "run", tmp_path / "base.json")


def test_a_degraded_run_fails_the_check(tmp_path_factory, tmp_path):
    register_test_methods()
    split = tiny_split(tmp_path_factory)
    evaluate_split(split, ["test-init"], tmp_path / "good", workers=1, max_angle_deg=5.0, pictures=False)
    summary = json.loads((tmp_path / "good" / "summary.json").read_text())["summary"]
    (tmp_path / "base.json").write_text(json.dumps(make_baseline(summary)))
    assert check_run(tmp_path / "good", tmp_path / "base.json").ok
    evaluate_split(split, ["test-init"], tmp_path / "bad", workers=1, max_angle_deg=30.0, pictures=False)
    result = check_run(tmp_path / "bad", tmp_path / "base.json")
    assert not result.ok and any(r.quantity == "rot_err_deg[0]" for r in result.regressions)


def test_a_run_records_its_environment_and_regress_names_what_differs_from_the_baselines(tmp_path_factory, tmp_path):
    from evaluation.environment import ENVIRONMENT_FILE, describe, read_environment

    register_test_methods()
    split = tiny_split(tmp_path_factory)
    run = tmp_path / "run"
    evaluate_split(split, ["test-init"], run, workers=1, pictures=False)
    environment = read_environment(run)
    assert environment == describe()
    assert environment["packages"]["numpy"] == np.__version__ and environment["cpu"]["machine"]
    assert json.loads((run / "summary.json").read_text())["environment"] == environment
    assert "Made with Python" in (run / "report.md").read_text()
    summary = json.loads((run / "summary.json").read_text())["summary"]
    same = make_baseline(summary, environment=environment)
    (tmp_path / "same.json").write_text(json.dumps(same))
    result = check_run(run, tmp_path / "same.json")
    assert result.ok and result.environment_changes == [] and "environment differs" not in result.format()
    other = copy.deepcopy(same)
    other["environment"]["packages"]["numpy"] = "1.26.0"
    other["environment"]["cpu"]["simd"] = ["avx2", "avx512f"]
    (tmp_path / "other.json").write_text(json.dumps(other))
    result = check_run(run, tmp_path / "other.json")
    assert result.ok  # reported, not failed
    assert f"numpy: 1.26.0 -> {np.__version__}" in result.environment_changes
    assert any(c.startswith("cpu simd: avx2 avx512f -> ") for c in result.environment_changes)
    assert "environment differs from the baseline's" in result.format()
    # a baseline without an environment record compares without a word on it
    (tmp_path / "old.json").write_text(json.dumps(make_baseline(summary)))
    assert check_run(run, tmp_path / "old.json").environment_changes == []
    # a resume elsewhere keeps the first record and says so
    first = json.loads((run / ENVIRONMENT_FILE).read_text())
    first["packages"]["scipy"] = "0.1"
    (run / ENVIRONMENT_FILE).write_text(json.dumps(first))
    from evaluation.environment import record_environment
    assert record_environment(run) == [f"scipy: 0.1 -> {describe()['packages']['scipy']}"]
    assert read_environment(run)["packages"]["scipy"] == "0.1"


def test_real_method_on_the_small_split_matches_its_committed_baseline(tmp_path_factory, tmp_path):
    """The committed figures of icp+gtsam on the tiny split (regenerate with
    `python tests/test_regress.py` after an intended change)."""
    split = tiny_split(tmp_path_factory)
    evaluate_split(split, [SMALL_METHOD], tmp_path / "run", workers=1, pictures=False)
    result = check_run(tmp_path / "run", SMALL_BASELINE)
    assert result.ok, result.format(only_regressions=True)
    assert len(result.rows) >= 10 and not result.missing


if __name__ == "__main__":  # regenerate the committed small baseline
    import sys
    import tempfile

    from artpose.data import make_split
    from evaluation.regression import save_baseline

    with tempfile.TemporaryDirectory() as tmp:
        split = Path(tmp) / "split"
        make_split(split, ["oven", "dishwasher"], instances=1, views=2, seed=0, max_points=256)
        evaluate_split(split, [SMALL_METHOD], Path(tmp) / "run", workers=1, pictures=False)
        summary = json.loads((Path(tmp) / "run" / "summary.json").read_text())["summary"]
        save_baseline(SMALL_BASELINE, make_baseline(summary, description="icp+gtsam on the tiny test split "
                                                    "(oven, dishwasher; 1 instance x 2 views, 256 points, seed 0)",
                                                    command="python tests/test_regress.py"))
        print(f"wrote {SMALL_BASELINE}", file=sys.stderr)
