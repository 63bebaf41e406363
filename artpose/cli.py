"""The artpose command line: one typer app. Every command parses its options and calls one library
function; imports happen inside each command so ``artpose --help`` stays fast. An ArtposeError
becomes one line on stderr and exit code 2.

Commands are grouped in sections below, one per package that provides them.
"""
from __future__ import annotations

import logging
import sys
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Iterator, Optional

import typer

# help texts are rich markup: a literal "[" is written "\\["
app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, no_args_is_help=True,
                  help="Articulated-object 6D pose estimation from one partial point cloud.")
data_app = typer.Typer(no_args_is_help=True, help="Make and inspect benchmark splits.")
app.add_typer(data_app, name="data")


# ---------------------------------------------------------------- choices of the options
def _choices(name: str, values: tuple[str, ...], doc: str) -> type[Enum]:
    """A choice-typed option's type: a str Enum whose members are named as their values, so the
    parser refuses any other value with the list of these."""
    choices = Enum(name, {value: value for value in values}, type=str, module=__name__)
    choices.__doc__ = doc
    return choices


# the library's own names (evaluation.protocols.PROTOCOLS, evaluation.evaluator.BACKENDS,
# artpose.data.SPLITS, evaluation.benchmark.PRESETS), written out so that `artpose --help` imports none
# of those modules; the library functions take the plain strings (`.value`)
_SPLITS = ("train", "val", "test")
Protocol = _choices("Protocol", ("refine", "global", "global-up", "both", "all"),
                    "Evaluation protocol: refine (from a perturbed ground-truth pose), global (from scratch), "
                    "global-up (from scratch, given a tilted up direction), both (refine and global) or all.")
Labels = _choices("Labels", ("given", "none"), "Evaluation: give the methods the points' part labels, or withhold them.")
Backend = _choices("Backend", ("process", "serial", "dask"), "Where the evaluator runs its cases.")
Split = _choices("Split", _SPLITS, "A benchmark split.")
SplitOrAll = _choices("SplitOrAll", (*_SPLITS, "all"), "A benchmark split, or all of them.")
Preset = _choices("Preset", ("default", "full"), "The built-in benchmark's presets.")


# ---------------------------------------------------------------- progress bars
class _Bar:
    """A tqdm bar (stderr) made on its first update, so that a run refused before its first step
    prints none; see :func:`_progress`."""

    def __init__(self, desc: str, unit: str, min_total: int, options: dict) -> None:
        self.desc, self.unit, self.min_total, self.options = desc, unit, min_total, options
        self.bar = None

    def __call__(self, done: int, total: int, postfix: Optional[str] = None) -> None:
        """``done`` of ``total`` steps are done; ``postfix`` is shown after the counts."""
        if self.bar is None:
            if total < self.min_total:
                return
            from tqdm import tqdm

            # the step just reported counts towards the rate
            self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, initial=max(done - 1, 0), **self.options)
        if postfix is not None:
            self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.update(done - self.bar.n)

    def step(self, postfix: Optional[str] = None) -> None:
        """One more step is done (nothing before the bar is made by a first call)."""
        if self.bar is not None:
            self(self.bar.n + 1, self.bar.total, postfix)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@contextmanager
def _progress(desc: str, unit: str = "it", *, min_total: int = 0, leave: bool = False,
              disable: Optional[bool] = False, **options) -> Iterator[_Bar]:
    """A progress callback for a library function: ``bar(done, total, postfix=None)`` shows ``done`` of
    ``total`` steps (``unit``: what a step is), ``bar.step(postfix=None)`` one more. The tqdm bar is
    made on the first call, and only when ``total >= min_total``; it is closed when the block is left,
    and cleared from the terminal unless ``leave``. ``disable=None`` draws it only when stderr is a
    terminal; other keyword arguments go to tqdm."""
    bar = _Bar(desc, unit, min_total, dict(leave=leave, disable=disable, **options))
    try:
        yield bar
    finally:
        bar.close()


# ---------------------------------------------------------------- the root options
def _print_version(value: bool) -> None:
    if value:
        from artpose import __version__

        typer.echo(f"artpose {__version__}")
        raise typer.Exit()


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log at INFO level."),
          version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


# ---------------------------------------------------------------- methods and estimate (artpose.pipeline)
@app.command("methods")
def methods_cmd(
    name: Optional[str] = typer.Argument(None, help="A method: print its whole configuration (every field's value, default and meaning)."),
    set_fields: Optional[list[str]] = typer.Option(None, "--set", help="KEY=VALUE override (dotted key, e.g. registrar.polish=5; repeatable), shown applied."),
) -> None:
    """List the registered methods, one line each; or print one method's configuration."""
    from artpose.registry import list_methods

    if name is None:
        for spec in list_methods():
            mode = "refine+global" if spec.global_mode else "refine"
            typer.echo(f"{spec.name:<28} [{mode}] {spec.description}")
        return
    from artpose.configuration import describe, parse_assignments
    from artpose.methods import method_config
    from artpose.registry import method_spec

    spec = method_spec(name)
    typer.echo(f"{spec.name}: {spec.description}\n")
    typer.echo(describe(method_config(name, parse_assignments(set_fields or []))))


# ---- estimate (artpose.pipeline)
@app.command("estimate")
def estimate_cmd(
    model: Path = typer.Argument(..., help="A .urdf file or a PartNet-Mobility folder (its mobility.urdf)."),
    observations: list[Path] = typer.Argument(..., metavar="INPUT...", help="Observation .npz files (points, labels, link_names, optional init_root_pose), point cloud files (.ply, .pcd, .xyz, .pts; camera frame, metres) or depth images (16-bit .png in millimetres, .npy in metres)."),
    method: str = typer.Option("auto", "--method", "-m", help="A registered method (`artpose methods`); auto: reaper-fast from an init, search+reaper-fast without one."),
    set_fields: Optional[list[str]] = typer.Option(None, "--set", help="KEY=VALUE override of the method's configuration (dotted key, e.g. registrar.polish=5; repeatable; `artpose methods NAME` lists the keys)."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="OUT.json for one observation."),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="Write DIR/<obs stem>.json per observation."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help="Depth images: the camera's fx,fy,cx,cy (pixels), or a JSON file with fx, fy, cx, cy (or K)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="Depth images: an object mask (.png or .npy of the depth image's size; nonzero = object)."),
    labels: Optional[Path] = typer.Option(None, "--labels", help="Per-point link indices into the model's link names: an .npy (one per point, in the points' order) or, for a depth image, a label image of its size (.png or .npy)."),
    init: Optional[Path] = typer.Option(None, "--init", help="A guess of camera_T_<root link>: a rigid 4x4 as .npy or JSON (a list of lists, or {\"init_root_pose\": ...})."),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="Depth images: metres per depth unit (default 0.001 for .png, 1 for .npy)."),
    up: Optional[str] = typer.Option(None, "--up", help="The direction against gravity in the camera frame, X,Y,Z (normalised); gravity-aware methods search about it."),
    model_up: Optional[str] = typer.Option(None, "--model-up", help="The model's own up axis in its root-link frame, X,Y,Z (default 0,0,1)."),
) -> None:
    """Estimate every link's pose and every joint state; JSON to OUT.json, DIR/, or stdout (one
    indented object for one observation, one compact line per observation for several).
    --intrinsics, --mask, --labels, --init, --depth-scale, --up and --model-up apply to every INPUT."""
    import json

    from artpose.configuration import parse_assignments
    from artpose.pipeline import estimate_files

    _fast_exit()
    overrides = parse_assignments(set_fields or [])
    # only for several observations and only on a terminal, so a captured stderr holds nothing but the final lines
    with _progress("estimate", "obs", min_total=2, disable=None) as bar:
        results = estimate_files(model, observations, method, output, output_dir, progress=bar, intrinsics=intrinsics,
                                 mask=mask, labels=labels, init=init, depth_scale=depth_scale, up=up,
                                 model_up=model_up, **overrides)
    if output is None and output_dir is None:
        for _, result in results:
            typer.echo(json.dumps(result.to_json(), indent=1 if len(results) == 1 else None))
    else:
        for path, result in results:
            typer.echo(f"{path}: {result.method} {result.time_s * 1000:.1f} ms", err=True)


# ---- track (artpose.tracking)
@app.command("track")
def track_cmd(
    model: Path = typer.Argument(..., help="A .urdf file or a PartNet-Mobility folder (its mobility.urdf)."),
    frames: list[Path] = typer.Argument(..., metavar="FRAMES...", help="Observation files in order (.npz, point cloud files), or a sequence folder (its *.npz sorted by name, e.g. one made by `artpose data make --sequences`)."),
    method: str = typer.Option("icp+gtsam", "--method", "-m", help="The per-frame refine method, warm-started from the previous frame (default icp+gtsam with small budgets: `artpose.tracking.FRAME_OVERRIDES`)."),
    set_fields: Optional[list[str]] = typer.Option(None, "--set", help="KEY=VALUE override of the per-frame method's configuration (dotted key; repeatable)."),
    reinit: str = typer.Option("auto", "--reinit", help="The global method that re-initialises a lost track (and starts one without --init)."),
    init: Optional[Path] = typer.Option(None, "--init", help="camera_T_<root link> of the first frame: a rigid 4x4 as .npy or JSON (default: the re-initialisation method)."),
    lost_residual: float = typer.Option(0.007, "--lost-residual", help="A frame whose median point-to-surface distance exceeds this fraction of the object diagonal counts as lost."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="One tracks file (JSON: every frame's OUT.json, lost and re-initialised counts, frames per second)."),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="Write DIR/<frame stem>.json per frame (the estimate contract's OUT.json with a track entry)."),
) -> None:
    """Track an object over frames: each frame estimated from the previous one's root pose and
    joint states, re-initialised by a global method when the fit says the track is lost. JSON to
    the tracks file, DIR/, or stdout; written whole or not at all."""
    import json

    from artpose.configuration import parse_assignments
    from artpose.tracking import track_files

    _fast_exit()
    overrides = parse_assignments(set_fields or [])
    with _progress("track", "frame", min_total=2, disable=None) as bar:
        summary = track_files(model, frames, method, overrides, reinit, init, output, output_dir, progress=bar,
                              lost_residual=lost_residual)
    if output is None and output_dir is None:
        typer.echo(json.dumps(summary, indent=1))
    fps = f"{summary['fps']:.1f}" if summary["fps"] else "-"
    typer.echo(f"{summary['n_frames']} frames, {summary['lost_frames']} lost, {summary['reinitialised_frames']} "
               f"re-initialised, {fps} frames/s", err=True)


# ---- data (artpose.data, artpose.render)
@data_app.command("make", context_settings={"allow_extra_args": True})
def data_make_cmd(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="Folder to write the benchmark into (resumed when unfinished)."),
    models: Optional[list[Path]] = typer.Option(None, "--models", help="Your own objects instead of procedural ones: PartNet-Mobility folders, .urdf files or folders of them (--models A B C)."),
    split_file: Optional[Path] = typer.Option(None, "--split-file", help="With --models: JSON split -> list of folder names (default: split by the seed)."),
    categories: Optional[list[str]] = typer.Option(None, "--categories", help="Categories (repeat or comma-separate); default all."),
    instances: int = typer.Option(8, "--instances", help="Instances per category (split train/val/test by instance)."),
    views: int = typer.Option(3, "--views", help="Views per instance, each at its own joint state."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed writes the same bytes."),
    max_points: int = typer.Option(2048, "--max-points", help="Points per observation at most."),
    depth_noise_diag: float = typer.Option(0.002, "--depth-noise-diag", help="Depth noise std as a fraction of the object's diagonal (the built-in benchmark's)."),
    depth_noise_m: float = typer.Option(0.0, "--depth-noise-m", help="Metric depth noise: a constant std in metres, added to the relative one."),
    depth_noise_z2: float = typer.Option(0.0, "--depth-noise-z2", help="Metric depth noise growing with depth: std += this x z^2 (z in metres), as depth cameras'."),
    sequences: Optional[int] = typer.Option(None, "--sequences", help="Sequences per instance instead of views: trajectories of a smoothly moving camera and joints, rendered frame by frame (docs/tracking.md)."),
    frames: int = typer.Option(30, "--frames", help="With --sequences: frames per sequence."),
) -> None:
    """Generate a benchmark split folder: models, observations, ground truth and a manifest
    (with --sequences: sequences of frames instead of views)."""
    from dataclasses import replace

    from artpose.data import make_split
    from artpose.errors import ConfigError
    from artpose.model_split import make_model_split
    from artpose.render import RenderNoise

    extra = [Path(arg) for arg in ctx.args]
    if extra and not models:
        raise ConfigError(f"unexpected arguments {ctx.args}: expected options only (model paths follow --models)")
    if models and categories:
        raise ConfigError("--categories: expected either --models (your objects) or --categories (procedural ones)")
    if split_file is not None and not models:
        raise ConfigError("--split-file: expected --models too (it splits your objects)")
    names = [c.strip() for text in categories for c in text.split(",") if c.strip()] if categories else None
    with _progress("data make", "case") as bar:
        noise = replace(RenderNoise.default(), depth_sigma_diag=depth_noise_diag, depth_sigma_m=depth_noise_m,
                        depth_sigma_z2=depth_noise_z2)
        on_case = lambda done, total, case_id: bar(done, total)  # noqa: E731
        if sequences is not None:
            from artpose.sequences import SequenceMotion, make_sequences

            if models:
                raise ConfigError("--sequences: expected procedural categories (with --models, views only)")
            manifest = make_sequences(out, names, instances, sequences, seed, motion=SequenceMotion(frames=frames),
                                      max_points=max_points, noise=noise, progress=on_case)
        elif models:
            manifest = make_model_split(out, [*models, *extra], views, seed, split_file, max_points=max_points,
                                        noise=noise, progress=on_case)
        else:
            manifest = make_split(out, names, instances, views, seed, max_points=max_points, noise=noise,
                                  progress=on_case)
    splits = {s: sum(c["split"] == s for c in manifest["cases"]) for s in ("train", "val", "test")}
    held = f"{len(manifest['sequences'])} sequences, " if "sequences" in manifest else ""
    typer.echo(f"{out}: {held}{len(manifest['cases'])} cases ({', '.join(f'{k} {v}' for k, v in splits.items())}) "
               f"of {len(manifest['config']['categories'])} categories")


@data_app.command("show")
def data_show_cmd(
    directory: Path = typer.Argument(..., help="A benchmark folder made by `artpose data make`."),
    split: SplitOrAll = typer.Option(SplitOrAll.test, "--split", help="The split to summarise, or all."),
    case: Optional[str] = typer.Option(None, "--case", help="Case id to preview (default: the split's first)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Preview PNG (default: DIR/preview.png)."),
) -> None:
    """Summarise a split (categories, parts, points per part, occlusion) and write a PNG preview."""
    from artpose.data import format_summary, load_split, summarise_split, write_preview
    from artpose.errors import DataError

    which = None if split is SplitOrAll.all else split.value
    typer.echo(format_summary(summarise_split(directory, which)))
    cases = load_split(directory, which)
    chosen = next((c for c in cases if c.id == case), None) if case else cases[0]
    if chosen is None:
        raise DataError(f"--case {case!r}: expected a case id of split {split.value!r}, e.g. {cases[0].id!r}")
    typer.echo(f"preview of {chosen.id}: {write_preview(chosen, out or Path(directory) / 'preview.png')}")


# ---- evaluation (evaluation.evaluator, evaluation.report, evaluation.regression, evaluation.show)
def _eval_methods(text: Optional[str]) -> Optional[list[str]]:
    return [m.strip() for m in text.split(",") if m.strip()] if text else None


def _record_postfix(record: dict) -> str:
    return f"{record['method']} {record['case']}"


def _eval_threads() -> None:
    # one numerical thread per worker process: set before numpy & co. are loaded
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


@app.command("evaluate")
def evaluate_cmd(
    split_dir: Path = typer.Argument(..., help="A benchmark folder (manifest.json), e.g. data/builtin."),
    methods: str = typer.Option(..., "--methods", help="Comma-separated method names (`artpose methods`), or variants NAME\\[key=value;...], e.g. reaper\\[ensemble=3]."),
    protocol: Protocol = typer.Option(Protocol.refine, "--protocol", help="Refine from a perturbed pose, global from scratch, global-up from scratch given the up direction tilted by --up-tilt-deg, both (refine and global) or all."),
    name: Optional[str] = typer.Option(None, "--name", help="Run name: writes runs/NAME (default: the split folder's name)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run folder (overrides --name)."),
    split: Split = typer.Option(Split.test, "--split", help="The split to evaluate."),
    categories: Optional[str] = typer.Option(None, "--categories", help="Comma-separated categories (default all)."),
    per_category: Optional[int] = typer.Option(None, "--per-category", help="At most N cases per category."),
    seed: int = typer.Option(0, "--seed", help="Seed of the refine protocol's perturbations and the global-up tilts."),
    max_angle_deg: float = typer.Option(30.0, "--max-angle-deg", help="Refine: largest initial rotation error (deg)."),
    max_trans_frac: float = typer.Option(0.05, "--max-trans-frac", help="Refine: largest initial translation error (fraction of the diagonal)."),
    up_tilt_deg: float = typer.Option(3.0, "--up-tilt-deg", help="Global-up: the error of the up direction given to the methods (deg)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: number of cores)."),
    backend: Backend = typer.Option(Backend.process, "--backend", help="Worker processes here, this process alone, or a dask cluster."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="dask: scheduler address (default: a local cluster)."),
    worst: int = typer.Option(2, "--worst", help="Pictures of the N worst cases per method and protocol (0: none)."),
    fresh: bool = typer.Option(False, "--fresh", help="Start over instead of resuming the run folder."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="When resuming, run failed cases again."),
    labels: Labels = typer.Option(Labels.given, "--labels", help="Give the methods the points' part labels, or withhold them (the methods label the points; records gain point_accuracy)."),
) -> None:
    """Run methods over a split under a protocol; write runs/NAME (results.jsonl, table.md/.csv, summary.json, plots)."""
    _eval_threads()
    from evaluation.benchmark import evaluate_split
    from evaluation.protocols import parse_protocols

    out_dir = out or Path("runs") / (name or Path(split_dir).resolve().name)
    # the bar is made when the run starts, so a refused run prints nothing but its error line
    with _progress("evaluate", "case") as bar:
        run, report = evaluate_split(split_dir, _eval_methods(methods) or [], out_dir,
                                     protocols=parse_protocols(protocol.value), split=split.value,
                                     categories=_eval_methods(categories), per_category=per_category,
                                     worst_k=worst, seed=seed, max_angle_deg=max_angle_deg,
                                     max_translation_frac=max_trans_frac, workers=workers, backend=backend.value,
                                     scheduler=scheduler, fresh=fresh, retry_failed=retry_failed,
                                     labels=labels.value, up_tilt_deg=up_tilt_deg,
                                     on_start=lambda total: bar(0, total),
                                     on_record=lambda record: bar.step(_record_postfix(record)))
    for table in report.tables.values():
        typer.echo(table)
    typer.echo(f"{out_dir}: {len(run.records)} results ({run.n_new} new) in {run.wall_s:.1f} s; report {out_dir / 'report.md'}")


@app.command("evaluate-track")
def evaluate_track_cmd(
    split_dir: Path = typer.Argument(..., help="A sequence folder (`artpose data make --sequences N`)."),
    methods: str = typer.Option("icp+gtsam", "--methods", help="Comma-separated per-frame methods or variants NAME\\[key=value;...] (icp+gtsam: with the tracker's small budgets)."),
    refine: Optional[str] = typer.Option(None, "--refine", help="Also estimate every frame alone with this method under the refine protocol (the reference)."),
    reinit: str = typer.Option("auto", "--reinit", help="The global method that re-initialises a lost track."),
    out: Path = typer.Option(Path("runs/track"), "--out", help="Run folder: tracks.jsonl, summary.json, table.md (resumed)."),
    split: Split = typer.Option(Split.test, "--split", help="The split whose sequences are tracked."),
    categories: Optional[str] = typer.Option(None, "--categories", help="Comma-separated categories (default all)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first frame's (and the refine frames') perturbed init."),
    lost_residual: float = typer.Option(0.007, "--lost-residual", help="Lost: median point-to-surface distance above this fraction of the diagonal."),
    fresh: bool = typer.Option(False, "--fresh", help="Start over instead of resuming the run folder."),
) -> None:
    """Track every sequence of a split, score every frame; per-frame errors, lost tracks, frames per second."""
    _eval_threads()
    from evaluation.tracks import evaluate_tracks

    with _progress("evaluate-track", "sequence") as bar:
        run = evaluate_tracks(split_dir, _eval_methods(methods) or [], out, split=split.value,
                              categories=_eval_methods(categories), refine=refine, reinit=reinit, seed=seed,
                              lost_residual=lost_residual, fresh=fresh, on_start=lambda total: bar(0, total),
                              on_record=lambda record: bar.step(f"{record['method']} {record['sequence']}"))
    typer.echo(run.table)
    typer.echo(f"{out}: {len(run.records)} records ({run.n_new} new); table {out / 'table.md'}")


@app.command("benchmark")
def benchmark_cmd(
    preset: Preset = typer.Option(Preset.default, "--preset", help="default (3 test cases per category, about 1 min on 2 cores) or full (every test case)."),
    methods: Optional[str] = typer.Option(None, "--methods", help="Comma-separated methods or variants NAME\\[key=value;...] (default: every registered one)."),
    protocol: Protocol = typer.Option(Protocol.all, "--protocol", help="Refine from a perturbed pose, global from scratch, global-up from scratch given the up direction tilted by --up-tilt-deg, both (refine and global) or all three."),
    data: Path = typer.Option(Path("data/builtin"), "--data", help="Benchmark folder; made with defaults when missing."),
    out: Path = typer.Option(Path("runs/benchmark"), "--out", help="Run folder (resumed when it holds a run)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: number of cores)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the refine protocol's perturbations and the global-up tilts."),
    up_tilt_deg: float = typer.Option(3.0, "--up-tilt-deg", help="Global-up: the error of the up direction given to the methods (deg)."),
    fresh: bool = typer.Option(False, "--fresh", help="Start over instead of resuming the run folder."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="When resuming, run failed cases again."),
) -> None:
    """The built-in benchmark (Table 1 analog): make data/builtin if missing, run every method, print the table."""
    _eval_threads()
    from evaluation.benchmark import run_benchmark
    from evaluation.protocols import parse_protocols

    with _progress("data make", "case") as data_bar, _progress("benchmark", "case") as bar:
        run, report = run_benchmark(preset=preset.value, methods=_eval_methods(methods),
                                    protocols=parse_protocols(protocol.value), data_dir=data, out_dir=out,
                                    workers=workers, seed=seed, fresh=fresh, retry_failed=retry_failed,
                                    up_tilt_deg=up_tilt_deg,
                                    on_data_progress=lambda done, total, case_id: data_bar(done, total),
                                    on_start=lambda total: bar(0, total),
                                    on_record=lambda record: bar.step(_record_postfix(record)))
    for name, table in report.tables.items():
        typer.echo(f"## {name}\n\n{table}")
    typer.echo(f"{out}: {len(run.records)} results ({run.n_new} new) in {run.wall_s:.1f} s; report {out / 'report.md'}")


@app.command("show")
def show_cmd(
    model: Path = typer.Argument(..., help="A .urdf file or PartNet-Mobility folder."),
    observation: Path = typer.Argument(..., help="The observation .npz."),
    estimate: Optional[Path] = typer.Argument(None, help="An estimate OUT.json (default: the ground truth beside OBS, else its init pose)."),
    out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default: OBS stem + .png in the current folder)."),
) -> None:
    """Picture of one estimate: observed points and the posed model, a colour per part, two viewpoints."""
    from artpose.observation import load_observation
    from artpose.urdf import load_model
    from evaluation.show import load_estimate_json, render_estimate

    est = load_estimate_json(estimate) if estimate is not None else None
    path = render_estimate(load_model(model), load_observation(observation), out or Path(f"{observation.stem}.png"),
                           est, title=observation.stem, observation_path=observation)
    typer.echo(str(path))


@app.command("regress")
def regress_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder written by `artpose evaluate` / `artpose benchmark`."),
    baseline: Optional[Path] = typer.Option(None, "--baseline", help="Baseline JSON (default: evaluation/baselines/benchmark.json)."),
    update: bool = typer.Option(False, "--update", help="Write the run's figures as the baseline instead of checking."),
    show_all: bool = typer.Option(False, "--all", help="Print every compared figure, not only regressions."),
    require_all: bool = typer.Option(False, "--require-all", help="Also exit 1 when the run lacks a (protocol, category, method) cell of the baseline (they are listed either way)."),
) -> None:
    """Compare a run against committed baseline figures; exit 1 when a figure regressed beyond its tolerance."""
    from evaluation.environment import read_environment
    from evaluation.regression import BASELINE_DIR, check_run, load_summary, make_baseline, save_baseline

    path = baseline or BASELINE_DIR / "benchmark.json"
    if update:
        summary = load_summary(run_dir)
        save_baseline(path, make_baseline(summary, description=f"from {run_dir}", command=" ".join(sys.argv),
                                          environment=read_environment(run_dir)))
        typer.echo(f"wrote baseline {path}")
        return
    result = check_run(run_dir, path, require_all=require_all)
    typer.echo(result.format(only_regressions=not show_all))
    if not result.ok:
        raise typer.Exit(1)


# ---- train (policies.training)
@app.command("train")
def train_cmd(
    config: str = typer.Option("default", "--config", help="A training preset of policies.config.PRESETS: reaper-default and reaper-pca are the shipped checkpoints' recipes, tiny trains in seconds (an unknown name is refused with the list)."),
    out: Path = typer.Option(Path("runs/reaper"), "--out", help="Output folder: checkpoint.pt, policy.pt, curves.csv/png."),
    data: Path = typer.Option(Path("data/builtin"), "--data", help="Benchmark split folder (its train and val splits)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of every generator (default: the preset's)."),
    imitation_steps: Optional[int] = typer.Option(None, "--imitation-steps", help="Imitation gradient steps."),
    rl_steps: Optional[int] = typer.Option(None, "--rl-steps", help="PPO iterations."),
    exclude_category: Optional[list[str]] = typer.Option(None, "--exclude-category", help="Leave a category out (repeatable)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
    export: Optional[Path] = typer.Option(None, "--export", help="Also write the weights-only policy here."),
    set_fields: Optional[list[str]] = typer.Option(None, "--set", help="FIELD=VALUE override of any ReaperConfig field, VALUE as JSON (repeatable), e.g. --set dagger_rounds=12."),
) -> None:
    """Train the ReAPER policy: DAgger imitation (Eq. 1), then PPO (Eq. 2)."""
    from artpose.errors import OutputError
    from artpose.observation import atomic_write_bytes
    from policies.config import get_config, parse_overrides
    from policies.training import train

    overrides = parse_overrides(set_fields or [])
    flags = {"seed": seed, "imitation_steps": imitation_steps, "rl_steps": rl_steps,
             "exclude_categories": tuple(exclude_category) if exclude_category else None}
    overrides.update({k: v for k, v in flags.items() if v is not None})  # a flag wins over --set of its field
    cfg = get_config(config, **overrides)
    if export is not None and export.is_dir():
        raise OutputError(f"--export {export}: expected a file path for the policy, found a folder")
    command = (f"artpose train --config {config} --out {out} --data {data} --seed {cfg.seed} "
               f"--imitation-steps {cfg.imitation_steps} --rl-steps {cfg.rl_steps}"
               + "".join(f" --exclude-category {c}" for c in cfg.exclude_categories)
               + "".join(f" --set {s}" for s in (set_fields or [])))
    # one bar per phase, made when the phase starts and kept on the terminal; closed in the order made
    with _progress("rl", leave=True, dynamic_ncols=True) as rl, \
            _progress("imitation", leave=True, dynamic_ncols=True) as imitation:
        bars = {"imitation": imitation, "rl": rl}

        def progress(phase: str, step: int, total: int, stats: dict) -> None:
            key = "imitation/loss" if phase == "imitation" else "rl/episode_return"
            bars[phase](step, total, f"{key.split('/')[1]}={stats[key]:.3f}" if key in stats else None)

        result = train(cfg, data, out, resume=resume, progress=progress,
                       meta={"command": command, "preset": config, "data": str(data)})
    if export is not None:
        atomic_write_bytes(export, Path(result.policy).read_bytes())
    typer.echo(f"checkpoint {result.checkpoint}; curves {result.curves_csv}, {result.curves_png}")
    typer.echo(" ".join(f"{k}={v:.4g}" for k, v in result.metrics.items()))


# ---- robustness (evaluation.robustness)
@app.command("robustness")
def robustness_cmd(
    methods: Optional[str] = typer.Option(None, "--methods", help="Comma-separated methods (default: every registered one, aliases left out)."),
    data: Path = typer.Option(Path("data/builtin"), "--data", help="Benchmark folder (its test split)."),
    out: Path = typer.Option(Path("runs/robustness"), "--out", help="Run folder: results.jsonl, curves.csv, summary.json, PNGs (resumed)."),
    cases: int = typer.Option(1, "--cases", help="Cases per category."),
    axes: Optional[str] = typer.Option(None, "--axes", help="Comma-separated axes (default all): depth_noise, outliers, boundary_flips, random_flips, occlusion, points, init_error, combined."),
    categories: Optional[str] = typer.Option(None, "--categories", help="Comma-separated categories (default all)."),
    img_dir: Optional[Path] = typer.Option(None, "--img-dir", help="Where the PNGs go (default: the run folder)."),
    workers: int = typer.Option(1, "--workers", help="Worker processes."),
    seed: int = typer.Option(0, "--seed", help="Seed of every perturbation."),
    fresh: bool = typer.Option(False, "--fresh", help="Start over instead of resuming the run folder."),
) -> None:
    """Robustness curves: accuracy of each method against depth noise, outliers, label flips,
    occlusion, point count and initial error; CSV + one PNG per axis."""
    _eval_threads()
    from artpose.registry import list_methods
    from evaluation.benchmark import distinct_methods
    from evaluation.robustness import run_robustness
    from evaluation.robustness_curves import summarise, target_check, write_curves

    names = _eval_methods(methods) or distinct_methods(list_methods())[0]
    with _progress("robustness", "task") as bar:  # made when the run starts, so a refused run prints no bar
        records = run_robustness(data, names, out, axes=_eval_methods(axes), per_category=cases,
                                 categories=_eval_methods(categories), seed=seed, workers=workers, fresh=fresh,
                                 on_start=lambda total: bar(0, total), on_record=lambda recs: bar.step())
    written = write_curves(records, out, img_dir)
    target = target_check(summarise(records))
    if target.get("measured"):
        typer.echo(f"target icp+gtsam, 20 % outliers + 10 % flips: part success {target['perturbed']:.3f} vs clean "
                   f"{target['clean']:.3f} = {target['ratio']:.1%} of clean (target {target['target']:.0%}): "
                   f"{'met' if target['met'] else 'NOT met'}")
    typer.echo(f"{out}: {len(records)} records; {', '.join(str(p) for p in written.values())}")


@app.command("profile")
def profile_cmd(
    out: Path = typer.Option(Path("runs/profile.json"), "--out", help="The JSON file to write."),
    work_dir: Path = typer.Option(Path("runs/speed-objects"), "--work-dir", help="Where the test objects are made (once)."),
    methods: str = typer.Option("icp+gtsam,reaper-fast", "--methods", help="Comma-separated method names."),
    rounds: int = typer.Option(3, "--rounds", help="Timed passes over the objects per figure."),
    profile_parts: str = typer.Option("6,10,15", "--profile-parts", help="Part counts of the profiled cabinets (4096 points)."),
    points: str = typer.Option("1024,2048,4096,8192,16384", "--points", help="Point counts of the scaling in points (10 parts)."),
    parts: str = typer.Option("2,4,6,8,10,12,15", "--parts", help="Part counts of the scaling in parts (4096 points)."),
) -> None:
    """Where estimates on real-sized many-part objects spend their time: per-stage profile, time
    against points and parts, hostile input (evaluation.speed; thread CPU time, one warm process)."""
    from evaluation.speed import run_speed

    def numbers(text: str) -> list[int]:
        return [int(v) for v in _eval_methods(text) or []]

    doc = run_speed(out, work_dir, _eval_methods(methods), numbers(profile_parts), numbers(points), numbers(parts),
                    rounds=rounds, progress=lambda what: typer.echo(f"{what} ..."))
    for name, row in doc["profile"].items():
        typer.echo(f"{name}: median {row['median_ms']:.1f} ms per estimate; "
                   + ", ".join(f"{k} {v:.1f}" for k, v in row["stages_ms"].items()))
    typer.echo(str(out))


# ---- docs (evaluation.benchmarks_page)
docs_app = typer.Typer(no_args_is_help=True, help="Pages of docs/ generated from run folders.")
app.add_typer(docs_app, name="docs")


@docs_app.command("benchmarks")
def docs_benchmarks_cmd(
    run: Path = typer.Option(Path("runs/benchmark"), "--run", help="Benchmark run folder (`artpose benchmark`)."),
    evaluations: Optional[list[Path]] = typer.Option(None, "--evaluation", help="Further evaluation run folder (`artpose evaluate`), e.g. with labels withheld (repeatable)."),
    robustness: Optional[Path] = typer.Option(None, "--robustness", help="Robustness run folder (`artpose robustness`)."),
    tracks: Optional[list[Path]] = typer.Option(None, "--track", help="Tracking run folder (`artpose evaluate-track`; repeatable)."),
    speed: Optional[Path] = typer.Option(None, "--speed", help="pytest-benchmark JSON (`pytest benchmarks/ --benchmark-only --benchmark-json FILE`)."),
    profile: Optional[Path] = typer.Option(None, "--profile", help="Speed profile JSON (`artpose profile --out FILE`)."),
    out: Path = typer.Option(Path("docs/benchmarks.md"), "--out", help="The page to write (replaced whole)."),
    img_dir: Optional[Path] = typer.Option(None, "--img-dir", help="Where the page's PNGs go (default: img/ beside the page)."),
) -> None:
    """Rebuild the benchmarks page from run folders: tables, plots, environment and date."""
    from evaluation.benchmarks_page import write_benchmarks_page

    typer.echo(str(write_benchmarks_page(run, out, robustness, speed, img_dir, evaluation_runs=evaluations or (),
                                         track_runs=tracks or (), profile_json=profile)))


# ---- shapes (artpose.shapes)
shapes_app = typer.Typer(no_args_is_help=True, help="Procedural articulated objects as PartNet-Mobility folders.")
app.add_typer(shapes_app, name="shapes")


@shapes_app.command("make")
def shapes_make_cmd(
    category: str = typer.Argument(..., help="eyeglasses, oven, washing_machine, laptop, drawer, dishwasher, scissors, or cabinet (10 parts; no built-in benchmark category)."),
    out: Path = typer.Option(..., "--out", help="Folder to write (mobility.urdf, textured_objs/, semantics.txt, meta.json)."),
    seed: int = typer.Option(0, "--seed", help="Instance seed: the same seed writes the same bytes."),
) -> None:
    """Write one procedural instance and summarise it as read back by the URDF reader."""
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    model = load_model(make_instance(category, seed, out))
    joints = ", ".join(f"{j.name} {j.type.value} [{j.range[0]:.3g}, {j.range[1]:.3g}]" for j in model.movable_joints)
    typer.echo(f"{out}: {category} seed {seed}, {len(model.parts)} parts, diagonal {model.diagonal:.3f} m; {joints}")


# ---------------------------------------------------------------- entry point
_FAST_EXIT: set[str] = set()
"""commands that ask :func:`main` to end the process without the interpreter's teardown once they
succeed (their files are written and closed): tearing down Open3D, GTSAM and torch costs a few
tenths of a second, paid by every `artpose estimate` call"""


def _fast_exit() -> None:
    """Mark the running command as one whose successful end skips the interpreter's teardown."""
    _FAST_EXIT.add("on")


def main() -> None:
    from artpose.errors import ArtposeError

    _FAST_EXIT.clear()
    # only as the program's entry point (called from its top level), never inside another program
    entry = sys._getframe(1).f_back is None
    try:
        app()
    except SystemExit as exc:
        if entry and _FAST_EXIT and exc.code in (0, None):
            import os

            sys.stdout.flush()
            sys.stderr.flush()
            logging.shutdown()
            os._exit(0)
        raise
    except ArtposeError as exc:
        msg = " ".join(str(exc).split())
        typer.echo(f"artpose: error: {msg}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
