"""Smoke runs of the evaluation commands: evaluate, benchmark, show, regress (tiny budgets)."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from _eval_helpers import register_test_methods, tiny_split
from artpose.cli import app


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    register_test_methods()
    return tiny_split(tmp_path_factory)


def _ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.output


def test_evaluate_writes_the_run_folder_and_prints_the_table(split, tmp_path):
    out = tmp_path / "run"
    text = _ok(CliRunner().invoke(app, ["evaluate", str(split), "--methods", "test-init,test-centroid",
                                        "--protocol", "both", "--out", str(out), "--workers", "1", "--worst", "1"]))
    assert "| oven | test-init |" in text and "test-centroid" in text
    for name in ("results.jsonl", "table.md", "table.csv", "summary.json", "report.md", "cdf_refine.png",
                 "cdf_global.png", "accuracy_vs_time.png"):
        assert (out / name).is_file(), name
    assert len((out / "results.jsonl").read_text().splitlines()) == 4 * 2 + 4  # refine x2 methods + global x1
    again = _ok(CliRunner().invoke(app, ["evaluate", str(split), "--methods", "test-init", "--out", str(out),
                                         "--workers", "1", "--worst", "0"]))
    assert "(0 new)" in again


def test_evaluate_reports_bad_input_as_one_error_line(split, tmp_path, capfd):
    from test_bad_input import _assert_one_error_line, _run_main

    # through the real entry point: main() turns the DataError into one stderr line and exit code 2
    code, err = _run_main(["evaluate", str(tmp_path / "nowhere"), "--methods", "test-init",
                           "--out", str(tmp_path / "run")], capfd)
    _assert_one_error_line(code, err, "benchmark folder")
    assert not (tmp_path / "run").exists()


def test_regress_exits_1_on_a_regression(split, tmp_path):
    good, bad, base = tmp_path / "good", tmp_path / "bad", tmp_path / "base.json"
    common = ["--methods", "test-init", "--workers", "1", "--worst", "0"]
    _ok(CliRunner().invoke(app, ["evaluate", str(split), *common, "--out", str(good), "--max-angle-deg", "3"]))
    _ok(CliRunner().invoke(app, ["regress", str(good), "--baseline", str(base), "--update"]))
    written = json.loads(base.read_text())
    assert written["figures"]["refine"]["oven"]["test-init"]["n_cases"] == 2
    assert written["environment"] == json.loads((good / "environment.json").read_text())
    assert "0 regressed" in _ok(CliRunner().invoke(app, ["regress", str(good), "--baseline", str(base)]))
    _ok(CliRunner().invoke(app, ["evaluate", str(split), *common, "--out", str(bad), "--max-angle-deg", "40"]))
    result = CliRunner().invoke(app, ["regress", str(bad), "--baseline", str(base)])
    assert result.exit_code == 1 and "REGRESSED" in result.output


def test_show_draws_an_estimate_and_the_truth(split, tmp_path):
    from artpose.data import load_split

    case = load_split(split)[0]
    truth = case.load_ground_truth()
    est = tmp_path / "est.json"
    est.write_text(json.dumps({"method": "x", "camera_T_link": {k: v.tolist() for k, v in truth.camera_T_link.items()},
                               "joints": truth.joints, "time_s": 0.0}))
    text = _ok(CliRunner().invoke(app, ["show", str(case.model_path), str(case.observation_path), str(est),
                                        "--out", str(tmp_path / "a.png")]))
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG" and "a.png" in text
    _ok(CliRunner().invoke(app, ["show", str(case.model_path), str(case.observation_path), "--out", str(tmp_path / "b.png")]))
    assert (tmp_path / "b.png").is_file()


def test_benchmark_runs_on_an_existing_split_with_chosen_methods(split, tmp_path):
    text = _ok(CliRunner().invoke(app, ["benchmark", "--data", str(split), "--methods", "test-init,test-centroid",
                                        "--out", str(tmp_path / "bench"), "--workers", "1"]))
    assert "## refine" in text and "## global" in text
    assert "Preset default" in (tmp_path / "bench" / "table.md").read_text()


def test_benchmark_makes_the_data_when_missing(split, tmp_path, monkeypatch):
    import artpose.data
    from evaluation.benchmark import run_benchmark

    made = []

    def fake_make_split(out, **kwargs):  # the defaults would take minutes: make the tiny split instead
        made.append(out)
        import shutil

        shutil.copytree(split, out)

    monkeypatch.setattr(artpose.data, "make_split", fake_make_split)
    run, report = run_benchmark(methods=["test-init"], protocols=["refine"], data_dir=tmp_path / "data",
                                out_dir=tmp_path / "bench", workers=1)
    assert made == [tmp_path / "data"] and len(run.records) == 4 and "refine" in report.tables


def _evaluate(split, out, *extra):
    return CliRunner().invoke(app, ["evaluate", str(split), "--out", str(out), "--workers", "1", "--worst", "0", *extra])


def test_evaluate_refuses_a_variant_option_the_method_lacks_before_any_case(split, tmp_path):
    from _eval_helpers import ShiftedInitMethod
    from artpose.errors import ConfigError
    from artpose.registry import register_method

    result = _evaluate(split, tmp_path / "a", "--methods", "test-init,test-shift[bogus=1]")
    assert isinstance(result.exception, ConfigError) and "valid options: shift" in str(result.exception)
    # a factory passing **options on undeclared: built once up front, so its TypeError stops the run too
    register_method("test-kwargs", lambda **options: ShiftedInitMethod(**options), "test-shift by **options (tests)")
    result = _evaluate(split, tmp_path / "b", "--methods", "test-kwargs[bogus=1]")
    assert isinstance(result.exception, ConfigError) and "refused the options 'bogus'" in str(result.exception)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    _ok(_evaluate(split, tmp_path / "c", "--methods", "test-kwargs[shift=0.01]"))
    records = [json.loads(line) for line in (tmp_path / "c" / "results.jsonl").read_text().splitlines()]
    assert len(records) == 4 and all(r["status"] == "ok" for r in records)


@pytest.mark.parametrize("args, expected", [
    (["--seed", "-1"], "seed: expected an integer >= 0"),
    (["--max-trans-frac", "inf"], "max_translation_frac: expected a finite"),
    (["--max-trans-frac", "-0.1"], "max_translation_frac: expected a finite"),
    (["--max-angle-deg", "nan"], "max_angle_deg: expected a number of degrees in [0, 180]"),
    (["--max-angle-deg", "200"], "max_angle_deg: expected a number of degrees in [0, 180]"),
    (["--per-category", "0"], "cases per category: expected an integer >= 1, got 0"),
])
def test_evaluate_refuses_bad_protocol_settings_up_front(split, tmp_path, args, expected):
    from artpose.errors import ConfigError

    result = _evaluate(split, tmp_path / "run", "--methods", "test-init", *args)
    assert isinstance(result.exception, ConfigError) and expected in str(result.exception), result.output
    assert not (tmp_path / "run").exists()  # no run.json holding the bad setting


def test_resuming_a_run_folder_with_corrupt_files_is_a_data_error(split, tmp_path):
    from artpose.errors import DataError

    out = tmp_path / "run"
    _ok(_evaluate(split, out, "--methods", "test-init"))
    results, run_json = out / "results.jsonl", out / "run.json"
    good_results, good_run = results.read_text(), run_json.read_text()
    results.write_text(good_results + '{"method": "test-init", "protoc')  # a torn last line: tolerated
    assert "(0 new)" in _ok(_evaluate(split, out, "--methods", "test-init"))
    for text in ('{"seed": 0, ', "[1, 2]"):
        run_json.write_text(text)
        result = _evaluate(split, out, "--methods", "test-init")
        assert isinstance(result.exception, DataError), result.exception
        assert "run.json: expected" in str(result.exception)
    run_json.write_text(good_run)
    results.write_text(good_results + json.dumps({"protocol": "refine", "case": "x", "status": "ok"}) + "\n")
    result = _evaluate(split, out, "--methods", "test-init")
    assert isinstance(result.exception, DataError), result.exception
    assert "results.jsonl: expected records" in str(result.exception) and "lacks method" in str(result.exception)


@pytest.mark.parametrize("data, expected", [
    ({"camera_T_link": {"base": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}}, "expected a finite 4x4 pose, found shape (3, 3)"),
    ({"camera_T_link": {"base": [[1, 0], [1]]}}, "expected a finite 4x4 pose, found no numeric array"),
    ({"camera_T_link": {"base": [[float("nan")] * 4] * 4}}, "found NaN/inf entries"),
    ({"camera_T_link": [1, 2]}, "maps each link to a 4x4 pose, found list"),
    ([1, 2], "maps each link to a 4x4 pose, found list"),
    ({"camera_T_link": {}, "joints": [0.1]}, "joints: expected a mapping"),
])
def test_show_refuses_a_malformed_estimate_json(split, tmp_path, data, expected):
    from artpose.data import load_split
    from artpose.errors import ArtposeError

    case = load_split(split)[0]
    est = tmp_path / "est.json"
    est.write_text(json.dumps(data))
    result = CliRunner().invoke(app, ["show", str(case.model_path), str(case.observation_path), str(est),
                                      "--out", str(tmp_path / "a.png")])
    assert isinstance(result.exception, ArtposeError) and expected in str(result.exception), result.exception
    assert not (tmp_path / "a.png").exists()


def test_global_up_runs_global_methods_into_its_own_rows_and_records_its_tilt(split, tmp_path):
    """The global-up protocol: only global-mode methods, its own table, its tilt in run.json (added
    to a folder that held only other protocols), and the success-against-time plot of the
    global protocols."""
    out = tmp_path / "run"
    _ok(_evaluate(split, out, "--methods", "test-init,test-centroid", "--protocol", "both"))
    assert "up_tilt_deg" not in json.loads((out / "run.json").read_text())
    text = _ok(_evaluate(split, out, "--methods", "test-init,test-centroid", "--protocol", "all",
                         "--up-tilt-deg", "5"))
    assert "(4 new)" in text  # test-centroid under global-up alone
    assert json.loads((out / "run.json").read_text())["up_tilt_deg"] == 5.0
    table = (out / "table.md").read_text()
    assert "## Protocol: global-up" in table and "tilted by 5.0°" in table
    global_up = table.split("## Protocol: global-up")[1]
    assert "test-centroid" in global_up and "| test-init |" not in global_up
    assert "Not run (no global mode): test-init." in global_up
    assert "5°/5 % (sym) ↑" in table and "rotation error (sym) ↓" in table
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["up_tilt_deg"] == 5.0 and "global-up" in summary["summary"]
    assert (out / "success_vs_time_global.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "cdf_global-up.png").is_file()
    refused = _evaluate(split, out, "--methods", "test-centroid", "--protocol", "global-up", "--up-tilt-deg", "3")
    assert "up_tilt_deg=5.0" in str(refused.exception)  # a resume under another tilt is refused
