"""Speed of landmark selection: point statistics and the greedy, against the official-style O(N*M) loop.

Run from the repository root:

    nice -n 10 python benchmarks/bench_selection.py            # about half a minute on 2 cores
    nice -n 10 python benchmarks/bench_selection.py --quick    # small sizes only

Prints a table: stage, points, observations, landmarks, seconds (and whether the k-d tree greedy gives
exactly the naive loop's result, where the naive loop is run). Synthetic data: points uniform in a
20 x 10 x 3 m room, 1500 cameras looking into it, random tracks of 5..60 observations.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sldstar.geometry import look_at
from sldstar.landmarks import SelectionConfig, point_statistics, saliency_score, select_landmarks

ROOM = np.array([20.0, 10.0, 3.0])


def official_style_greedy(xyz, scores, candidates, num_landmarks, cfg: SelectionConfig):
    """The official loop (``utils/landmark_selection.py``): per pass, each candidate against all selected, in Python."""
    ids = np.flatnonzero(candidates)
    order = ids[np.argsort(-scores[ids], kind="stable")]
    selected: list[int] = []
    radius = cfg.initial_radius
    while len(selected) < num_landmarks:
        for c in order:
            if not selected or np.linalg.norm(xyz[selected] - xyz[c], axis=1).min() >= radius:
                selected.append(int(c))
                if len(selected) == num_landmarks:
                    break
        radius *= cfg.radius_decay
    return np.asarray(selected)


def synthetic_model(rng, num_points, num_images=1500):
    xyz = rng.random((num_points, 3)) * ROOM
    poses = [look_at(rng.random(3) * ROOM, rng.random(3) * ROOM) for _ in range(num_images)]
    R = np.stack([p[0] for p in poses])
    t = np.stack([p[1] for p in poses])
    offsets = np.concatenate([[0], np.cumsum(rng.integers(5, 61, num_points))])
    images = rng.integers(0, num_images, offsets[-1])
    session = rng.integers(0, 5, num_images)
    return xyz, offsets, images, R, t, session


def timed(fn, *args):
    """(fn(*args), wall seconds)."""
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    cfg = SelectionConfig()
    # (points, landmarks, also run the naive loop)
    cases = [(10_000, 300, True), (30_000, 1000, True)] if args.quick else \
        [(10_000, 300, True), (30_000, 1000, True), (100_000, 1000, False), (100_000, 1500, False)]

    rows = []
    for num_points in sorted({c[0] for c in cases}):
        model = synthetic_model(rng, num_points)
        stats, seconds = timed(point_statistics, *model)
        rows.append(("statistics", num_points, int(model[1][-1]), "-", f"{seconds:.2f}", "-"))
        scores = saliency_score(stats, 5)
        candidates = np.ones(num_points, dtype=bool)  # time the greedy on every point, the worst case
        for points, landmarks, run_naive in cases:
            if points != num_points:
                continue
            fast, seconds = timed(select_landmarks, model[0], scores, candidates, landmarks, cfg)
            rows.append(("greedy (k-d tree)", points, "-", landmarks, f"{seconds:.2f}", "-"))
            if run_naive:
                naive, seconds = timed(official_style_greedy, model[0], scores, candidates, landmarks, cfg)
                same = "yes" if np.array_equal(fast, naive) else "NO"
                rows.append(("greedy (naive loop)", points, "-", landmarks, f"{seconds:.2f}", same))

    header = ("stage", "points", "observations", "landmarks", "seconds", "same result")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(str(v).rjust(w) for v, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    main()
