"""Split an ordered landmark set into balanced parts, one per ensemble member (paper 3DV'24, docs/official_code.md §12).

Every criterion returns a disjoint cover of the global landmark ids 0..N-1 with part sizes
``N // b`` or ``N // b + 1`` (the first ``N % b`` blocks are the larger ones for "default"). Each part
is sorted ascending (so it keeps the saliency order of the landmark file) and the parts are ordered by
their smallest id, so part 0 always holds landmark 0. Results are deterministic per ``seed``.

- ``default``: contiguous blocks 0..a-1, a..2a-1, ... (the official scheme; ``local_inference.py`` requires it
  for the official experiment files).
- ``random``: a seeded permutation cut into blocks.
- ``kmeans``: k-means on the 3D positions (k-means++ seeding, Lloyd), then rebalanced to exact sizes by
  a min-cost assignment of points to clusters with size bounds, alternated with centroid updates until
  the assignment stops changing (balanced k-means; the cost, the sum of squared distances, never
  increases).
- ``fps``: farthest-point sampling (started at a seeded random landmark) picks b seed landmarks, one
  per part; then every landmark goes to a seed by the same min-cost balanced assignment (squared
  distance to the seed), without centroid updates. The paper gives one sentence ("iteratively
  selecting the point farthest from the points already in existing partitions and adding it to the
  best partition until all partitions reached the specified size"). Read as a greedy walk in
  farthest-point order into the nearest part with room, it scatters the last points over whichever
  parts are still open (mean spread 8.3 m vs 9.6 m random and 4.8 m k-means for 1000 uniform points
  in a 20 m cube, 8 parts); the optimal balanced assignment to the farthest-point seeds keeps the
  parts compact.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

__all__ = ["PARTITION_CRITERIA", "PartitionError", "part_coverage", "part_sizes", "partition_landmarks"]

PARTITION_CRITERIA = ("default", "random", "kmeans", "fps")

_MAX_LLOYD_ITERS = 100
_MAX_BALANCED_ITERS = 20


class PartitionError(ValueError):
    """Bad input to landmark partitioning (positions, part count, criterion)."""


def part_sizes(num_landmarks: int, num_parts: int) -> np.ndarray:
    """Balanced block sizes (num_parts,): ``N // b`` each, the first ``N % b`` one larger."""
    sizes = np.full(num_parts, num_landmarks // num_parts, dtype=np.int64)
    sizes[: num_landmarks % num_parts] += 1
    return sizes


def partition_landmarks(xyz_N3, num_parts: int, criterion: str, seed: int = 0) -> list[np.ndarray]:
    """Partition landmarks (N, 3 positions in metres) into ``num_parts`` balanced parts of global ids.

    Returns a list of ``num_parts`` int64 arrays (see the module docstring for each criterion).
    """
    if criterion not in PARTITION_CRITERIA:
        raise PartitionError(f"unknown partition criterion {criterion!r}; "
                             f"valid: {', '.join(PARTITION_CRITERIA)}")
    points = np.asarray(xyz_N3, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise PartitionError(f"landmark positions must have shape (N, 3) with N >= 1, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise PartitionError("landmark positions contain NaN or inf")
    is_int = isinstance(num_parts, int | np.integer) and not isinstance(num_parts, bool)
    if not is_int or not 1 <= num_parts <= len(points):
        raise PartitionError(f"num_parts must be an integer in [1, {len(points)}] (the number of landmarks), "
                             f"got {num_parts!r}")
    num_parts = int(num_parts)
    if num_parts == 1 and criterion != "default":
        # e.g. `ablation=partition` on a one-network ensemble: its four runs would train the same network
        warnings.warn(f"partition criterion {criterion!r} has nothing to split into one part: every criterion gives "
                      "all landmarks to the one member (compare criteria with two or more parts, e.g. "
                      "ensemble=150x2)", UserWarning, stacklevel=2)
    rng = np.random.default_rng(seed)
    sizes = part_sizes(len(points), num_parts)

    if criterion == "default":
        labels = np.repeat(np.arange(num_parts), sizes)
    elif criterion == "random":
        labels = np.empty(len(points), dtype=np.int64)
        labels[rng.permutation(len(points))] = np.repeat(np.arange(num_parts), sizes)
    elif criterion == "kmeans":
        labels = _balanced_kmeans_labels(points, num_parts, rng)
    else:
        labels = _farthest_point_labels(points, num_parts, rng)
    return _parts_from_labels(labels, num_parts)


def part_coverage(visibility_NM: np.ndarray, parts: list[np.ndarray], image_ids: np.ndarray) -> np.ndarray:
    """Per part: the fraction of the given images (e.g. the training split) that see at least one of its
    landmarks, shape (num_parts,). An image seeing none gives that part's network no positive patch, so a
    spatial split (kmeans, fps) trains each network on fewer images than a split across the whole scene."""
    seen = np.asarray(visibility_NM)[:, np.asarray(image_ids)] > 0
    return np.array([seen[np.asarray(ids)].any(axis=0).mean() if len(image_ids) else 0.0 for ids in parts])


def _parts_from_labels(labels: np.ndarray, num_parts: int) -> list[np.ndarray]:
    """Label per landmark (N,) -> parts sorted ascending, ordered by their smallest id."""
    order = np.argsort(labels, kind="stable")  # stable: ids stay ascending inside each label
    parts = np.split(order.astype(np.int64), np.cumsum(np.bincount(labels, minlength=num_parts))[:-1])
    return sorted(parts, key=lambda part: part[0])


def _squared_distances(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, 3) x (K, 3) -> (N, K) squared Euclidean distances."""
    return np.sum((points[:, None, :] - centres[None, :, :]) ** 2, axis=-1)


# ----------------------------------------------------------------------------------------------
# k-means + rebalancing
# ----------------------------------------------------------------------------------------------


def _kmeans_pp_centres(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): each new centre drawn with probability ~ D^2."""
    chosen = [int(rng.integers(len(points)))]
    d2 = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        # All points coincide with chosen centres (fewer distinct positions than k): any point will do.
        nxt = int(rng.choice(len(points), p=d2 / total)) if total > 0 else int(rng.integers(len(points)))
        chosen.append(nxt)
        d2 = np.minimum(d2, np.sum((points - points[nxt]) ** 2, axis=1))
    return points[chosen].copy()


def _centroids(points: np.ndarray, labels: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Mean position per label; a label with no points keeps its previous centre."""
    k = len(previous)
    counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, weights=points[:, a], minlength=k) for a in range(3)], axis=1)
    return np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], previous)


def _lloyd(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Plain Lloyd iterations to convergence; an emptied cluster is reseeded at the worst-fit point.

    Hand-written rather than scipy.cluster.vq.kmeans2: that runs a fixed iteration count, warns on empty
    clusters, and its seeding keyword changed between SciPy releases.
    """
    labels = None
    for _ in range(_MAX_LLOYD_ITERS):
        d2 = _squared_distances(points, centres)
        new_labels = np.argmin(d2, axis=1)
        for empty in np.flatnonzero(np.bincount(new_labels, minlength=len(centres)) == 0):
            worst = int(np.argmax(d2[np.arange(len(points)), new_labels]))
            new_labels[worst] = empty
            d2[worst, :] = 0.0  # never pick the same point twice
        if labels is not None and np.array_equal(new_labels, labels):
            break
        labels = new_labels
        centres = _centroids(points, labels, centres)
    return centres


def _balanced_assignment(cost: np.ndarray, min_size: int, max_size: int) -> np.ndarray:
    """Labels (N,) minimising sum cost[i, label_i] with every part size in [min_size, max_size].

    This is a transportation problem; its constraint matrix is totally unimodular, so the LP's basic
    optimal solution (HiGHS dual simplex) is integral. That is the min-cost assignment to replicated
    slots that linear_sum_assignment would find, in a fraction of the time for N in the thousands.
    """
    n, k = cost.shape
    var = np.arange(n * k)  # variable i*k + j: point i goes to part j
    ones = np.ones(n * k)
    each_point_once = sparse.csr_matrix((ones, (np.repeat(np.arange(n), k), var)), shape=(n, n * k))
    part_size = sparse.csr_matrix((ones, (np.tile(np.arange(k), n), var)), shape=(k, n * k))
    result = linprog(cost.ravel(), A_ub=sparse.vstack([part_size, -part_size]),
                     b_ub=np.concatenate([np.full(k, max_size), np.full(k, -min_size)]),
                     A_eq=each_point_once, b_eq=np.ones(n), bounds=(0.0, 1.0), method="highs-ds")
    if result.status != 0:
        raise RuntimeError(f"balanced assignment LP failed: {result.message}")
    x = result.x.reshape(n, k)
    if np.abs(x - np.round(x)).max() > 1e-6:  # impossible for a basic solution of a TU system
        raise RuntimeError("balanced assignment LP returned a fractional solution")
    return np.argmax(x, axis=1)


def _balanced_kmeans_labels(points: np.ndarray, num_parts: int, rng: np.random.Generator) -> np.ndarray:
    centres = _lloyd(points, _kmeans_pp_centres(points, num_parts, rng))
    min_size, max_size = len(points) // num_parts, -(-len(points) // num_parts)
    labels = _balanced_assignment(_squared_distances(points, centres), min_size, max_size)
    for _ in range(_MAX_BALANCED_ITERS):
        centres = _centroids(points, labels, centres)
        new_labels = _balanced_assignment(_squared_distances(points, centres), min_size, max_size)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
    return labels


# ----------------------------------------------------------------------------------------------
# Farthest-point partition
# ----------------------------------------------------------------------------------------------


def _farthest_point_seeds(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (k,) of a farthest-point sampling started at a seeded random point (first index on ties)."""
    seeds = [int(rng.integers(len(points)))]
    dist_to_seeds = np.sum((points - points[seeds[0]]) ** 2, axis=1)
    for _ in range(1, k):
        seeds.append(int(np.argmax(dist_to_seeds)))
        np.minimum(dist_to_seeds, np.sum((points - points[seeds[-1]]) ** 2, axis=1), out=dist_to_seeds)
    return np.asarray(seeds, dtype=np.int64)


def _farthest_point_labels(points: np.ndarray, num_parts: int, rng: np.random.Generator) -> np.ndarray:
    seeds = _farthest_point_seeds(points, num_parts, rng)
    min_size, max_size = len(points) // num_parts, -(-len(points) // num_parts)
    return _balanced_assignment(_squared_distances(points, points[seeds]), min_size, max_size)
