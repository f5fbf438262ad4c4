"""Landmark selection: statistics vs a per-point loop, score and filter rules, greedy vs a naive loop,
SfM visibility."""

from __future__ import annotations

import numpy as np
import pytest

from sldstar.geometry import look_at
from sldstar.landmarks import (
    LandmarkSelectionError,
    NotEnoughLandmarkCandidatesError,
    PointStatistics,
    SelectionConfig,
    candidate_mask,
    order_by_coverage,
    point_statistics,
    saliency_score,
    select_from_model,
    select_landmarks,
    sfm_visibility,
)

# ----------------------------------------------------------------------------------------------
# Independent references (deliberately plain loops)
# ----------------------------------------------------------------------------------------------


def naive_greedy(xyz, scores, candidates, num_landmarks, initial_radius=5.0, decay=0.5):
    """The official greedy, written as the plain O(N*M) loop (Python's sort is stable)."""
    order = sorted(np.flatnonzero(candidates).tolist(), key=lambda i: -scores[i])
    selected: list[int] = []
    radius = initial_radius
    while len(selected) < num_landmarks:
        for c in order:
            if all(np.linalg.norm(xyz[c] - xyz[s]) >= radius for s in selected):
                selected.append(c)
                if len(selected) == num_landmarks:
                    break
        radius *= decay
    return np.array(selected)


def loop_statistics(xyz, offsets, images, R, t, session, compat):
    """Per-point statistics with a loop over points and observations."""
    out = {k: [] for k in ("n", "mean", "std", "timespan", "span")}
    for p in range(len(xyz)):
        obs = images[offsets[p]:offsets[p + 1]]
        X = xyz[p]
        depths, H = [], np.zeros((3, 3))
        for i in obs:
            depths.append((R[i] @ X + t[i])[2])
            ray = R[i].T @ (X - t[i]) if compat else X - (-R[i].T @ t[i])
            b = ray / np.linalg.norm(ray)
            H += np.eye(3) - np.outer(b, b)
        out["n"].append(len(obs))
        out["timespan"].append(len({int(session[i]) for i in obs}))
        if len(obs) == 0:
            out["mean"].append(np.nan)
            out["std"].append(np.nan)
            out["span"].append(0.0)
            continue
        out["mean"].append(np.mean(depths))
        out["std"].append(np.std(depths))
        H /= len(obs)
        lam = np.linalg.eigvalsh((H + H.T) / 2)
        out["span"].append(np.arccos(np.clip(1 - 2 * lam.min() / lam.max(), 0, 1)))
    return {k: np.array(v) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# Synthetic models
# ----------------------------------------------------------------------------------------------


def random_model(rng, num_points=60, num_images=12, max_track=9):
    """Random cameras looking into a 6x4x3 m room, random tracks with duplicates and one empty track."""
    room = np.array([6.0, 4.0, 3.0])
    xyz = rng.random((num_points, 3)) * room
    poses = [look_at(rng.random(3) * room, room / 2 + rng.normal(0, 0.5, 3)) for _ in range(num_images)]
    R = np.stack([p[0] for p in poses])
    t = np.stack([p[1] for p in poses])
    session = rng.integers(10, 14, num_images)  # arbitrary ids, not 0..S-1
    lengths = rng.integers(1, max_track + 1, num_points)
    lengths[3] = 0
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    images = rng.integers(0, num_images, offsets[-1])  # duplicates happen
    return xyz, offsets, images, R, t, session


def cameras_looking_at(target, eyes):
    poses = [look_at(eye, target) for eye in eyes]
    return np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses])


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compat", [False, True])
def test_statistics_match_per_point_loop(compat):
    rng = np.random.default_rng(7)
    xyz, offsets, images, R, t, session = random_model(rng)
    stats = point_statistics(xyz, offsets, images, R, t, session, compat_angular_span=compat)
    ref = loop_statistics(xyz, offsets, images, R, t, session, compat)
    np.testing.assert_array_equal(stats.track_length, ref["n"])
    np.testing.assert_array_equal(stats.timespan, ref["timespan"])
    np.testing.assert_allclose(stats.depth_mean, ref["mean"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(stats.depth_std, ref["std"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(stats.angular_span, ref["span"], atol=1e-7)
    assert np.isnan(stats.depth_mean[3]) and stats.angular_span[3] == 0.0 and stats.timespan[3] == 0
    assert len(stats) == len(xyz)


def test_two_cameras_hand_made_point():
    """Cameras at distances 2 m and 4 m, rays 0.8 rad apart, two sessions."""
    X = np.array([1.0, 2.0, 0.5])
    theta = 0.8
    eyes = [X + 2.0 * np.array([1.0, 0.0, 0.0]), X + 4.0 * np.array([np.cos(theta), np.sin(theta), 0.0])]
    R, t = cameras_looking_at(X, eyes)
    stats = point_statistics(X[None], [0, 2], [0, 1], R, t, [3, 5])
    assert stats.track_length[0] == 2 and stats.timespan[0] == 2
    np.testing.assert_allclose(stats.depth_mean[0], 3.0, atol=1e-12)
    np.testing.assert_allclose(stats.depth_std[0], 1.0, atol=1e-12)  # population std of {2, 4}
    np.testing.assert_allclose(stats.angular_span[0], theta, atol=1e-7)


def test_cameras_on_a_circle_span_half_pi_and_duplicates_count():
    X = np.array([0.0, 0.0, 1.0])
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    eyes = X + 3.0 * np.stack([np.cos(angles), np.sin(angles), np.zeros(8)], axis=1)
    R, t = cameras_looking_at(X, eyes)
    # Observations: all 8 cameras plus camera 0 once more (duplicates count in n, not in timespan).
    images = np.r_[np.arange(8), 0]
    stats = point_statistics(X[None], [0, 9], images, R, t, np.zeros(8, int))
    assert stats.track_length[0] == 9 and stats.timespan[0] == 1
    np.testing.assert_allclose(stats.depth_mean[0], 3.0, atol=1e-12)
    np.testing.assert_allclose(stats.depth_std[0], 0.0, atol=1e-12)
    # Eight rays spread evenly in a plane: mean(b b^T) has eigenvalues 1/2, 1/2, 0, so H has 1/2, 1/2, 1
    # and span = arccos(1 - 2 * 1/2) = pi/2.
    stats8 = point_statistics(X[None], [0, 8], np.arange(8), R, t, np.zeros(8, int))
    np.testing.assert_allclose(stats8.angular_span[0], np.pi / 2, atol=1e-7)
    # The duplicate of camera 0 tilts the mean towards its ray: the span drops below pi/2.
    assert stats.angular_span[0] < np.pi / 2 - 1e-3


def test_compat_angular_span_differs_where_expected():
    # A camera rotating at the origin: every true ray is X - 0, so the true span is 0; the official
    # R^T (X - t) = R^T X rotates with the camera.
    X = np.array([0.0, 0.0, 4.0])
    R0, _ = look_at(np.zeros(3), [0.0, 0.0, 1.0])
    R1, _ = look_at(np.zeros(3), [1.0, 0.0, 1.0])
    R, t = np.stack([R0, R1]), np.zeros((2, 3))
    fixed = point_statistics(X[None], [0, 2], [0, 1], R, t, [0, 0])
    compat = point_statistics(X[None], [0, 2], [0, 1], R, t, [0, 0], compat_angular_span=True)
    np.testing.assert_allclose(fixed.angular_span[0], 0.0, atol=1e-7)
    b0, b1 = R0.T @ X, R1.T @ X
    expected = np.arccos(b0 @ b1 / np.linalg.norm(b0) / np.linalg.norm(b1))
    np.testing.assert_allclose(compat.angular_span[0], expected, atol=1e-7)
    assert expected > 0.5
    # With R = I and X at the origin the bug only flips the ray's sign, which the span ignores.
    eyes = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]])
    R_id, t_id = np.repeat(np.eye(3)[None], 3, axis=0), -eyes
    a = point_statistics(np.zeros((1, 3)), [0, 3], [0, 1, 2], R_id, t_id, [0, 0, 0])
    b = point_statistics(np.zeros((1, 3)), [0, 3], [0, 1, 2], R_id, t_id, [0, 0, 0], compat_angular_span=True)
    np.testing.assert_allclose(a.angular_span, b.angular_span, atol=1e-12)
    assert a.angular_span[0] > 0.5


def test_bad_model_arrays_raise():
    rng = np.random.default_rng(0)
    xyz, offsets, images, R, t, session = random_model(rng, num_points=5, num_images=3)
    bad_xyz = xyz.copy()
    bad_xyz[2, 1] = np.nan
    with pytest.raises(LandmarkSelectionError, match="xyz contains NaN"):
        point_statistics(bad_xyz, offsets, images, R, t, session)
    bad_R = R.copy()
    bad_R[1, 0, 0] = np.inf
    with pytest.raises(LandmarkSelectionError, match="R contains NaN or inf"):
        point_statistics(xyz, offsets, images, bad_R, t, session)
    with pytest.raises(LandmarkSelectionError, match="track_offsets"):
        point_statistics(xyz, offsets[:-1], images, R, t, session)
    with pytest.raises(LandmarkSelectionError, match="track_images must index the 3 SfM images"):
        point_statistics(xyz, offsets, images + 3, R, t, session)
    with pytest.raises(LandmarkSelectionError, match=r"t must have shape \(3, 3\)"):
        point_statistics(xyz, offsets, images, R, t[:2], session)


# ----------------------------------------------------------------------------------------------
# Score and filter
# ----------------------------------------------------------------------------------------------


def make_stats(n, mean, std, timespan, span):
    return PointStatistics(*(np.asarray(v) for v in (n, mean, std, timespan, span)))


def test_saliency_score_formula():
    stats = make_stats([32, 4, 0], [2.0, 1.0, np.nan], [1.0, 3.0, np.nan], [2, 1, 0], [0.5, 0.1, 0.0])
    score = saliency_score(stats, max_session=4)
    np.testing.assert_allclose(score[:2], [0.5 + 0.25 * 5 + 0.5 + 0.5, 1.0 + 0.25 * 2 + 0.25 + 0.1])
    assert score[2] == -np.inf
    no_time = saliency_score(stats, max_session=None)
    np.testing.assert_allclose(no_time[:2], score[:2] - np.array([0.5, 0.25]))
    with pytest.raises(LandmarkSelectionError, match="max_session"):
        saliency_score(stats, 0)


def test_candidate_filters_are_strict_where_the_official_code_is():
    stats = make_stats(
        n=[25, 26, 26, 26, 26, 26, 0],
        mean=[5.0, 5.0, 10.0, 5.0, -1.0, 9.99, np.nan],
        std=[1.0] * 6 + [np.nan],
        timespan=[1] * 7,
        span=[0.5, 0.5, 0.5, 0.3, 0.5, 0.30001, 0.0],
    )
    np.testing.assert_array_equal(candidate_mask(stats), [False, True, False, False, False, True, False])
    relaxed = SelectionConfig(min_track_length=24, max_depth_mean=10.5, min_angular_span=0.2, min_timespan=2)
    assert not candidate_mask(stats, relaxed).any()  # timespan 1 < 2 everywhere


def test_config_rejects_nonsense():
    with pytest.raises(LandmarkSelectionError, match="radius_decay"):
        SelectionConfig(radius_decay=1.0)
    with pytest.raises(LandmarkSelectionError, match="initial_radius"):
        SelectionConfig(initial_radius=0.0)
    for target in (0, -3, 1.5, True):
        with pytest.raises(LandmarkSelectionError, match="coverage_target"):
            SelectionConfig(coverage_target=target)


# ----------------------------------------------------------------------------------------------
# Greedy
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_greedy_equals_naive_loop_with_ties(seed):
    rng = np.random.default_rng(seed)
    xyz = rng.random((300, 3)) * np.array([12.0, 8.0, 3.0])
    scores = np.round(rng.random(300) * 4) / 4  # five score levels: many ties
    candidates = rng.random(300) < 0.8
    num_landmarks = int(rng.integers(20, candidates.sum()))
    cfg = SelectionConfig(initial_radius=float(rng.choice([5.0, 3.0])))
    fast = select_landmarks(xyz, scores, candidates, num_landmarks, cfg)
    np.testing.assert_array_equal(fast, naive_greedy(xyz, scores, candidates, num_landmarks,
                                                     cfg.initial_radius))


def test_greedy_accepts_candidates_at_exactly_the_radius():
    # A 1.25 m grid: distances equal to the radii 5, 2.5, 1.25 occur exactly.
    g = np.arange(9) * 1.25
    xyz = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    scores = -np.hypot(xyz[:, 0] - 5, xyz[:, 1] - 5)  # best at the centre, rings of exact ties
    candidates = np.ones(len(xyz), dtype=bool)
    fast = select_landmarks(xyz, scores, candidates, 60)
    np.testing.assert_array_equal(fast, naive_greedy(xyz, scores, candidates, 60))
    # The centre, then the four points at exactly 5 m on the axes come first (distance == r accepted).
    centre = int(np.flatnonzero((xyz[:, 0] == 5) & (xyz[:, 1] == 5))[0])
    assert fast[0] == centre
    np.testing.assert_allclose(np.linalg.norm(xyz[fast[1:5]] - xyz[centre], axis=1), 5.0)


def test_prefix_property_and_spacing():
    rng = np.random.default_rng(3)
    xyz = rng.random((2000, 3)) * np.array([30.0, 20.0, 3.0])
    scores = rng.random(2000)
    candidates = np.ones(2000, dtype=bool)
    small = select_landmarks(xyz, scores, candidates, 50)
    large = select_landmarks(xyz, scores, candidates, 100)
    np.testing.assert_array_equal(large[:50], small)
    assert len(np.unique(large)) == 100
    assert large[0] == np.argmax(scores)
    # A 30 x 20 m room holds well over 8 points 5 m apart, so the first 8 come from the 5 m pass.
    first = xyz[large[:8]]
    d = np.linalg.norm(first[:, None] - first[None], axis=-1) + np.eye(8) * 99
    assert d.min() >= 5.0


def test_not_enough_candidates_raises_instead_of_looping():
    xyz = np.random.default_rng(0).random((10, 3))
    scores = np.arange(10.0)
    candidates = np.zeros(10, dtype=bool)
    candidates[:4] = True
    with pytest.raises(NotEnoughLandmarkCandidatesError, match="requested 5 landmarks but only 4"):
        select_landmarks(xyz, scores, candidates, 5)
    # Coincident candidates can never both be selected: 6 candidates, 3 positions.
    dup = np.repeat(xyz[:3], 2, axis=0)
    with pytest.raises(NotEnoughLandmarkCandidatesError, match="only 3 distinct positions"):
        select_landmarks(dup, np.zeros(6), np.ones(6, dtype=bool), 4)
    np.testing.assert_array_equal(np.sort(select_landmarks(dup, np.zeros(6), np.ones(6, dtype=bool), 3)),
                                  [0, 2, 4])
    assert issubclass(NotEnoughLandmarkCandidatesError, ValueError)


def test_greedy_rejects_bad_input():
    xyz = np.random.default_rng(0).random((10, 3))
    mask = np.ones(10, dtype=bool)
    with pytest.raises(LandmarkSelectionError, match="scores of candidate points must be finite"):
        select_landmarks(xyz, np.r_[np.nan, np.zeros(9)], mask, 3)
    with pytest.raises(LandmarkSelectionError, match="bool mask"):
        select_landmarks(xyz, np.zeros(10), np.arange(10), 3)
    with pytest.raises(LandmarkSelectionError, match="num_landmarks"):
        select_landmarks(xyz, np.zeros(10), mask, 0)
    bad = xyz.copy()
    bad[0, 0] = np.inf
    with pytest.raises(LandmarkSelectionError, match="xyz contains NaN or inf"):
        select_landmarks(bad, np.zeros(10), mask, 3)


# ----------------------------------------------------------------------------------------------
# End to end and visibility
# ----------------------------------------------------------------------------------------------


def test_select_from_model_composes_the_stages():
    rng = np.random.default_rng(11)
    xyz, offsets, images, R, t, session = random_model(rng, num_points=400, num_images=20, max_track=12)
    cfg = SelectionConfig(min_track_length=3, max_depth_mean=8.0, min_angular_span=0.05, initial_radius=2.0)
    indices, stats = select_from_model(xyz, offsets, images, R, t, session, 30, cfg)
    expected_stats = point_statistics(xyz, offsets, images, R, t, session)
    np.testing.assert_allclose(stats.angular_span, expected_stats.angular_span)
    scores = saliency_score(expected_stats, len(np.unique(session)))
    mask = candidate_mask(expected_stats, cfg)
    np.testing.assert_array_equal(indices, naive_greedy(xyz, scores, mask, 30, 2.0))


def naive_coverage_order(selected, offsets, images, target):
    """order_by_coverage as a plain loop over landmarks and image sets."""
    seen = {int(p): set(images[offsets[p]:offsets[p + 1]].tolist()) for p in selected}
    count: dict[int, int] = {}
    left, order = [int(p) for p in selected], []
    while left:
        gains = [sum(count.get(i, 0) < target for i in seen[p]) for p in left]
        best = left[gains.index(max(gains))]
        order.append(best)
        left.remove(best)
        for i in seen[best]:
            count[i] = count.get(i, 0) + 1
    return np.array(order)


def test_coverage_order_serves_the_images_with_few_landmarks_first():
    # points 0 and 1 are seen in images 0-2 (twice in image 2: duplicates count once), point 2 in image 3 alone
    offsets = np.array([0, 4, 7, 8])
    images = np.array([0, 1, 2, 2, 0, 1, 2, 3])
    selected = np.array([0, 1, 2])  # the official (spread, saliency) order
    # one landmark an image is enough: once point 0 covers images 0-2, image 3 alone still gains
    np.testing.assert_array_equal(order_by_coverage(selected, offsets, images, 1), [0, 2, 1])
    # two an image: point 1 still serves three images, point 2 one
    np.testing.assert_array_equal(order_by_coverage(selected, offsets, images, 2), [0, 1, 2])
    # equal gains keep the selection order
    np.testing.assert_array_equal(order_by_coverage(np.array([1, 0, 2]), offsets, images, 2), [1, 0, 2])


@pytest.mark.parametrize("target", [1, 3, 10])
def test_coverage_order_equals_naive_loop(target):
    rng = np.random.default_rng(target)
    xyz, offsets, images, R, t, session = random_model(rng, num_points=200, num_images=15, max_track=12)
    selected = rng.permutation(200)[:60]
    order = order_by_coverage(selected, offsets, images, target)
    np.testing.assert_array_equal(order, naive_coverage_order(selected, offsets, images, target))
    assert sorted(order.tolist()) == sorted(selected.tolist())


def test_select_from_model_coverage_target_reorders_the_same_set():
    rng = np.random.default_rng(11)
    xyz, offsets, images, R, t, session = random_model(rng, num_points=400, num_images=20, max_track=12)
    cfg = SelectionConfig(min_track_length=3, max_depth_mean=8.0, min_angular_span=0.05, initial_radius=2.0)
    official, _ = select_from_model(xyz, offsets, images, R, t, session, 30, cfg)
    cfg.coverage_target = 4
    covered, _ = select_from_model(xyz, offsets, images, R, t, session, 30, cfg)
    np.testing.assert_array_equal(covered, order_by_coverage(official, offsets, images, 4))
    assert not np.array_equal(covered, official)


def test_select_from_model_reports_each_filter():
    rng = np.random.default_rng(1)
    xyz, offsets, images, R, t, session = random_model(rng, num_points=50, num_images=6)
    with pytest.raises(NotEnoughLandmarkCandidatesError) as info:
        select_from_model(xyz, offsets, images, R, t, session, 10)  # n > 25 never holds here
    message = str(info.value)
    assert "track_length > 25 (min_track_length): 0" in message
    assert "all points: 50" in message and "min_angular_span" in message and "max_depth_mean" in message
    assert info.value.filter_counts["all filters"] == 0 and info.value.requested == 10


def test_sfm_visibility_toy_tracks():
    # 4 points; SfM images 0..4 map to frames [2, -1, 0, 1, 2] (image 1 is not in the scene).
    offsets = np.array([0, 3, 3, 5, 8])
    images = np.array([0, 1, 2,   3, 3,   1, 4, 0])
    image_to_frame = np.array([2, -1, 0, 1, 2])
    vis = sfm_visibility([3, 0, 1, 2], offsets, images, image_to_frame, num_frames=4)
    expected = np.array([
        [0, 0, 1, 0],  # point 3: images 1 (dropped), 4 -> frame 2, 0 -> frame 2
        [1, 0, 1, 0],  # point 0: images 0, 1, 2 -> frames 2, -, 0
        [0, 0, 0, 0],  # point 1: empty track
        [0, 1, 0, 0],  # point 2: image 3 twice -> frame 1
    ], dtype=bool)
    np.testing.assert_array_equal(vis, expected)
    assert vis.dtype == bool and vis.shape == (4, 4)
    with pytest.raises(LandmarkSelectionError, match="image_to_frame values"):
        sfm_visibility([0], offsets, images, image_to_frame, num_frames=2)
    with pytest.raises(LandmarkSelectionError, match="selected must index the 4 SfM points"):
        sfm_visibility([4], offsets, images, image_to_frame, num_frames=4)
