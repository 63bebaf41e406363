"""The benchmarks page (``artpose docs benchmarks --out PAGE.md``), rebuilt whole from run folders.

Its parts, each read from a folder or file that a command wrote:

- a header: the commands that regenerate the page, the date of the run and the environment it ran in
  (``environment.json`` of the benchmark run folder);
- the Table-1 analog of the benchmark run, per protocol: an overview (root part over all categories)
  and every category (the tables of :mod:`evaluation.report`), the accuracy-against-time plots (one
  of them part success against median time of every method under the global protocols) and the
  error CDFs (the run's PNGs, copied into the image folder);
- the overview tables of further evaluation run folders (``artpose evaluate``, e.g. with the labels
  withheld), each under the command that remakes it;
- the tracking tables of tracking run folders (``artpose evaluate-track``): per-frame errors of
  tracked sequences against the refine protocol on the same frames, lost tracks, frames per second;
- robustness curves and tables when a robustness run folder (``artpose robustness``) is given;
- a speed table when a pytest-benchmark JSON file (``pytest benchmarks/ --benchmark-only
  --benchmark-json FILE``) is given: per benchmark the median, minimum, mean and standard deviation
  of one call in milliseconds, and the number of rounds;
- a speed profile when a profile JSON file (``artpose profile --out FILE``, :mod:`evaluation.speed`)
  is given: per method the milliseconds per stage of an estimate on real-sized many-part objects,
  the time against points and parts (a plot, with the fitted slopes) and the cost of hostile input.

The page is written atomically; images go to ``img_dir`` (default: ``img/`` beside the page) and are
linked relative to the page.
"""
from __future__ import annotations

import datetime as dt
import json
import logging
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from artpose.errors import DataError
from artpose.observation import atomic_write_bytes, atomic_write_text

from evaluation.environment import read_environment
from evaluation.plots import GLOBAL_SUCCESS_PLOT
from evaluation.protocols import PROTOCOL_GROUPS, protocol_order
from evaluation.regression import load_summary
from evaluation.report import format_table
from evaluation.stats import ALL_CATEGORIES, every_part_success

__all__ = ["write_benchmarks_page", "evaluate_command", "overview_tables", "speed_table", "profile_tables",
           "environment_text", "run_date"]

log = logging.getLogger(__name__)

BENCHMARK_PLOTS = (("accuracy_vs_time.png", "accuracy against time"),
                   (GLOBAL_SUCCESS_PLOT, "part success against median time, global protocols"),
                   ("cdf_refine.png", "error CDFs, refine protocol"),
                   ("cdf_global.png", "error CDFs, global protocol"),
                   ("cdf_global-up.png", "error CDFs, global-up protocol"))
"""PNGs of a benchmark run folder (evaluation.report.write_report), with their captions."""

LEGEND = (
    "Means over the cases; per-part lists are root first, then the children in model part order. "
    "Translation is the distance between estimated and true part centres in metres; joint errors are "
    "degrees (revolute) or metres (prismatic). 5°/5 cm: share of cases whose every part is within 5° and "
    "5 cm; 5°/5 %: the same with 5 % of the object's diagonal (5 cm is a tenth of a pair of scissors and a "
    "twentieth of a dishwasher); 5°/5 % (sym) and rotation error (sym): the same with the rotation error "
    "taken up to the part's self-symmetries (an honest flip of a symmetric part counts as right). Time: the "
    "method's own estimate time per object (model loading excluded), "
    "inside parallel workers: compare times within one table. n: cases (failed cases count against "
    "success, not in the error means).")


def run_date(run_dir: str | Path) -> str:
    """The UTC date (YYYY-MM-DD) a run folder's results were last written: the modification time of
    its newest results file."""
    run_dir = Path(run_dir)
    times = [p.stat().st_mtime for p in (run_dir / "results.jsonl", run_dir / "summary.json") if p.is_file()]
    if not times:
        raise DataError(f"{run_dir}: expected a run folder with results.jsonl or summary.json")
    return dt.datetime.fromtimestamp(max(times), dt.timezone.utc).date().isoformat()


def environment_text(environment: Mapping[str, Any] | None) -> str:
    """One sentence naming Python, the CPU (model, SIMD extensions) and the numerical packages'
    versions of an environment record (evaluation.environment.describe)."""
    if not environment:
        return "The run folder records no environment."
    cpu = environment.get("cpu", {})
    simd = " ".join(cpu.get("simd", [])) or "no SIMD flags read"
    versions = ", ".join(f"{name} {version}" for name, version in sorted(environment.get("packages", {}).items()))
    return (f"Python {environment.get('python', '?')} on {cpu.get('model') or cpu.get('machine') or 'an unknown CPU'} "
            f"({simd}), {environment.get('system', 'unknown system')}; {versions}.")


def _protocols(summary: Mapping[str, Any]) -> list[str]:
    return protocol_order(list(summary))


def overview_tables(summary: Mapping[str, Any]) -> dict[str, str]:
    """Per protocol, the Table-1 analog restricted to the root part over all categories, followed by
    every method's share of cases with every part within 5° and 5 % (:func:`every_part_line`)."""
    return {p: format_table({p: {ALL_CATEGORIES: summary[p][ALL_CATEGORIES]}}, p) + every_part_line(summary, p)
            for p in _protocols(summary) if ALL_CATEGORIES in summary[p]}


def every_part_line(summary: Mapping[str, Any], protocol: str) -> str:
    """One Markdown line: every method's :func:`~evaluation.stats.every_part_success` under ``protocol``."""

    rates = every_part_success(summary, protocol)
    if not rates:
        return ""
    items = ", ".join(f"{m} {rate:.0%} ({round(rate * n)}/{n})" for m, (rate, n) in sorted(rates.items()))
    return f"\nEvery part within 5° and 5 % of the diagonal, all categories: {items}.\n"


def _protocol_notes(run_dir: Path) -> dict[str, list[str]]:
    """The notes a run's table.md states above each protocol's table (init perturbation, preset,
    aliases, methods not run), by protocol."""
    path = run_dir / "table.md"
    notes: dict[str, list[str]] = {}
    current = None
    for line in path.read_text(encoding="utf-8").splitlines() if path.is_file() else []:
        if line.startswith("## Protocol: "):
            current = notes.setdefault(line.removeprefix("## Protocol: ").strip(), [])
        elif current is not None and line.strip() and not line.startswith(("|", "#")):
            current.append(line.strip())
    return notes


def _copy_image(source: Path, img_dir: Path, name: str, page_dir: Path) -> str:
    """Copy ``source`` to ``img_dir/name`` (unless it is that file) and return its link from the page."""
    target = img_dir / name
    if source.resolve() != target.resolve():
        atomic_write_bytes(target, source.read_bytes())
    return Path(os.path.relpath(target, page_dir)).as_posix()


def _record_counts(run_dir: Path) -> str:
    try:
        data = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        return f"{data['n_records']} records, {len(data.get('failures', []))} failed"
    except (OSError, ValueError, KeyError, TypeError):
        return "record count unknown"


def _benchmark_section(run_dir: Path, img_dir: Path, page_dir: Path) -> list[str]:
    summary = load_summary(run_dir)
    notes = _protocol_notes(run_dir)
    lines = ["## Overview: root part, all categories", "", LEGEND, ""]
    for protocol, table in overview_tables(summary).items():
        lines += [f"### Protocol: {protocol}", "", *notes.get(protocol, []), "", table]
    for source, caption in BENCHMARK_PLOTS:
        if (run_dir / source).is_file():
            link = _copy_image(run_dir / source, img_dir, f"benchmark_{source}", page_dir)
            lines += [f"![{caption}]({link})", ""]
    for protocol in _protocols(summary):
        lines += [f"## Every category: protocol {protocol}", "", format_table(summary, protocol)]
    return lines


def _robustness_images(run_dir: Path, axes: Sequence[str], img_dir: Path, page_dir: Path) -> dict[str, str]:
    """Links to the robustness PNG of every axis: the run folder's (copied into ``img_dir``), the one
    already in ``img_dir``, or, when neither exists, drawn again from the run's records."""
    from evaluation.robustness_curves import write_curves

    found = {axis: next((p for p in (run_dir / f"robustness_{axis}.png", img_dir / f"robustness_{axis}.png")
                         if p.is_file()), None) for axis in axes}
    if any(path is None for path in found.values()) and (run_dir / "results.jsonl").is_file():
        from evaluation.run_folder import read_records

        with tempfile.TemporaryDirectory() as scratch:  # write_curves' CSV and summary are not wanted here
            drawn = write_curves(read_records(run_dir / "results.jsonl"), scratch, img_dir)
        found.update({axis: drawn[axis] for axis in axes if axis in drawn and found[axis] is None})
    return {axis: _copy_image(path, img_dir, f"robustness_{axis}.png", page_dir)
            for axis, path in found.items() if path is not None}


def _robustness_section(run_dir: Path, img_dir: Path, page_dir: Path) -> list[str]:
    from evaluation.perturbations import AXES
    from evaluation.robustness_curves import format_tables

    path = run_dir / "summary.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        rows = data["rows"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: expected the summary.json of a robustness run ({exc})") from None
    axes = [a for a in AXES if any(r["axis"] == a for r in rows)]
    lines = ["## Robustness", "",
             f"Robustness run of {run_date(run_dir)}. Part success: the share of parts within 5° and 5 cm; an "
             "estimate that raises counts as a failure. [The robustness page](robustness.md) describes the axes.", ""]
    target = data.get("target") or {}
    if target.get("measured"):
        lines += [f"{target['method']} under 20 % outliers + 10 % label flips keeps {target['ratio']:.1%} of its "
                  f"clean part success ({target['perturbed']:.3f} against {target['clean']:.3f}, "
                  f"{target['cases']} cases).", ""]
    for axis, link in _robustness_images(run_dir, axes, img_dir, page_dir).items():
        lines += [f"![robustness: {axis}]({link})", ""]
    lines.append(format_tables(rows))
    return lines


def speed_table(data: Mapping[str, Any]) -> str:
    """A Markdown table of a pytest-benchmark JSON document: per benchmark (in file order) the median,
    minimum, mean and standard deviation of one call in milliseconds (pytest-benchmark's statistics
    over its rounds), and the number of rounds."""
    lines = ["| benchmark | median (ms) | min (ms) | mean (ms) | std (ms) | rounds |",
             "|---|---:|---:|---:|---:|---:|"]
    for bench in data.get("benchmarks", []):
        stats = bench["stats"]
        ms = [f"{1000 * float(stats[k]):.3f}" for k in ("median", "min", "mean", "stddev")]
        extra = "; ".join(f"{k} {v}" for k, v in sorted((bench.get("extra_info") or {}).items()))
        name = bench.get("fullname") or bench["name"]
        lines.append(f"| `{name}`{f' ({extra})' if extra else ''} | " + " | ".join(ms) + f" | {stats['rounds']} |")
    return "\n".join(lines) + "\n"


def _speed_section(path: Path) -> list[str]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        data["benchmarks"][0]["stats"]["median"]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise DataError(f"{path}: expected a pytest-benchmark JSON file with benchmarks ({exc})") from None
    machine = data.get("machine_info", {})
    cpu = (machine.get("cpu") or {}).get("brand_raw") or machine.get("processor") or "an unknown CPU"
    when = str(data.get("datetime", ""))[:10] or "an unknown date"
    return ["## Speed", "",
            f"pytest-benchmark, {when}, Python {machine.get('python_version', '?')} on {cpu}. Times are per call "
            "of the benchmarked function; `pytest-benchmark compare` compares such files across commits.", "",
            speed_table(data)]


def protocol_option(protocols: Sequence[str]) -> str:
    """The ``--protocol`` value that selects ``protocols``: one name, or a group's name
    (evaluation.protocols.PROTOCOL_GROUPS; the first whose protocols are ``protocols``)."""
    if len(protocols) == 1:
        return protocols[0]
    group = next((name for name, members in PROTOCOL_GROUPS.items() if set(members) == set(protocols)), None)
    return group or ",".join(protocols)


def profile_tables(doc: Mapping[str, Any]) -> list[str]:
    """Markdown lines of a speed profile document (:func:`evaluation.speed.run_speed`): the
    per-stage table, the scaling table with its fits and the hostile-input table."""
    profile = doc["profile"]
    methods = list(profile)
    stages = list(dict.fromkeys(k for row in profile.values() for k in row["stages_ms"]))
    lines = ["| stage (ms per estimate) | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
    for stage in stages:
        lines.append(f"| {stage} | " + " | ".join(f"{profile[m]['stages_ms'].get(stage, 0.0):.1f}" for m in methods) + " |")
    for key, what in (("mean_ms", "mean"), ("median_ms", "median"), ("p90_ms", "p90"),
                      ("best_median_ms", "median of each case's least")):
        if all(key in profile[m] for m in methods):
            lines.append(f"| **whole estimate, {what}** | " + " | ".join(f"**{profile[m][key]:.1f}**" for m in methods) + " |")
    lines.append("")
    for key, unit in (("points", "points"), ("parts", "parts")):
        block = doc["scaling"][key]
        fixed = f"{block['parts']}-part cabinets" if key == "points" else f"{block['points']}-point observations"
        lines += [f"Median ms per estimate against {unit} ({fixed}):", "",
                  f"| method | " + " | ".join(str(s) for s in block["sizes"]) + " | log-log slope | ms per "
                  + ("1k points" if key == "points" else "part") + " |",
                  "|---|" + "---:|" * (len(block["sizes"]) + 2)]
        for name, times in block["median_ms"].items():
            fit = block["fit"][name]
            per = fit["ms_per_unit"] * (1000 if key == "points" else 1)
            lines.append(f"| {name} | " + " | ".join(f"{t:.1f}" for t in times) + f" | {fit['loglog_slope']:.2f} | {per:.2f} |")
        lines.append("")
    hostile = doc["hostile"]
    lines += [f"Hostile input ({hostile['perturbation']}; {hostile['points']} clean points, "
              f"{hostile['hostile_points']} hostile), median ms per estimate:", "",
              "| method | clean | hostile | ratio |", "|---|---:|---:|---:|"]
    lines += [f"| {m} | {hostile[m]['clean_ms']:.1f} | {hostile[m]['hostile_ms']:.1f} | {hostile[m]['ratio']:.2f} |"
              for m in methods if m in hostile]
    return lines + [""]


def _profile_section(path: Path, img_dir: Path, page_dir: Path) -> list[str]:
    from evaluation.plots import plot_speed_scaling

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        doc["profile"], doc["scaling"]["points"], doc["hostile"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: expected a speed profile JSON file of `artpose profile` ({exc})") from None
    objects = doc.get("objects", {})
    link = _copy_image(plot_speed_scaling(doc["scaling"], img_dir / "speed_scaling.png"), img_dir,
                       "speed_scaling.png", page_dir)
    return ["## Speed on real-sized objects", "",
            f"`artpose profile`, {doc.get('date', 'an unknown date')}, Python {doc.get('python', '?')} on "
            f"{doc.get('cpu', 'an unknown CPU')}; {doc.get('timer', '')}. Objects: procedural cabinets "
            f"(`artpose.shapes.cabinet`) of {', '.join(str(p) for p in objects.get('parts', []))} parts, "
            f"{objects.get('points', '?')}-point observations, {objects.get('cases', '?')} cases, refine protocol's "
            "init. A stage's time excludes the stages it calls; other: what no stage covers.", "",
            *profile_tables(doc), f"![speed against points and parts]({link})", ""]


def evaluate_command(run_dir: Path) -> str:
    """The ``artpose evaluate`` command of an evaluation run folder, from its settings (run.json)
    and the methods and protocols its summary holds."""
    settings = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    summary = load_summary(run_dir)
    protocols = _protocols(summary)
    methods = sorted({m for p in protocols for m in summary[p].get(ALL_CATEGORIES, {})})
    split_dir = Path(settings["split_dir"])
    if split_dir.is_absolute() and split_dir.is_relative_to(Path.cwd()):  # as typed from the checkout
        split_dir = split_dir.relative_to(Path.cwd())
    command = (f"artpose evaluate {split_dir} "
               f"--methods {','.join(methods)} --protocol {protocol_option(protocols)}")
    if settings.get("labels", "given") != "given":
        command += f" --labels {settings['labels']}"
    if "global-up" in protocols:
        command += f" --up-tilt-deg {settings.get('up_tilt_deg', 3.0):g}"
    return f"{command} --out {run_dir}"


def _evaluation_section(run_dir: Path) -> list[str]:
    settings = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    withheld = settings.get("labels", "given") != "given"
    notes = _protocol_notes(run_dir)
    lines = [f"## Evaluation: {run_dir.name}" + (" (part labels withheld)" if withheld else ""), "",
             f"`{evaluate_command(run_dir)}` ({_record_counts(run_dir)})", ""]
    for protocol, table in overview_tables(load_summary(run_dir)).items():
        lines += [f"### Protocol: {protocol}", "", *notes.get(protocol, []), "", table]
    return lines


TRACK_LEGEND = (
    "Each sequence is tracked from its first frame's refine-protocol init (the truth perturbed up to 30° and 5 % "
    "of the diagonal), every later frame warm-started from the previous one's root pose and joint states; "
    "`refine` rows estimate every frame alone from its own perturbed init. Errors are means over the frames "
    "(per-part lists root first); all parts: the mean over every part of every frame. Lost: frames whose fit "
    "(median point-to-surface distance) exceeded the limit after the per-frame step; re-init: frames whose "
    "estimate came from the global re-initialisation. Frames/s: frames over the tracker's wall time, one "
    "thread; frames/CPU s: over its CPU time (comparable on a shared machine).")


def _tracking_section(run_dir: Path) -> list[str]:
    from evaluation.tracks import format_track_table, track_command

    path = run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
        summary["settings"]["methods"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: expected the summary.json of a tracking run (`artpose evaluate-track`) ({exc})") from None
    return [f"## Tracking: {run_dir.name}", "", f"`{track_command(summary, run_dir)}` (run of {run_date(run_dir)})", "",
            TRACK_LEGEND, "", format_track_table(summary)]


def default_commands(benchmark_run: Path, out: Path, robustness_run: Path | None, speed_json: Path | None,
                     img_dir: Path | None, evaluation_runs: Sequence[Path] = (),
                     track_runs: Sequence[Path] = (), profile_json: Path | None = None) -> list[str]:
    """The commands that remake the inputs and this page, as stated in its header."""
    docs = f"artpose docs benchmarks --run {benchmark_run}"
    docs += "".join(f" --evaluation {run}" for run in evaluation_runs)
    docs += "".join(f" --track {run}" for run in track_runs)
    docs += f" --robustness {robustness_run}" if robustness_run else ""
    docs += f" --speed {speed_json}" if speed_json else ""
    docs += f" --profile {profile_json}" if profile_json else ""
    docs += f" --img-dir {img_dir}" if img_dir else ""
    protocols = _protocols(load_summary(benchmark_run))
    option = "" if set(protocols) == set(PROTOCOL_GROUPS["all"]) else f" --protocol {protocol_option(protocols)}"
    commands = [f"artpose benchmark{option} --out {benchmark_run}", *(evaluate_command(run) for run in evaluation_runs),
                *(_track_command_of(run) for run in track_runs)]
    if robustness_run:
        commands.append(f"artpose robustness --out {robustness_run}")
    if speed_json:
        commands.append(f"pytest benchmarks/ --benchmark-only --benchmark-json {speed_json}")
    if profile_json:
        commands.append(f"artpose profile --out {profile_json}")
    return commands + [f"{docs} --out {out}"]


def _track_command_of(run_dir: Path) -> str:
    from evaluation.tracks import track_command

    return track_command(json.loads((run_dir / "summary.json").read_text(encoding="utf-8")), run_dir)


def write_benchmarks_page(benchmark_run: str | Path, out: str | Path, robustness_run: str | Path | None = None,
                          speed_json: str | Path | None = None, img_dir: str | Path | None = None,
                          commands: Sequence[str] | None = None, evaluation_runs: Sequence[str | Path] = (),
                          track_runs: Sequence[str | Path] = (), profile_json: str | Path | None = None) -> Path:
    """Write the benchmarks page ``out`` whole from a benchmark run folder (``artpose benchmark``),
    optionally evaluation run folders (``artpose evaluate``), tracking run folders (``artpose
    evaluate-track``), a robustness run folder, a pytest-benchmark JSON file and a speed profile JSON
    file (``artpose profile``); ``commands``: the commands stated in its header (default: those that
    remake it from the given paths). Returns ``out``."""
    benchmark_run, out = Path(benchmark_run), Path(out)
    evaluation_runs = [Path(run) for run in evaluation_runs]
    track_runs = [Path(run) for run in track_runs]
    track_sections = [line for run in track_runs for line in _tracking_section(run)]  # a bad folder: nothing written
    robustness_run = Path(robustness_run) if robustness_run else None
    speed_json = Path(speed_json) if speed_json else None
    profile_json = Path(profile_json) if profile_json else None
    images = Path(img_dir) if img_dir else out.parent / "img"
    images.mkdir(parents=True, exist_ok=True)
    stated = list(commands) if commands else default_commands(benchmark_run, out, robustness_run, speed_json,
                                                                Path(img_dir) if img_dir else None, evaluation_runs,
                                                                track_runs, profile_json)
    lines = ["# Benchmarks", "",
             "This page is generated from run folders; edit the code, not the page. These commands remake it:", "",
             "```", *stated, "```", "",
             f"Benchmark run of {run_date(benchmark_run)} ({_record_counts(benchmark_run)}). Environment: "
             f"{environment_text(read_environment(benchmark_run))}", ""]
    lines += _benchmark_section(benchmark_run, images, out.parent)
    for run in evaluation_runs:
        lines += _evaluation_section(run)
    lines += track_sections
    if robustness_run is not None:
        lines += _robustness_section(robustness_run, images, out.parent)
    if speed_json is not None:
        lines += _speed_section(speed_json)
    if profile_json is not None:
        lines += _profile_section(profile_json, images, out.parent)
    text = "\n".join(lines).rstrip("\n") + "\n"
    atomic_write_text(out, text)
    log.info("wrote %s (%d lines)", out, text.count("\n"))
    return out
