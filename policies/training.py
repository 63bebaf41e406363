"""``artpose train``: imitation (DAgger) then PPO, with resumable checkpoints and curves.

Reads like the algorithm: load the train split's root-part problems; imitation rounds (collect
with the expert mixed in, then Eq.-1 minibatches); PPO iterations; evaluate on the val split after
each round / every few iterations; write DIR/checkpoint.pt (resumable: optimizer and phase),
DIR/policy.pt (weights only, the shippable file), DIR/policy-imitation.pt (the policy before PPO),
DIR/curves.csv and DIR/curves.png.
"""
from __future__ import annotations

import csv
import hashlib
import io
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from artpose.errors import CheckpointError, DataError, OutputError
from artpose.observation import atomic_write_bytes, atomic_write_text
from policies.checkpoint import load_checkpoint, save_checkpoint
from policies.config import ReaperConfig
from policies.context import training_context
from policies.problems import Problem, perturbed_inits, pose_errors, problems_from_split
from policies.rollout import RolloutSettings, run_episodes
from policies.imitation import LabelledStates, collect_round, generator_at, imitation_step
from policies.model import ReaperPolicy
from policies.rl import ppo_iteration

__all__ = ["TrainResult", "train", "evaluate_policy", "export_policy"]

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int, dict], None]


@dataclass
class TrainResult:
    checkpoint: Path
    policy: Path
    curves_csv: Path
    curves_png: Path
    metrics: dict[str, float]


def evaluate_policy(policy: ReaperPolicy, problems: list[Problem], config: ReaperConfig, seed: int = 12345,
                    max_steps: int | None = None) -> dict[str, float]:
    """Mean / median root errors of greedy episodes from refine-protocol inits (fixed by ``seed``)."""
    rng = np.random.default_rng(seed)
    contexts = [training_context(p, config, rng, experts=False) for p in problems]
    inits = perturbed_inits(problems, rng, config.init_max_angle_deg, config.init_max_translation)
    settings = RolloutSettings(max_steps or config.max_steps, level_budget=config.level_budget,
                               source_embedding=config.source_embedding)
    result = run_episodes(policy.eval(), contexts, inits, settings)
    rot, trans = pose_errors(problems, [s.target_T_source for s in result.final])
    return {"eval/rot_mean_deg": float(rot.mean()), "eval/rot_median_deg": float(np.median(rot)),
            "eval/trans_mean_frac": float(trans.mean()), "eval/steps_mean": float(np.mean(result.steps_taken))}


def imitation_lr(config: ReaperConfig, step: int) -> float:
    """Learning rate of imitation step ``step``: cosine from lr to lr x lr_final_frac."""
    frac = min(1.0, step / max(1, config.imitation_steps))
    return config.lr * (config.lr_final_frac + (1.0 - config.lr_final_frac) * 0.5 * (1.0 + math.cos(math.pi * frac)))


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """A weights-only copy (no optimizer state) of a checkpoint: the file that ships."""
    ckpt = load_checkpoint(checkpoint)
    return save_checkpoint(out, ckpt.policy, step=ckpt.step, phase=ckpt.phase, meta=ckpt.meta)


def _write_curves(rows: list[dict], csv_path: Path, png_path: Path) -> None:
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("phase", "step"), k))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(csv_path, buffer.getvalue())
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("imitation/loss", "imitation loss (Eq. 1)"), ("rl/episode_return", "PPO episode return (Eq. 2)"),
              ("eval/rot_mean_deg", "val rotation error (deg)"), ("eval/trans_mean_frac", "val translation error (x diag)")]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for ax, (key, title) in zip(axes, panels):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts), marker="." if len(pts) < 50 else None)
        ax.set_title(title)
        ax.set_xlabel("step (imitation) / imitation_steps + iteration (PPO)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=80)
    plt.close(fig)
    atomic_write_bytes(png_path, out.getvalue())


BUFFER_FIELDS = ("num_points", "residual_points", "dense_points", "normals", "level_scale", "max_steps", "level_budget",
                 "init_max_angle_deg", "init_max_translation", "soft_label_temperature", "expert",
                 "chamfer_expert_from_level", "dagger_level_budget", "buffer_size", "seed")
"""the config fields that shape the DAgger buffer's contexts and labels: a resume that changes one
collects the round again instead of rebuilding the saved buffer."""


def _buffer_key(config: ReaperConfig, problems: list[Problem]) -> dict:
    """What a saved buffer must match to be rebuilt: the problems (names, and a digest of their
    points and poses: a split made again under the same names may hold other clouds) and BUFFER_FIELDS."""
    digest = hashlib.sha256()
    for p in problems:
        for array in (p.source, p.target, p.target_T_source, p.source_normals):
            if array is not None:
                digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
    return {"problems": [p.name for p in problems], "problems_sha256": digest.hexdigest(),
            "config": {f: getattr(config, f) for f in BUFFER_FIELDS}}


def _restore_imitation(saved: dict, ckpt_path: Path, within_round: bool, config: ReaperConfig,
                       policy: ReaperPolicy, problems: list[Problem], key: dict) -> tuple[LabelledStates, np.random.Generator | None]:
    """The DAgger buffer (and, stopped within a round, the round's generator) a checkpoint kept; an
    empty buffer and None when it kept none or its ``key`` (:func:`_buffer_key`) differs: other
    training problems or BUFFER_FIELDS (the round is then collected again)."""
    empty = LabelledStates(config.buffer_size, config)
    if not isinstance(saved, dict) or saved.get("buffer") is None:
        return empty, None
    if saved.get("problems") != key["problems"] or saved.get("problems_sha256") != key["problems_sha256"]:
        log.warning("%s: its DAgger buffer was made on other training problems; collecting the round again", ckpt_path)
        return empty, None
    changed = sorted(f for f in BUFFER_FIELDS if (saved.get("config") or {}).get(f) != key["config"][f])
    if changed:
        log.warning("%s: its DAgger buffer was made with other %s; collecting the round again", ckpt_path,
                    ", ".join(changed))
        return empty, None
    try:
        buffer = LabelledStates.from_state(saved["buffer"], config.buffer_size, config, policy, problems)
        rng = None
        if within_round and saved.get("rng") is not None:
            rng = generator_at(saved["rng"])
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as exc:
        raise CheckpointError(f"{ckpt_path}: expected a DAgger buffer as artpose train writes it, could not rebuild "
                              f"it ({type(exc).__name__}: {exc}); train without --resume to start over") from exc
    return buffer, rng


def _load_problems(config: ReaperConfig, data_dir: str | Path, problems: list[Problem] | None,
                   val_problems: list[Problem] | None) -> tuple[list[Problem], list[Problem]]:
    """Root-part problems of the train split (or the given ones) and a few val problems for the curves."""
    if problems is None:
        problems = problems_from_split(data_dir, "train", exclude_categories=config.exclude_categories,
                                       num_source=max(1024, config.dense_points), limit=config.num_train_cases)
    if not problems:
        raise DataError(f"{data_dir}: expected train cases with observed root parts, found none")
    if val_problems is None:
        val_problems = problems_from_split(data_dir, "val", exclude_categories=config.exclude_categories,
                                          num_source=max(1024, config.dense_points), limit=48)
    return problems, val_problems or problems[:16]


@dataclass
class _Run:
    """One training run: the policy and its optimiser, the phase ("imitation" or "rl") and its step,
    the curves' rows and what :meth:`save` writes into checkpoints."""

    config: ReaperConfig
    out_dir: Path
    problems: list[Problem]
    val_problems: list[Problem]
    progress: Progress
    meta: dict
    policy: ReaperPolicy
    optimizer: torch.optim.Optimizer
    step: int = 0
    phase: str = "imitation"
    rows: list[dict] = field(default_factory=list)
    elapsed_before: float = 0.0
    """training seconds of the runs this one resumed."""
    started: float = field(default_factory=time.perf_counter)

    @property
    def checkpoint(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    def save(self, path: Path, with_optimizer: bool = True, imitation: dict | None = None) -> None:
        """A checkpoint at ``path``: resumable (the optimiser, the curves, the DAgger state
        ``imitation``) with ``with_optimizer``, else weights only."""
        self.meta.update({"train_time_s": self.elapsed_before + time.perf_counter() - self.started,
                          "train_cases": len(self.problems), "categories": sorted({p.category for p in self.problems})})
        extra = None
        if with_optimizer:
            extra = {"curves": self.rows} if imitation is None else {"curves": self.rows, "imitation": imitation}
        save_checkpoint(path, self.policy, step=self.step, phase=self.phase,
                        optimizer=self.optimizer if with_optimizer else None, meta=self.meta, extra=extra)

    def resume(self) -> dict | None:
        """Go on from the run's checkpoint: its weights, optimiser, phase, step and curves. Returns
        the DAgger state a resumed imitation phase goes on with (None after it)."""
        ckpt = load_checkpoint(self.checkpoint, expect=self.config)
        self.policy.load_state_dict(ckpt.policy.state_dict())  # the weights; the config is this run's
        self.step, self.phase = ckpt.step, ckpt.phase
        lr = self.config.lr if self.phase == "imitation" else self.config.rl_lr
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=lr)
        if ckpt.optimizer:
            self.optimizer.load_state_dict(ckpt.optimizer)
        # the final evaluation of an ended run is made again at the end of this one
        self.rows = [r for r in ckpt.extra.get("curves", []) if r.get("phase") != "final"]
        self.elapsed_before = float(ckpt.meta.get("train_time_s", 0.0))
        log.info("resumed at %s step %d", self.phase, self.step)
        return ckpt.extra.get("imitation") if self.phase == "imitation" else None


def _imitation(run: _Run, saved: dict | None) -> None:
    """DAgger rounds, Eq. 1 minibatches. A checkpoint keeps the buffer (and, within a round, the
    round's generator), so a resumed run goes on exactly as an uninterrupted one."""
    config, total = run.config, run.config.imitation_steps
    per_round = max(1, math.ceil(total / max(1, config.dagger_rounds)))
    buffer = LabelledStates(config.buffer_size, config)
    buffer_key = _buffer_key(config, run.problems)  # the buffer refers to problems by position
    while run.phase == "imitation" and run.step < total:
        round_index = run.step // per_round
        beta = config.dagger_beta_decay ** round_index
        rng = None
        if saved is not None:
            buffer, rng = _restore_imitation(saved, run.checkpoint, run.step % per_round != 0, config, run.policy,
                                             run.problems, buffer_key)
            saved = None
        if rng is None:
            rng = np.random.default_rng([config.seed, 1, round_index, run.step])
            # a buffer lost on resume (a checkpoint of an older artpose): collect the current round again
            for _ in range(2 if len(buffer) == 0 and round_index > 0 else 1):
                buffer.add_episodes(*collect_round(run.policy, run.problems, config, beta, rng, config.episodes_per_round))
        round_end = min(total, (round_index + 1) * per_round)
        while run.step < round_end:
            if config.lr_final_frac != 1.0:
                for group in run.optimizer.param_groups:
                    group["lr"] = imitation_lr(config, run.step)
            stats = imitation_step(run.policy, run.optimizer, buffer, config, rng)
            run.step += 1
            if run.step % 10 == 0 or run.step == round_end:
                run.rows.append({"phase": "imitation", "step": run.step, "imitation/beta": beta, **stats})
            run.progress("imitation", run.step, total, stats)
            if run.step % config.checkpoint_every == 0 and run.step < round_end:  # a round's end is saved after its evaluation
                run.save(run.checkpoint, imitation={"buffer": buffer.state_dict(), "rng": rng.bit_generator.state,
                                                    **buffer_key})
        evaluation = evaluate_policy(run.policy, run.val_problems, config)
        run.rows.append({"phase": "imitation", "step": run.step, **evaluation})
        log.info("imitation step %d: %s", run.step, evaluation)
        run.save(run.checkpoint, imitation={"buffer": buffer.state_dict(), **buffer_key})
    if run.phase == "imitation":
        run.save(run.out_dir / "policy-imitation.pt", with_optimizer=False)  # the imitation-only policy (ablation)
        run.phase, run.step = "rl", 0
        run.optimizer = torch.optim.Adam(run.policy.parameters(), lr=config.rl_lr)


def _ppo(run: _Run) -> None:
    """PPO iterations from the imitation policy, reward of Eq. 2."""
    config = run.config
    while run.step < config.rl_steps:
        rng = np.random.default_rng([config.seed, 2, run.step])
        # the rollouts sample actions with torch's generator: seeded per iteration, so a resumed
        # run repeats an uninterrupted one
        torch.manual_seed(int(np.random.default_rng([config.seed, 3, run.step]).integers(2**62)))
        stats = ppo_iteration(run.policy, run.optimizer, run.problems, config, rng)
        run.step += 1
        row = {"phase": "rl", "step": config.imitation_steps + run.step, **stats}
        if run.step % 5 == 0 or run.step == config.rl_steps:
            row.update(evaluate_policy(run.policy, run.val_problems, config))
        run.rows.append(row)
        run.progress("rl", run.step, config.rl_steps, stats)
        if run.step % max(1, config.checkpoint_every // 10) == 0:
            run.save(run.checkpoint)


def train(config: ReaperConfig, data_dir: str | Path, out_dir: str | Path, resume: bool = False,
          progress: Progress | None = None, meta: dict | None = None,
          problems: list[Problem] | None = None, val_problems: list[Problem] | None = None) -> TrainResult:
    """Train a policy with ``config`` on ``data_dir``'s train split; outputs under ``out_dir``."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: expected an output folder, found a file")
    started = time.perf_counter()
    # 1. data: root-part problems of the train split, a few val problems for the curves
    problems, val_problems = _load_problems(config, data_dir, problems, val_problems)
    log.info("training on %d problems, evaluating on %d", len(problems), len(val_problems))
    out_dir.mkdir(parents=True, exist_ok=True)  # after the data checks: a refused run leaves no folder
    # 2. model, optimiser, resume
    torch.manual_seed(config.seed)
    policy = ReaperPolicy(config)
    run = _Run(config, out_dir, problems, val_problems, progress or (lambda phase, step, total, stats: None),
               dict(meta or {}), policy, torch.optim.Adam(policy.parameters(), lr=config.lr), started=started)
    saved_imitation = run.resume() if resume and run.checkpoint.is_file() else None
    # 3. imitation (DAgger), 4. PPO
    _imitation(run, saved_imitation)
    _ppo(run)
    # 5. outputs
    final = evaluate_policy(policy, val_problems, config)
    run.rows.append({"phase": "final", "step": config.imitation_steps + config.rl_steps, **final})
    run.meta["val_metrics"] = final
    run.save(run.checkpoint)
    policy_path, csv_path, png_path = out_dir / "policy.pt", out_dir / "curves.csv", out_dir / "curves.png"
    run.save(policy_path, with_optimizer=False)
    _write_curves(run.rows, csv_path, png_path)
    return TrainResult(run.checkpoint, policy_path, csv_path, png_path, final)
