"""Scene-landmark selection from an SfM model: per-point statistics, saliency, and the greedy spread.

Implements ``utils/landmark_selection.py`` of the official 3dv24 branch (docs/official_code.md §2) and the
SfM-track visibility of the same script, on plain arrays so that this module does no I/O.

SfM model layout used throughout (P points, T observations, I SfM images):

- ``xyz`` (P, 3) float: world positions in metres.
- ``track_offsets`` (P+1,) int: CSR offsets; point p's observations are ``track_images[o[p]:o[p+1]]``.
- ``track_images`` (T,) int: the SfM image index of each observation (a point seen twice by one image
  keeps both entries, as the official code does).
- ``R`` (I, 3, 3), ``t`` (I, 3): cam_from_world per SfM image (``x_cam = R @ x_world + t``).
- ``session`` (I,) int: capture-session id per SfM image (the integer before the first ``-`` of the
  Indoor-6 image name).

Fixes of the official code that apply here: the angular span uses the true viewing ray by default
(``compat_angular_span`` restores the official ``R^T (X - t)``), and too few candidates raise
:class:`NotEnoughLandmarkCandidatesError` instead of looping forever; the greedy is O(M log M) with a
k-d tree instead of O(N*M) in Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "LandmarkSelectionError",
    "NotEnoughLandmarkCandidatesError",
    "PointStatistics",
    "SelectionConfig",
    "candidate_mask",
    "point_statistics",
    "saliency_score",
    "select_from_model",
    "select_landmarks",
    "sfm_visibility",
]

# query_ball_point includes the boundary (d <= r) and uses its own rounding; ask for a slightly larger
# ball and apply the exact rule (squared distance < r^2) ourselves, so that a candidate at exactly r is
# accepted as the greedy rule demands.
_BALL_SLACK = 1.0 + 1e-9


class LandmarkSelectionError(ValueError):
    """Bad input to landmark selection (array shapes, non-finite values, indices, configuration)."""


class NotEnoughLandmarkCandidatesError(LandmarkSelectionError):
    """Fewer usable candidate points than requested landmarks (the official code loops forever here)."""

    def __init__(self, requested: int, available: int, filter_counts: dict[str, int] | None = None,
                 distinct_positions: int | None = None):
        lines = [f"requested {requested} landmarks but only {available} SfM points are usable candidates"]
        if filter_counts:
            counts = ", ".join(f"{rule}: {count}" for rule, count in filter_counts.items())
            lines.append(f"points passing each filter: {counts}")
        if distinct_positions is not None and distinct_positions < available:
            lines.append(f"the candidates have only {distinct_positions} distinct positions "
                         "(coincident points can never both be selected)")
        lines.append("relax SelectionConfig keys min_track_length, max_depth_mean, min_angular_span or "
                     "min_timespan, or request fewer landmarks")
        super().__init__("; ".join(lines))
        self.requested = requested
        self.available = available
        self.filter_counts = dict(filter_counts or {})


@dataclass
class SelectionConfig:
    """Selection constants (``utils/landmark_selection.py``; defaults are the 3dv24 branch). Plain fields: they are
    Hydra keys.

    - ``min_track_length``: keep points with track length n > this (strict, as the official code).
    - ``max_depth_mean``: keep points with mean depth < this, in metres (and > 0, see candidate_mask).
    - ``min_angular_span``: keep points with angular span > this, in radians (strict).
    - ``min_timespan``: keep points seen in >= this many distinct sessions.
    - ``initial_radius``: greedy exclusion radius of the first pass, metres.
    - ``radius_decay``: factor applied to the radius after each full pass (official: 0.5).
    - ``compat_angular_span``: True reproduces the official ray bug ``normalize(R_i^T (X - t_i))``.
    - ``coverage_target``: None keeps the official order. A count K reorders the N selected landmarks so that each
      prefix covers the SfM images evenly: :func:`order_by_coverage` (not official).
    """

    min_track_length: int = 25
    max_depth_mean: float = 10.0
    min_angular_span: float = 0.3
    initial_radius: float = 5.0
    radius_decay: float = 0.5
    compat_angular_span: bool = False
    min_timespan: int = 1
    coverage_target: int | None = None

    def __post_init__(self) -> None:
        target = self.coverage_target
        if target is not None and (isinstance(target, bool) or not isinstance(target, int | np.integer) or target < 1):
            raise LandmarkSelectionError(f"coverage_target must be null or a positive number of landmarks per "
                                         f"image, got {target!r}")
        if not self.initial_radius > 0 or not np.isfinite(self.initial_radius):
            raise LandmarkSelectionError(f"initial_radius must be a positive number of metres, "
                                         f"got {self.initial_radius!r}")
        if not 0.0 < self.radius_decay < 1.0:
            raise LandmarkSelectionError(f"radius_decay must lie in (0, 1), got {self.radius_decay!r}")
        if not np.isfinite(self.max_depth_mean) or not np.isfinite(self.min_angular_span):
            raise LandmarkSelectionError("max_depth_mean and min_angular_span must be finite")


@dataclass(frozen=True)
class PointStatistics:
    """Per-point statistics (``ComputePerPointDepth``, ``...TimeSpan``, ``...AngularSpan``), all arrays of shape (P,).

    ``track_length`` number of observations n (duplicates kept); ``depth_mean``/``depth_std`` mean and
    population std of the camera-frame depth ``(R_i X + t_i)_z`` in metres (NaN for n = 0);
    ``timespan`` number of distinct sessions observing the point; ``angular_span`` in radians, in
    [0, pi/2] (0 for n = 0).
    """

    track_length: np.ndarray
    depth_mean: np.ndarray
    depth_std: np.ndarray
    timespan: np.ndarray
    angular_span: np.ndarray

    def __len__(self) -> int:
        return len(self.track_length)


# ----------------------------------------------------------------------------------------------
# Input validation
# ----------------------------------------------------------------------------------------------


def _finite_float_array(name: str, value, shape: tuple) -> np.ndarray:
    """As float64, check the shape (None = any size) and that every entry is finite."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise LandmarkSelectionError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise LandmarkSelectionError(f"{name} contains NaN or inf (first at index {tuple(bad.tolist())})")
    return arr


def _int_array(name: str, value, length: int | None = None) -> np.ndarray:
    """As int64, check it is 1-D with an integer dtype (and the length, if given)."""
    arr = np.asarray(value)
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise LandmarkSelectionError(f"{name} must be a 1-D integer array, got shape {arr.shape} "
                                     f"dtype {arr.dtype}")
    if length is not None and len(arr) != length:
        raise LandmarkSelectionError(f"{name} must have length {length}, got {len(arr)}")
    return arr.astype(np.int64, copy=False)


def _check_tracks(track_offsets, track_images, num_points: int, num_images: int):
    """Validate the CSR track layout; returns (offsets (P+1,), images (T,)) as int64."""
    offsets = _int_array("track_offsets", track_offsets, num_points + 1)
    images = _int_array("track_images", track_images)
    if offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != len(images):
        raise LandmarkSelectionError(
            f"track_offsets must start at 0, be non-decreasing and end at len(track_images) = {len(images)}; "
            f"got first {offsets[0]}, last {offsets[-1]}")
    if len(images) and (images.min() < 0 or images.max() >= num_images):
        raise LandmarkSelectionError(f"track_images must index the {num_images} SfM images, "
                                     f"got values in [{images.min()}, {images.max()}]")
    return offsets, images


def _check_model(xyz, track_offsets, track_images, R, t, session):
    xyz = _finite_float_array("xyz", xyz, (None, 3))
    R = _finite_float_array("R", R, (None, 3, 3))
    t = _finite_float_array("t", t, (len(R), 3))
    session = _int_array("session", session, len(R))
    offsets, images = _check_tracks(track_offsets, track_images, len(xyz), len(R))
    return xyz, offsets, images, R, t, session


# ----------------------------------------------------------------------------------------------
# Statistics, score, filter
# ----------------------------------------------------------------------------------------------


def point_statistics(xyz, track_offsets, track_images, R, t, session, *,
                     compat_angular_span: bool = False) -> PointStatistics:
    """Depth, timespan and angular-span statistics of every SfM point (``utils/landmark_selection.py``), vectorised.

    Angular span: with unit rays b_i (one per observation), H = mean_i(I - b_i b_i^T) and its
    eigenvalues lmin <= lmax, span = arccos(clip(1 - 2 lmin / lmax, 0, 1)). For two rays at angle
    theta <= pi/2 this is exactly theta. The ray is normalize(X - C_i) with C_i = -R_i^T t_i, or with
    ``compat_angular_span`` the official (buggy) normalize(R_i^T (X - t_i)).
    """
    xyz, offsets, images, R, t, session = _check_model(xyz, track_offsets, track_images, R, t, session)
    num_points = len(xyz)
    track_length = np.diff(offsets)
    has_track = track_length > 0
    point_of_obs = np.repeat(np.arange(num_points), track_length)  # (T,)
    X = xyz[point_of_obs]  # (T, 3)

    with np.errstate(invalid="ignore", divide="ignore"):
        inv_n = np.where(has_track, 1.0 / track_length, np.nan)
    depth = np.einsum("oj,oj->o", R[images, 2, :], X) + t[images, 2]  # (R X + t)_z per observation
    depth_mean = np.bincount(point_of_obs, weights=depth, minlength=num_points) * inv_n
    # Two-pass variance: E[d^2] - E[d]^2 cancels catastrophically for far points with small spread.
    residual = depth - depth_mean[point_of_obs]
    depth_std = np.sqrt(np.bincount(point_of_obs, weights=residual * residual, minlength=num_points) * inv_n)

    # Distinct sessions per point: unique (point, session) pairs, counted per point.
    _, session_rank = np.unique(session, return_inverse=True)
    num_sessions = int(session_rank.max()) + 1 if len(session_rank) else 1
    pairs = np.unique(point_of_obs * num_sessions + session_rank[images])
    timespan = np.bincount(pairs // num_sessions, minlength=num_points)

    if compat_angular_span:
        rays = np.einsum("oji,oj->oi", R[images], X - t[images])  # R^T (X - t): the official bug
    else:
        centres = -np.einsum("ijk,ij->ik", R, t)  # C = -R^T t, batched over images
        rays = X - centres[images]
    norms = np.linalg.norm(rays, axis=1, keepdims=True)
    # A point exactly at a camera centre has no ray; it contributes b = 0 (I to H) instead of NaN.
    unit = np.divide(rays, norms, out=np.zeros_like(rays), where=norms > 0)
    # mean(b b^T) from its 6 distinct entries, so no (T, 3, 3) array is ever built.
    mean_outer = np.empty((num_points, 3, 3))
    for a in range(3):
        for c in range(a, 3):
            entry = np.bincount(point_of_obs, weights=unit[:, a] * unit[:, c], minlength=num_points)
            mean_outer[:, a, c] = mean_outer[:, c, a] = entry
    mean_outer *= np.where(has_track, inv_n, 0.0)[:, None, None]
    H = np.eye(3) - mean_outer
    eig = np.linalg.eigvalsh(H)  # ascending; trace(H) >= 2 so lmax >= 2/3 > 0
    angular_span = np.arccos(np.clip(1.0 - 2.0 * eig[:, 0] / eig[:, 2], 0.0, 1.0))
    angular_span[~has_track] = 0.0

    return PointStatistics(track_length=track_length, depth_mean=depth_mean, depth_std=depth_std,
                           timespan=timespan, angular_span=angular_span)


def saliency_score(stats: PointStatistics, max_session: int | None) -> np.ndarray:
    """Saliency (``utils/landmark_selection.py``): min(1, std/mean) + 0.25 log2(n) + timespan/max_session +
    angular_span, (P,).

    ``max_session`` is the number of distinct sessions over all images of the model; ``None`` drops the
    timespan term (the variant of ``utils/select_additional_landmarks.py``). Points without observations get
    -inf (never selected).
    """
    if max_session is not None and (not isinstance(max_session, int | np.integer) or max_session < 1):
        raise LandmarkSelectionError(f"max_session must be a positive integer or None, got {max_session!r}")
    n = stats.track_length
    with np.errstate(invalid="ignore", divide="ignore"):
        score = (np.minimum(1.0, stats.depth_std / stats.depth_mean) + 0.25 * np.log2(n)
                 + stats.angular_span)
    if max_session is not None:
        score = score + stats.timespan / max_session
    return np.where(n > 0, score, -np.inf)


def _filter_masks(stats: PointStatistics, cfg: SelectionConfig) -> dict[str, np.ndarray]:
    """Each candidate filter on its own, keyed by a readable description of the rule and its config key."""
    with np.errstate(invalid="ignore"):  # NaN depth of empty tracks compares False
        depth_ok = (stats.depth_mean > 0) & (stats.depth_mean < cfg.max_depth_mean)
    return {
        f"track_length > {cfg.min_track_length} (min_track_length)":
            stats.track_length > cfg.min_track_length,
        f"0 < depth_mean < {cfg.max_depth_mean} (max_depth_mean)": depth_ok,
        f"angular_span > {cfg.min_angular_span} (min_angular_span)":
            stats.angular_span > cfg.min_angular_span,
        f"timespan >= {cfg.min_timespan} (min_timespan)": stats.timespan >= cfg.min_timespan,
    }


def candidate_mask(stats: PointStatistics, cfg: SelectionConfig | None = None) -> np.ndarray:
    """Points that may become landmarks (``utils/landmark_selection.py``), (P,) bool.

    n > min_track_length, 0 < depth_mean < max_depth_mean, angular_span > min_angular_span and
    timespan >= min_timespan. The ``depth_mean > 0`` part is ours: the official code has no lower bound,
    but a point on average behind its cameras cannot come from a valid SfM model (COLMAP enforces
    cheirality) and would make std/mean meaningless.
    """
    cfg = cfg or SelectionConfig()
    return np.logical_and.reduce(list(_filter_masks(stats, cfg).values()))


# ----------------------------------------------------------------------------------------------
# Greedy spatially distributed selection
# ----------------------------------------------------------------------------------------------


def _strictly_within(tree: cKDTree, points: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """Indices into ``points`` (the tree's data) lying strictly closer than ``radius`` to any of ``centres``.

    The exact rule is squared distance < radius^2; the tree only proposes a superset.
    """
    centres = np.atleast_2d(centres)
    proposals = tree.query_ball_point(centres, radius * _BALL_SLACK)
    lengths = np.fromiter((len(p) for p in proposals), dtype=np.int64, count=len(proposals))
    if lengths.sum() == 0:
        return np.empty(0, dtype=np.int64)
    idx = np.concatenate([np.asarray(p, dtype=np.int64) for p in proposals])
    owner = np.repeat(np.arange(len(centres)), lengths)
    d2 = np.sum((points[idx] - centres[owner]) ** 2, axis=1)
    return idx[d2 < radius * radius]


def _check_num_landmarks(num_landmarks) -> None:
    is_int = isinstance(num_landmarks, int | np.integer) and not isinstance(num_landmarks, bool)
    if not is_int or num_landmarks < 1:
        raise LandmarkSelectionError(f"num_landmarks must be a positive integer, got {num_landmarks!r}")


def select_landmarks(xyz, scores, candidates, num_landmarks: int,
                     cfg: SelectionConfig | None = None) -> np.ndarray:
    """Greedy spatially spread selection (``utils/landmark_selection.py``); returns (N,) point indices in selection
    order.

    Candidates (``candidates``: (P,) bool mask) are ranked by ``scores`` (P,) descending; ties keep the
    lower point index first (stable sort; the official unstable ``argsort`` promises no tie order).
    Each pass walks the ranking with radius r and accepts a candidate iff its distance to every
    landmark selected so far (this pass included) is >= r; after each pass r *= radius_decay; stop at
    N. Hence the first k of an N-set are the k-set. Exactly the naive O(N*M) loop, but each acceptance
    blocks its r-ball of candidates with one k-d tree query.
    """
    cfg = cfg or SelectionConfig()
    xyz = _finite_float_array("xyz", xyz, (None, 3))
    num_points = len(xyz)
    scores = np.asarray(scores, dtype=np.float64)
    candidates = np.asarray(candidates)
    if scores.shape != (num_points,) or candidates.shape != (num_points,) or candidates.dtype != bool:
        raise LandmarkSelectionError(
            f"scores must be ({num_points},) floats and candidates a ({num_points},) bool mask; got "
            f"{scores.shape} and {candidates.shape} {candidates.dtype}")
    _check_num_landmarks(num_landmarks)
    candidate_ids = np.flatnonzero(candidates)
    if not np.all(np.isfinite(scores[candidate_ids])):
        raise LandmarkSelectionError("scores of candidate points must be finite")
    if len(candidate_ids) < num_landmarks:
        raise NotEnoughLandmarkCandidatesError(num_landmarks, len(candidate_ids))

    ranking = candidate_ids[np.argsort(-scores[candidate_ids], kind="stable")]
    ranked_xyz = xyz[ranking]
    # Coincident candidates block each other at every radius; without this check the passes never end.
    distinct = len(np.unique(ranked_xyz, axis=0))
    if distinct < num_landmarks:
        raise NotEnoughLandmarkCandidatesError(num_landmarks, len(candidate_ids), distinct_positions=distinct)

    tree = cKDTree(ranked_xyz)
    chosen: list[int] = []  # positions in ``ranking``
    radius = float(cfg.initial_radius)
    while len(chosen) < num_landmarks:
        if radius * radius == 0.0:  # unreachable for metric data: distinct points closer than 1e-154 m
            raise LandmarkSelectionError("greedy radius underflowed; candidate positions are too close")
        blocked = np.zeros(len(ranking), dtype=bool)
        if chosen:  # landmarks of earlier passes block their balls (and themselves, at distance 0)
            blocked[_strictly_within(tree, ranked_xyz, ranked_xyz[chosen], radius)] = True
        for pos in np.flatnonzero(~blocked):
            if blocked[pos]:  # blocked by a landmark accepted earlier in this pass
                continue
            chosen.append(int(pos))
            if len(chosen) == num_landmarks:
                break
            blocked[_strictly_within(tree, ranked_xyz, ranked_xyz[pos], radius)] = True
        radius *= cfg.radius_decay
    return ranking[np.asarray(chosen, dtype=np.int64)]


def select_from_model(xyz, track_offsets, track_images, R, t, session, num_landmarks: int,
                      cfg: SelectionConfig | None = None) -> tuple[np.ndarray, PointStatistics]:
    """Statistics -> saliency -> candidate filter -> greedy (docs/official_code.md §2): the pipeline's entry point.

    Returns (indices (N,) into ``xyz`` in selection order, the statistics of all P points).
    ``max_session`` is the number of distinct sessions over all SfM images, as in the official code.
    """
    cfg = cfg or SelectionConfig()
    _check_num_landmarks(num_landmarks)
    stats = point_statistics(xyz, track_offsets, track_images, R, t, session,
                             compat_angular_span=cfg.compat_angular_span)
    max_session = len(np.unique(np.asarray(session)))
    scores = saliency_score(stats, max(max_session, 1))
    masks = _filter_masks(stats, cfg)
    candidates = np.logical_and.reduce(list(masks.values()))
    if candidates.sum() < num_landmarks:
        counts = {"all points": len(stats), **{k: int(m.sum()) for k, m in masks.items()},
                  "all filters": int(candidates.sum())}
        raise NotEnoughLandmarkCandidatesError(num_landmarks, int(candidates.sum()), counts)
    selected = select_landmarks(xyz, scores, candidates, num_landmarks, cfg)
    if cfg.coverage_target is not None:
        selected = order_by_coverage(selected, track_offsets, track_images, cfg.coverage_target)
    return selected, stats


def order_by_coverage(selected, track_offsets, track_images, target: int) -> np.ndarray:
    """Reorder ``selected`` (N,) SfM point indices so that every prefix covers the SfM images evenly; returns (N,).

    Greedy on a saturating coverage: the next landmark is the one seen (by its SfM track) in the most images that
    see fewer than ``target`` landmarks of those already ordered; ties keep the selection order. The set is the
    same, so the first k landmarks still are a k-set (ensembles take prefixes), but images the spread-out
    selection leaves with few landmarks get theirs first: the official order can leave an image that sees one
    wall close up with a handful of the first 300 while open views see many more. Counting against the target
    (not plain totals) stops images that already see enough from drawing more.
    """
    selected = _int_array("selected", selected)
    images = _int_array("track_images", track_images)
    num_images = int(images.max()) + 1 if len(images) else 0
    # landmark x SfM image (duplicates merged): the SfM-track labels with every SfM image its own frame
    seen = sfm_visibility(selected, track_offsets, images, np.arange(num_images), num_images)
    count = np.zeros(num_images, dtype=np.int64)  # landmarks ordered so far, per image
    left = np.ones(len(selected), dtype=bool)
    order = np.empty(len(selected), dtype=np.int64)
    for k in range(len(selected)):
        gain = (seen & (count < target)).sum(axis=1)
        gain[~left] = -1
        pick = int(np.argmax(gain))  # the first maximum: the earliest in selection order
        order[k] = pick
        left[pick] = False
        count += seen[pick]
    return selected[order]


# ----------------------------------------------------------------------------------------------
# SfM-track visibility
# ----------------------------------------------------------------------------------------------


def sfm_visibility(selected, track_offsets, track_images, image_to_frame, num_frames: int) -> np.ndarray:
    """Visibility from SfM tracks (``SaveLandmarksAndVisibilityMask``), (N, num_frames) bool.

    Landmark i (SfM point ``selected[i]``) is visible in frame j iff its track contains an SfM image k
    with ``image_to_frame[k] == j``; ``image_to_frame`` (I,) holds -1 for SfM images not in the scene
    (the official script maps only the train images).
    """
    image_to_frame = _int_array("image_to_frame", image_to_frame)
    if not isinstance(num_frames, int | np.integer) or num_frames < 0:
        raise LandmarkSelectionError(f"num_frames must be a non-negative integer, got {num_frames!r}")
    if len(image_to_frame) and (image_to_frame.min() < -1 or image_to_frame.max() >= num_frames):
        raise LandmarkSelectionError(f"image_to_frame values must be -1 or frame indices in "
                                     f"[0, {num_frames}), got values in "
                                     f"[{image_to_frame.min()}, {image_to_frame.max()}]")
    offsets = _int_array("track_offsets", track_offsets)
    if len(offsets) == 0:
        raise LandmarkSelectionError("track_offsets must have length P+1 >= 1")
    offsets, images = _check_tracks(offsets, track_images, len(offsets) - 1, len(image_to_frame))
    selected = _int_array("selected", selected)
    num_points = len(offsets) - 1
    if len(selected) and (selected.min() < 0 or selected.max() >= num_points):
        raise LandmarkSelectionError(f"selected must index the {num_points} SfM points, "
                                     f"got values in [{selected.min()}, {selected.max()}]")

    starts, lengths = offsets[selected], offsets[selected + 1] - offsets[selected]
    row = np.repeat(np.arange(len(selected)), lengths)
    # Observation index of every (landmark, observation) pair: its track start plus its rank in the track.
    rank_in_track = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    frame = image_to_frame[images[np.repeat(starts, lengths) + rank_in_track]]
    visibility = np.zeros((len(selected), num_frames), dtype=bool)
    in_scene = frame >= 0
    visibility[row[in_scene], frame[in_scene]] = True
    return visibility
