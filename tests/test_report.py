"""Reports: tables agree with the records, plots and worst-case pictures are real PNGs."""
from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from _eval_helpers import make_cases, register_test_methods
from evaluation.evaluator import evaluate
from evaluation.report import category_order, format_table, worst_records, write_report

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(quirks_model, quirks_dir, tmp_path_factory):
    register_test_methods()
    cases = make_cases(quirks_model, quirks_dir, tmp_path_factory.mktemp("cases"), n=3, points=150)
    out = tmp_path_factory.mktemp("run")
    result = evaluate(cases, ["test-init", "test-centroid", "test-raise"], out, protocols=["refine", "global"], workers=1)
    return out, result, write_report(out, result.records, worst_k=1)


def test_table_means_match_the_records(run):
    out, result, report = run
    init = [r for r in result.records if r["method"] == "test-init"]
    mean_root = np.mean([r["parts"][0]["rot_err_deg"] for r in init])
    row = next(line for line in report.tables["refine"].splitlines() if "| test-init |" in line)
    assert row.split("|")[3].strip().startswith(f"{mean_root:.1f}°")
    raise_row = next(line for line in report.tables["refine"].splitlines() if "| test-raise |" in line)
    assert "3 (3 failed)" in raise_row
    assert "test-init" not in report.tables["global"]  # no global mode
    text = (out / "table.md").read_text()
    assert "Protocol: refine" in text and "Protocol: global" in text and "30.0°" in text


def test_summary_and_csv_hold_statistics(run):
    out, result, report = run
    summary = json.loads((out / "summary.json").read_text())
    cell = summary["summary"]["refine"]["quirks"]["test-init"]
    assert cell["n_cases"] == 3 and set(cell["parts"][0]["rot_err_deg"]) >= {"mean", "median", "p90", "p95"}
    assert len(summary["failures"]) == 3 and "always fails" in summary["failures"][0]["error"]
    rows = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    root_rot = [r for r in rows if r["method"] == "test-init" and r["quantity"] == "rot_err_deg"
                and r["index"] == "0" and r["category"] == "quirks" and r["protocol"] == "refine"]
    assert len(root_rot) == 1
    assert float(root_rot[0]["mean"]) == pytest.approx(cell["parts"][0]["rot_err_deg"]["mean"], rel=1e-5)


def test_plots_and_worst_pictures_are_pngs_linked_from_the_report(run):
    out, result, report = run
    for name in ("cdf_refine.png", "cdf_global.png", "accuracy_vs_time.png"):
        assert (out / name).read_bytes()[:8] == PNG
    worst = worst_records(result.records, 1)
    assert set(worst) == {("refine", "test-init"), ("refine", "test-centroid"), ("global", "test-centroid")}
    worst_init = worst[("refine", "test-init")][0]
    assert worst_init["parts"][0]["rot_err_deg"] == max(r["parts"][0]["rot_err_deg"] for r in result.records
                                                        if r["method"] == "test-init")
    md = (out / "report.md").read_text()
    pictures = sorted((out / "worst").glob("*.png"))
    assert len(pictures) == 3
    for picture in pictures:
        assert picture.read_bytes()[:8] == PNG and f"worst/{picture.name}" in md
    assert "## Failures (3)" in md


def test_a_method_that_failed_every_case_shows_zero_success_not_a_dash(run):
    out, result, report = run
    raise_row = next(line for line in report.tables["refine"].splitlines() if "| test-raise |" in line)
    assert raise_row.split("|")[6].strip() == "0%"


def _cdf_tops(monkeypatch, path, records):
    """The last height of every CDF step line drawn for ``records`` (rotation panel first)."""
    import matplotlib.axes

    from evaluation.plots import plot_error_cdfs

    tops, step = [], matplotlib.axes.Axes.step
    monkeypatch.setattr(matplotlib.axes.Axes, "step",
                        lambda self, x, y, *a, **k: tops.append(float(y[-1])) or step(self, x, y, *a, **k))
    assert plot_error_cdfs(records, "refine", path).read_bytes()[:8] == PNG
    monkeypatch.undo()
    return tops


def test_a_failed_case_counts_all_its_parts_in_the_cdf(monkeypatch, quirks_dir, tmp_path):
    part = lambda r: {"index": 0, "rot_err_deg": r, "trans_err_frac": 0.01}  # noqa: E731
    ok = {"protocol": "refine", "method": "m", "status": "ok", "model_path": "a", "parts": [part(1.0), part(2.0), part(3.0)]}
    failed = {"protocol": "refine", "method": "m", "status": "failed", "model_path": "a", "parts": []}
    assert _cdf_tops(monkeypatch, tmp_path / "a.png", [ok, failed]) == [0.5, 0.5]
    # no case of that model was scored: its parts are counted from the model (3 with geometry)
    failed_quirks = {**failed, "model_path": str(quirks_dir)}
    assert _cdf_tops(monkeypatch, tmp_path / "b.png", [ok, failed_quirks]) == [0.5, 0.5]


def test_category_order_follows_the_paper_then_all():
    assert category_order(["zzz", "all", "oven", "eyeglasses"]) == ["eyeglasses", "oven", "zzz", "all"]


def test_table_of_an_empty_protocol_has_only_a_header():
    assert format_table({}, "refine").count("\n") == 2


def test_comparison_table_puts_the_papers_numbers_beside_ours():
    from evaluation.paper import format_comparison, paper_row

    stat = {"mean": 1.25}
    cell = {"n_cases": 1, "n_failed": 0, "parts": [{"rot_err_deg": stat, "trans_err_m": {"mean": 0.02}}],
            "joints": [], "success_rate": {}, "time_s": {"mean": 0.5}}
    text = format_comparison({"refine": {"oven": {"m": cell}, "scissors": {"m": cell}}}, "refine", ["m"])
    oven = next(line for line in text.splitlines() if line.startswith("| oven"))
    assert "1.2°" in oven and "0.020" in oven and "1.6°, 2.2°" in oven and "0.9s" in oven
    assert "ArtImage" in next(line for line in text.splitlines() if line.startswith("| scissors"))
    assert paper_row("no-such")[0] is None


def test_a_worst_picture_of_a_variant_with_a_slash_stays_in_worst(run, tmp_path):
    """A variant value with '/' (a checkpoint path) gives a file name under worst/, not folders."""
    out, result, _ = run
    init = [r for r in result.records if r["method"] == "test-init"]
    renamed = [dict(r, method=m) for r in init for m in ("test-init[checkpoint=runs/a b/c.pt]", "test-init[checkpoint=runs/a_b/c.pt]")]
    write_report(tmp_path, renamed, worst_k=1)
    pictures = sorted(p for p in (tmp_path / "worst").rglob("*") if p.is_file())
    assert [p.parent for p in pictures] == [tmp_path / "worst"] * 2  # the two clean to one name: both kept
    assert all(p.name.startswith("refine__test-init_checkpoint=runs_a_b_c.pt___quirks_") for p in pictures)
