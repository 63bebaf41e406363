"""Peak memory (max RSS) of `artpose estimate` on large observations.

Run:  OMP_NUM_THREADS=1 python benchmarks/bench_memory.py [--points 2048,100000,1000000]
          [--methods icp+gtsam] [--category oven] [--json out.json] [--no-downsample]

For each point count an observation of a procedural instance (seed 0) is written: N points sampled
uniformly on the posed surface (seeded, labels of their links), 2 diagonals in front of the camera,
an init 10 degrees / 2 % of the diagonal off. Then `artpose estimate MODEL OBS --method M --output
OUT.json` runs as its own process under ``/usr/bin/time -v``; its "Maximum resident set size" is
the figure (imports included: the 2048-point row is the floor). Above
``artpose.pipeline.MAX_OBSERVED_POINTS`` the CLI voxel-downsamples the cloud with a warning (shown
in the "downsampled" column). Wall time is the whole process.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from artpose.geometry import make_pose, perturb_pose, transform_points
from artpose.observation import Observation
from artpose.shapes import make_instance
from artpose.urdf import load_model

ARTPOSE = Path(sys.executable).with_name("artpose")


def make_observation(model, n: int, path: Path, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    q = model.sample_configuration(rng)
    camera_T_base = make_pose(None, [0.0, 0.0, 2.0 * model.diagonal])
    points_base, part_index = model.sample_surface(n, seed=seed, q=q)
    names = list(model.link_names)
    labels = np.array([names.index(model.parts[p].frame_link) for p in part_index])
    camera_T_root = camera_T_base @ model.forward_kinematics(q)[model.root_link]
    init = perturb_pose(camera_T_root, rng, np.radians(10.0), 0.02 * model.diagonal)
    Observation(transform_points(camera_T_base, points_base), labels, names, init).save(path)


def peak_rss_mb(argv: list[str]) -> tuple[float, float, str]:
    start = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-v", *argv], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed:\n{proc.stderr[-2000:]}")
    rss_kb = float(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    return rss_kb / 1024.0, wall, proc.stderr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", default="2048,100000,1000000")
    parser.add_argument("--methods", default="icp+gtsam")
    parser.add_argument("--category", default="oven")
    parser.add_argument("--json", default=None)
    parser.add_argument("--no-downsample", action="store_true",
                        help="also run artpose.estimate(..., max_observed_points=None) in its own process (no voxel step)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model_dir = make_instance(args.category, 0, tmp / "model")
        model = load_model(model_dir)
        print("| method | points | peak RSS (MB) | wall (s) | downsampled |")
        print("|---|---:|---:|---:|---|")
        for n in [int(x) for x in args.points.split(",")]:
            obs = tmp / f"obs_{n}.npz"
            make_observation(model, n, obs)
            for method in args.methods.split(","):
                rss, wall, err = peak_rss_mb([str(ARTPOSE), "estimate", str(model_dir), str(obs), "--method", method,
                                              "--output", str(tmp / "out.json")])
                found = re.search(r"voxel-downsampled per label to (\d+) points", err)
                row = {"method": method, "points": n, "peak_rss_mb": round(rss, 1), "wall_s": round(wall, 2),
                       "downsampled_to": int(found.group(1)) if found else None}
                rows.append(row)
                print(f"| {method} | {n} | {rss:.0f} | {wall:.1f} | {row['downsampled_to'] or 'no'} |", flush=True)
                if args.no_downsample and n > 200_000:
                    code = ("import artpose; artpose.estimate(%r, %r, method=%r, max_observed_points=None)"
                            % (str(model_dir), str(obs), method))
                    rss, wall, _ = peak_rss_mb([sys.executable, "-c", code])
                    rows.append({"method": method, "points": n, "peak_rss_mb": round(rss, 1), "wall_s": round(wall, 2),
                                 "downsampled_to": None, "library_without_downsampling": True})
                    print(f"| {method} (library, max_observed_points=None) | {n} | {rss:.0f} | {wall:.1f} | no |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
