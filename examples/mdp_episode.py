"""One registration episode of the MDP played by three agents: the expert, greedy and random.

Run:  python examples/mdp_episode.py [--seed 0] [--out docs/img/mdp_chamfer.png]

All three start from the same perturbed pose (up to 30 degrees and 5 % of the diagonal) of the
synthetic demo problem (:func:`artpose.mdp.demo_pair`, no files needed). The script prints the
greedy agent's worked episode as a table (step, action, level, chamfer, reward) and writes a figure
with the chamfer distance and the rotation error per step of every agent. Takes a few seconds.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from artpose.mdp import ACTION_NAMES, NUM_ACTIONS, STOP, RegistrationEnv, demo_pair


def expert_agent(env: RegistrationEnv, rng: np.random.Generator) -> int:
    return env.expert_action()  # knows the true pose


def greedy_agent(env: RegistrationEnv, rng: np.random.Generator) -> int:
    # the best of the 12 moves if it lowers the chamfer, else stop (= refine the magnitude);
    # baselines.greedy.GreedyAgent plays exactly this policy as a Registrar
    scores = env.candidate_chamfers()
    best = int(np.argmin(scores))
    return best if scores[best] < env.chamfer else STOP


def random_agent(env: RegistrationEnv, rng: np.random.Generator) -> int:
    return int(rng.integers(NUM_ACTIONS))


def run_episode(env: RegistrationEnv, agent, seed: int) -> list[dict]:
    """Rows (step, action, level, chamfer_m, reward, rotation_error_deg) of one episode."""
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    rows = [{"step": 0, "action": "-", "level": info["level"], "chamfer_m": info["chamfer_m"], "reward": 0.0,
             "rotation_error_deg": info["rotation_error_deg"], "translation_error_m": info["translation_error_m"]}]
    terminated = truncated = False
    while not (terminated or truncated):
        action = agent(env, rng)
        level = env.state.level
        _, reward, terminated, truncated, info = env.step(action)
        rows.append({"step": len(rows), "action": ACTION_NAMES[action], "level": level,
                     "chamfer_m": info["chamfer_m"], "reward": reward,
                     "rotation_error_deg": info["rotation_error_deg"],
                     "translation_error_m": info["translation_error_m"]})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| step | action | level | chamfer (mm) | reward | rotation error (deg) |",
             "|---:|:---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['step']} | {r['action']} | {r['level']} | {1e3 * r['chamfer_m']:.2f} | "
                     f"{r['reward']:+.1f} | {r['rotation_error_deg']:.2f} |")
    return "\n".join(lines)


def plot(episodes: dict[str, list[dict]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, rows in episodes.items():
        steps = [r["step"] for r in rows]
        axes[0].plot(steps, [1e3 * r["chamfer_m"] for r in rows], label=name)
        axes[1].plot(steps, [r["rotation_error_deg"] for r in rows], label=name)
    axes[0].set(xlabel="step", ylabel="chamfer distance target-to-source (mm)",
                title="chamfer distance per step")
    axes[1].set(xlabel="step", ylabel="rotation error (deg)", yscale="log", title="rotation error per step")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--out", type=Path, default=Path("docs/img/mdp_chamfer.png"))
    args = parser.parse_args()

    pair = demo_pair(seed=args.seed)
    env = RegistrationEnv(pair.source, pair.target, pair.true_target_T_source, num_points=256,
                          max_steps=args.max_steps)
    episodes = {name: run_episode(env, agent, args.seed)
                for name, agent in (("expert", expert_agent), ("greedy", greedy_agent), ("random", random_agent))}
    print(f"demo problem: diagonal {pair.diagonal:.3f} m, {len(pair.source)} source / {len(pair.target)} target points")
    for name, rows in episodes.items():
        last = rows[-1]
        print(f"{name:>6}: {len(rows) - 1:3d} steps, return {sum(r['reward'] for r in rows):+.1f}, "
              f"chamfer {1e3 * rows[0]['chamfer_m']:.2f} -> {1e3 * last['chamfer_m']:.2f} mm, rotation error "
              f"{rows[0]['rotation_error_deg']:.2f} -> {last['rotation_error_deg']:.2f} deg, translation error "
              f"{1e3 * rows[0]['translation_error_m']:.1f} -> {1e3 * last['translation_error_m']:.1f} mm")
    print("\ngreedy episode:\n" + format_table(episodes["greedy"]))
    plot(episodes, args.out)
    print(f"\nfigure written to {args.out}")


if __name__ == "__main__":
    main()
