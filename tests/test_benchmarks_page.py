"""The benchmarks page: rebuilt whole from a run folder (tables, plots, environment, date), with
robustness and speed sections when their inputs are given; bad inputs are refused."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from _eval_helpers import register_test_methods, tiny_split
from artpose.cli import app
from artpose.errors import DataError
from evaluation.benchmarks_page import run_date, speed_table, write_benchmarks_page
from evaluation.benchmark import evaluate_split
from evaluation.regression import load_summary
from evaluation.report import format_table
from evaluation.robustness_curves import format_tables

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A benchmark-like run folder: two test methods, both protocols, on a tiny split (2 categories x 2 views)."""
    register_test_methods()
    out = tmp_path_factory.mktemp("run")
    evaluate_split(tiny_split(tmp_path_factory), ["test-init", "test-centroid"], out, protocols=("refine", "global"),
                   worst_k=0, notes=["Preset test: two views per category."], workers=1)
    return out


ROBUSTNESS_ROWS = [
    {"method": "test-init", "axis": "outliers", "level": level, "cases": 2, "failed": 0,
     "part_success_5deg_5cm": success, "part_success_5deg_5pct": success, "rot_err_deg": 1.0,
     "trans_err_m": 0.01, "n_points": 100.0}
    for level, success in ((0.0, 1.0), (0.25, 0.5))]

SPEED = {"datetime": "2026-12-20T10:00:00", "machine_info": {"python_version": "3.11.7", "cpu": {"brand_raw": "Test CPU"}},
         "benchmarks": [{"name": "test_render[sphere20k]", "fullname": "benchmarks/bench_render.py::test_render[sphere20k]",
                         "stats": {"min": 0.0021, "max": 0.004, "mean": 0.0025, "median": 0.00245, "stddev": 0.0001,
                                   "rounds": 60}, "extra_info": {"points": 2048}}]}


def test_page_holds_the_command_date_environment_tables_and_plots(run_dir, tmp_path):
    out = tmp_path / "docs" / "benchmarks.md"
    assert write_benchmarks_page(run_dir, out) == out
    text = out.read_text()
    assert f"artpose docs benchmarks --run {run_dir} --out {out}" in text
    assert f"Benchmark run of {run_date(run_dir)} (12 records, 0 failed)" in text
    assert "Environment: Python " in text and "numpy " in text
    assert "Preset test: two views per category." in text
    summary = load_summary(run_dir)
    for protocol in ("refine", "global"):
        assert format_table(summary, protocol) in text  # the report's own tables, every category
    overview = text.split("## Every category")[0]
    assert "| all (root part) | test-centroid |" in overview and "|  | test-init |" in overview
    assert "| oven |" not in overview and "Not run (no global mode): test-init." in overview
    for name in ("accuracy_vs_time.png", "cdf_refine.png", "cdf_global.png"):
        image = tmp_path / "docs" / "img" / f"benchmark_{name}"
        assert image.read_bytes() == (run_dir / name).read_bytes() and image.read_bytes()[:8] == PNG
        assert f"(img/benchmark_{name})" in text


def test_page_is_replaced_whole_and_the_same_inputs_give_the_same_page(run_dir, tmp_path):
    out = tmp_path / "benchmarks.md"
    out.write_text("# Benchmarks\n\nan appended log of earlier runs\n")
    write_benchmarks_page(run_dir, out, img_dir=tmp_path / "pictures")
    first = out.read_text()
    assert "appended log" not in first and "(pictures/benchmark_cdf_refine.png)" in first
    write_benchmarks_page(run_dir, out, img_dir=tmp_path / "pictures")
    assert out.read_text() == first


def test_robustness_and_speed_sections(run_dir, tmp_path):
    robustness = tmp_path / "robustness"
    robustness.mkdir()
    (robustness / "summary.json").write_text(json.dumps({"rows": ROBUSTNESS_ROWS, "target": {"measured": False}}))
    (robustness / "robustness_outliers.png").write_bytes(PNG + b"curve")
    speed = tmp_path / "speed.json"
    speed.write_text(json.dumps(SPEED))
    out = tmp_path / "docs" / "benchmarks.md"
    write_benchmarks_page(run_dir, out, robustness_run=robustness, speed_json=speed,
                          commands=["artpose benchmark", "artpose docs benchmarks --out docs/benchmarks.md"])
    text = out.read_text()
    assert "```\nartpose benchmark\nartpose docs benchmarks --out docs/benchmarks.md\n```" in text
    assert format_tables(ROBUSTNESS_ROWS) in text
    assert "| test-init | 1.00 | 0.50 |" in text
    assert (tmp_path / "docs" / "img" / "robustness_outliers.png").read_bytes() == PNG + b"curve"
    assert "(img/robustness_outliers.png)" in text
    assert "| `benchmarks/bench_render.py::test_render[sphere20k]` (points 2048) | 2.450 | 2.100 | 2.500 | 0.100 | 60 |" in text
    assert "2026-12-20, Python 3.11.7 on Test CPU" in text


def test_speed_table_lists_every_benchmark_in_milliseconds():
    doc = {"benchmarks": [dict(SPEED["benchmarks"][0], fullname=None, extra_info={}),
                          {"name": "b", "stats": {"min": 1.0, "max": 2.0, "mean": 1.5, "median": 1.25, "stddev": 0.5,
                                                  "rounds": 3}}]}
    lines = speed_table(doc).splitlines()
    assert lines[2] == "| `test_render[sphere20k]` | 2.450 | 2.100 | 2.500 | 0.100 | 60 |"
    assert lines[3] == "| `b` | 1250.000 | 1000.000 | 1500.000 | 500.000 | 3 |"


def test_bad_inputs_are_refused_with_what_was_expected(run_dir, tmp_path):
    with pytest.raises(DataError, match="summary.json"):
        write_benchmarks_page(tmp_path / "missing", tmp_path / "page.md")
    speed = tmp_path / "speed.json"
    speed.write_text(json.dumps({"benchmarks": []}))
    with pytest.raises(DataError, match="pytest-benchmark JSON"):
        write_benchmarks_page(run_dir, tmp_path / "page.md", speed_json=speed)
    robustness = tmp_path / "robustness"
    robustness.mkdir()
    (robustness / "summary.json").write_text("{}")
    with pytest.raises(DataError, match="robustness run"):
        write_benchmarks_page(run_dir, tmp_path / "page.md", robustness_run=robustness)


def test_cli_writes_the_page(run_dir, tmp_path):
    out = tmp_path / "benchmarks.md"
    result = CliRunner().invoke(app, ["docs", "benchmarks", "--run", str(run_dir), "--out", str(out)])
    assert result.exit_code == 0, (result.output, result.exception)
    assert result.output.strip() == str(out)
    assert "## Every category: protocol refine" in out.read_text()


def test_an_evaluation_run_with_labels_withheld_gets_its_section_and_its_command(run_dir, tmp_path_factory, tmp_path):
    unlabelled = tmp_path_factory.mktemp("unlabelled")
    evaluate_split(tiny_split(tmp_path_factory), ["test-init"], unlabelled, protocols=("refine",), worst_k=0, workers=1,
                   labels="none")
    out = tmp_path / "benchmarks.md"
    write_benchmarks_page(run_dir, out, evaluation_runs=[unlabelled])
    text = out.read_text()
    command = f"--methods test-init --protocol refine --labels none --out {unlabelled}"
    assert f"## Evaluation: {unlabelled.name} (part labels withheld)" in text
    assert text.count(command) == 2  # in the header's commands and above its tables
    section = text.split("## Evaluation:")[1]
    assert "| all (root part) | test-init |" in section


def test_page_shows_part_success_against_time_of_the_global_protocols(run_dir, tmp_path):
    from evaluation.plots import part_success_and_time

    out = tmp_path / "benchmarks.md"
    text = write_benchmarks_page(run_dir, out).read_text()
    image = tmp_path / "img" / "benchmark_success_vs_time_global.png"
    assert image.read_bytes()[:8] == PNG and "(img/benchmark_success_vs_time_global.png)" in text
    points = part_success_and_time(load_summary(run_dir), "global")
    assert list(points) == ["test-centroid"]  # test-init has no global mode
    rate, median = points["test-centroid"]
    assert 0.0 <= rate <= 1.0 and median > 0.0
    assert f"artpose benchmark --protocol both --out {run_dir}" in text  # refine and global, not the default all


def test_profile_section_and_its_command(run_dir, tmp_path):
    from test_speed import PROFILE

    profile = tmp_path / "profile.json"
    profile.write_text(json.dumps(PROFILE))
    out = tmp_path / "docs" / "benchmarks.md"
    write_benchmarks_page(run_dir, out, profile_json=profile)
    text = out.read_text()
    assert f"artpose profile --out {profile}" in text and f"--profile {profile} --out {out}" in text
    assert "## Speed on real-sized objects" in text and "| joint solve: association | 12.5 |" in text
    assert "![speed against points and parts](img/speed_scaling.png)" in text
    assert (tmp_path / "docs" / "img" / "speed_scaling.png").read_bytes()[:8] == PNG


def test_every_part_success_pools_the_categories_cells(run_dir):
    from evaluation.benchmarks_page import every_part_line
    from evaluation.stats import every_part_success

    summary = load_summary(run_dir)
    rates = every_part_success(summary, "refine")
    cells = [methods["test-init"] for category, methods in summary["refine"].items() if category != "all"]
    hits = sum(c["success_rate"]["success_5deg_5pct"] * c["n_cases"] for c in cells)
    assert rates["test-init"] == (hits / sum(c["n_cases"] for c in cells), sum(c["n_cases"] for c in cells))
    assert rates["test-init"][1] == summary["refine"]["all"]["test-init"]["n_cases"]
    assert "test-init" not in every_part_success(summary, "global")  # no global mode, no rate
    assert f"test-init {rates['test-init'][0]:.0%}" in every_part_line(summary, "refine")
