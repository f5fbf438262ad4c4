"""Pose-solver speed and accuracy: ours (PROSAC + weighted refinement) vs the official NumPy P3P baseline.

Synthetic problems like the paper's setting: a 640x352 camera (f = 450 px, Indoor-6 at input downsample
2), D detections of landmarks 2-10 m away, half of them outliers (uniformly random pixels, low peaks
v in [0.3, 0.5]), inliers with 1 px Gaussian noise and peaks v in [0.6, 1]; weights w = v^2 for both
solvers. Per-image time is the median over problems of the median over ``--repeats`` runs of one solve,
the two solvers interleaved run by run. Accuracy is the fraction of problems within 1 cm / 0.1 deg
(and 5 cm / 5 deg) of the true pose.

Run:  python benchmarks/bench_solver.py [--problems 20] [--repeats 3] [--sizes 100 250 500 1000]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from sldstar.geometry import intrinsics_matrix, look_at, pose_error
from sldstar.localization.solver import SolverConfig, solve_pose

WIDTH, HEIGHT = 640, 352
K = intrinsics_matrix(450.0, 450.0, 320.0, 176.0)
SOLVERS = {"ours (prosac + weighted LM)": SolverConfig(method="prosac"),
           "official (P3P RANSAC + scipy)": SolverConfig(method="official")}


def make_problem(rng: np.random.Generator, num: int, outlier_fraction: float = 0.5, noise_px: float = 1.0):
    """(R, t, uv (D, 2), xyz (D, 3), weights (D,)) of one synthetic image."""
    eye = rng.uniform(-2.0, 2.0, 3)
    R, t = look_at(eye, eye + np.array([rng.uniform(-1, 1), 5.0, rng.uniform(-0.5, 0.5)]), up=(0.0, 0.0, 1.0))
    pixels = rng.uniform([0, 0], [WIDTH, HEIGHT], (num, 2))
    depth = rng.uniform(2.0, 10.0, num)
    rays = np.concatenate([pixels, np.ones((num, 1))], 1) @ np.linalg.inv(K).T
    xyz = (rays * depth[:, None] - t) @ R
    uv = pixels + rng.normal(0.0, noise_px, (num, 2))
    outlier = rng.random(num) < outlier_fraction
    uv[outlier] = rng.uniform([0, 0], [WIDTH, HEIGHT], (outlier.sum(), 2))
    peak = np.where(outlier, rng.uniform(0.3, 0.5, num), rng.uniform(0.6, 1.0, num))
    return R, t, uv, xyz, peak**2


def run(sizes: list[int], problems: int, repeats: int, seed: int) -> list[dict]:
    rows = []
    for size in sizes:
        rng = np.random.default_rng(seed + size)
        batch = [make_problem(rng, size) for _ in range(problems)]
        times = {name: [] for name in SOLVERS}
        errors = {name: [] for name in SOLVERS}
        for R, t, uv, xyz, weights in batch:
            runs = {name: [] for name in SOLVERS}
            # Interleaved, so that a change of machine load hits both solvers alike.
            for _ in range(repeats):
                for name, cfg in SOLVERS.items():
                    start = time.perf_counter()
                    result = solve_pose(uv, xyz, K, weights, cfg)
                    runs[name].append(time.perf_counter() - start)
            for name in SOLVERS:
                # Every run gives the same pose (fixed seeds): evaluate one more.
                result = solve_pose(uv, xyz, K, weights, SOLVERS[name])
                times[name].append(np.median(runs[name]))
                errors[name].append(pose_error(result.R, result.t, R, t) if result.success else (180.0, np.inf))
        for name in SOLVERS:
            err = np.array(errors[name])
            rows.append({
                "detections": size, "solver": name, "time_ms": 1e3 * float(np.median(times[name])),
                "recall_1cm_0.1deg": float(np.mean((err[:, 1] < 0.01) & (err[:, 0] < 0.1))),
                "recall_5cm_5deg": float(np.mean((err[:, 1] < 0.05) & (err[:, 0] < 5.0))),
                "median_rot_err_deg": float(np.median(err[:, 0])),
                "median_trans_err_cm": 100.0 * float(np.median(err[:, 1])),
            })
    return rows


def markdown(rows: list[dict], args: argparse.Namespace) -> str:
    lines = [
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
        f"Command: python benchmarks/bench_solver.py --problems {args.problems} --repeats {args.repeats} "
        f"--sizes {' '.join(map(str, args.sizes))} --seed {args.seed}",
        "",
        "| detections | solver | time / image (ms) | speed-up | recall 1cm/0.1deg | recall 5cm/5deg "
        "| median rot err (deg) | median trans err (cm) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    baseline = {r["detections"]: r["time_ms"] for r in rows if r["solver"].startswith("official")}
    for r in rows:
        speedup = baseline[r["detections"]] / r["time_ms"]
        lines.append(f"| {r['detections']} | {r['solver']} | {r['time_ms']:.2f} | {speedup:.1f}x "
                     f"| {r['recall_1cm_0.1deg']:.2f} | {r['recall_5cm_5deg']:.2f} "
                     f"| {r['median_rot_err_deg']:.4f} | {r['median_trans_err_cm']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=20, help="synthetic images per size")
    parser.add_argument("--repeats", type=int, default=3, help="timed solves per image (median)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 250, 500, 1000], help="detections")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(markdown(run(args.sizes, args.problems, args.repeats, args.seed), args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
