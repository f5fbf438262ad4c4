"""Pose solver: PROSAC + weighted refinement, the official P3P baseline, and the failure paths."""

import importlib.util

import cv2
import numpy as np
import pytest

from sldstar.geometry import bearings, intrinsics_matrix, look_at, pose_error, project
from sldstar.localization.p3p_official import official_ransac, p3p_ke
from sldstar.localization.solver import (
    PoseResult,
    SolverConfig,
    SolverInputError,
    _refine_reselecting,
    one_per_group,
    ransac_threshold_px,
    refine_pose_weighted,
    reprojection_errors,
    solve_pose,
)

WIDTH, HEIGHT = 640, 352
K = intrinsics_matrix(450.0, 440.0, 320.0, 176.0)  # Indoor-6 at 640x352 has f ~ 450 px
# Native Indoor-6 resolution. With 50 inliers at 1 px noise, f = 450 px puts even the oracle fit (L2 on the
# true inliers from the true pose) at ~0.1 deg in the worst of 50 draws; f = 900 px leaves a 2x margin
# for the 0.1 deg bound.
FULL_SIZE = (1280, 720)
K_FULL = intrinsics_matrix(900.0, 900.0, 640.0, 360.0)


def random_pose(rng):
    eye = rng.uniform(-2.0, 2.0, 3)
    target = eye + np.array([rng.uniform(-1, 1), 5.0, rng.uniform(-0.5, 0.5)]) * rng.choice([-1, 1])
    return look_at(eye, target, up=(0.0, 0.0, 1.0))


def make_problem(rng, num, outlier_fraction=0.5, noise_px=1.0, K=K, size=(WIDTH, HEIGHT)):
    """A random camera and ``num`` matches: inliers with pixel noise and high peaks v in [0.6, 1],
    outliers with uniformly random pixels and low peaks v in [0.3, 0.5] (the paper's v > 0.3 pruning)."""
    R, t = random_pose(rng)
    pixels = rng.uniform([0, 0], size, (num, 2))
    depth = rng.uniform(2.0, 10.0, num)
    rays = np.concatenate([pixels, np.ones((num, 1))], 1) @ np.linalg.inv(K).T
    xyz = (rays * depth[:, None] - t) @ R  # camera -> world
    observed = pixels + rng.normal(0.0, noise_px, (num, 2))
    outlier = rng.random(num) < outlier_fraction
    observed[outlier] = rng.uniform([0, 0], size, (outlier.sum(), 2))
    peak = np.where(outlier, rng.uniform(0.3, 0.5, num), rng.uniform(0.6, 1.0, num))
    return R, t, observed, xyz, peak, outlier


def test_prosac_recovers_all_poses_with_low_weight_outliers():
    rng = np.random.default_rng(42)
    cfg = SolverConfig()
    errors, oracle, inlier_recall, outlier_accept = [], [], [], []
    for _ in range(50):
        num = int(rng.integers(100, 301))
        R, t, uv, xyz, peak, outlier = make_problem(rng, num, K=K_FULL, size=FULL_SIZE)
        result = solve_pose(uv, xyz, K_FULL, peak**cfg.weight_exponent, cfg)
        assert isinstance(result, PoseResult) and result.success, result.reason
        errors.append(pose_error(result.R, result.t, R, t))
        best = refine_pose_weighted(R, t, uv, xyz, K_FULL, np.ones(num), ~outlier, loss="l2", iterations=50)
        oracle.append(pose_error(*best, R, t))
        assert result.inliers.shape == (num,) and result.num_inliers == result.inliers.sum()
        inlier_recall.append(result.inliers[~outlier].mean())
        outlier_accept.append(result.inliers[outlier].mean())
        assert set(result.timings) == {"ransac", "refine"} and result.timings["refine"] > 0
    errors, oracle = np.array(errors), np.array(oracle)
    assert np.all(errors[:, 0] < 0.1), errors[:, 0].max()  # degrees
    assert np.all(errors[:, 1] < 0.01), errors[:, 1].max()  # metres
    # Close to the statistical limit: within 15 % of the oracle (L2 on the true inliers from the true pose).
    assert errors.mean(0)[0] < 1.15 * oracle.mean(0)[0] and errors.mean(0)[1] < 1.15 * oracle.mean(0)[1]
    # 1 px Gaussian noise, 4 px threshold: nearly all true inliers kept, random pixels rarely accepted.
    assert np.mean(inlier_recall) > 0.99
    assert np.mean(outlier_accept) < 0.02


def test_solver_is_deterministic_and_angular_threshold_converts_through_f():
    rng = np.random.default_rng(3)
    _, _, uv, xyz, peak, _ = make_problem(rng, 150)
    a = solve_pose(uv, xyz, K, peak**2, SolverConfig(seed=7))
    b = solve_pose(uv, xyz, K, peak**2, SolverConfig(seed=7))
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    cfg = SolverConfig(ransac_threshold_deg=0.5)
    assert ransac_threshold_px(cfg, K) == pytest.approx(445.0 * np.tan(np.radians(0.5)))
    assert ransac_threshold_px(SolverConfig(), K) == 4.0


def test_weighted_l2_refinement_with_unit_weights_matches_opencv_lm():
    """Independent optimum: OpenCV's Levenberg-Marquardt PnP minimises the same unweighted squared error."""
    rng = np.random.default_rng(5)
    R, t, uv, xyz, _, _ = make_problem(rng, 80, outlier_fraction=0.0, noise_px=1.0)
    rvec0 = cv2.Rodrigues(R)[0] + 0.01
    t0 = t + 0.05
    R_ours, t_ours = refine_pose_weighted(cv2.Rodrigues(rvec0)[0], t0, uv, xyz, K, np.ones(80), loss="l2",
                                          iterations=50)
    _, rvec, tvec = cv2.solvePnP(xyz, uv, K, None, rvec0.copy(), t0.copy().reshape(3, 1),
                                 useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    rot, trans = pose_error(R_ours, t_ours, cv2.Rodrigues(rvec)[0], tvec.ravel())
    assert rot < 1e-5 and trans < 1e-6


def test_integer_weights_equal_duplicated_matches():
    rng = np.random.default_rng(6)
    R, t, uv, xyz, _, _ = make_problem(rng, 40, outlier_fraction=0.0, noise_px=2.0)
    counts = rng.integers(1, 4, 40)
    start_R, start_t = cv2.Rodrigues(cv2.Rodrigues(R)[0] + 0.02)[0], t - 0.1
    weighted = refine_pose_weighted(start_R, start_t, uv, xyz, K, counts.astype(float), loss="l2",
                                    iterations=50)
    duplicated = refine_pose_weighted(start_R, start_t, np.repeat(uv, counts, 0), np.repeat(xyz, counts, 0), K,
                                      np.ones(counts.sum()), loss="l2", iterations=50)
    rot, trans = pose_error(*weighted, *duplicated)
    assert rot < 1e-6 and trans < 1e-7


def test_weighted_refinement_beats_unweighted_when_noisy_points_have_low_weight():
    rng = np.random.default_rng(7)
    weighted_err, unweighted_err = [], []
    for _ in range(20):
        R, t, uv, xyz, _, _ = make_problem(rng, 120, outlier_fraction=0.0, noise_px=0.3)
        noisy = np.arange(120) < 60
        # Half the matches are poor: 3 px noise plus a common 2 px bias, but still within RANSAC range.
        uv[noisy] += rng.normal(0.0, 3.0, (60, 2)) + np.array([2.0, -2.0])
        weights = np.where(noisy, 0.3, 1.0) ** 2
        start = (cv2.Rodrigues(cv2.Rodrigues(R)[0] + 0.005)[0], t + 0.02)
        for loss in ("l2", "huber"):
            ours = refine_pose_weighted(*start, uv, xyz, K, weights, loss=loss, scale=2.0)
            plain = refine_pose_weighted(*start, uv, xyz, K, np.ones(120), loss=loss, scale=2.0)
            weighted_err.append(pose_error(*ours, R, t))
            unweighted_err.append(pose_error(*plain, R, t))
    weighted_err, unweighted_err = np.array(weighted_err), np.array(unweighted_err)
    assert weighted_err[:, 0].mean() < 0.5 * unweighted_err[:, 0].mean()
    assert weighted_err[:, 1].mean() < 0.5 * unweighted_err[:, 1].mean()


def test_robust_losses_resist_gross_errors_that_l2_does_not():
    rng = np.random.default_rng(8)
    R, t, uv, xyz, _, _ = make_problem(rng, 100, outlier_fraction=0.0, noise_px=0.5)
    uv[:8] += 40.0  # inliers of a loose RANSAC gone bad: equal weights, large error
    start = (R, t)
    errors = {loss: pose_error(*refine_pose_weighted(*start, uv, xyz, K, np.ones(100), loss=loss, scale=2.0), R, t)
              for loss in ("l2", "huber", "cauchy")}
    assert errors["huber"][0] < 0.5 * errors["l2"][0]
    assert errors["cauchy"][0] < 0.5 * errors["l2"][0]
    assert errors["cauchy"][1] < 0.01


def test_refinement_masks_and_degenerate_sizes():
    rng = np.random.default_rng(9)
    R, t, uv, xyz, _, outlier = make_problem(rng, 60, outlier_fraction=0.3, noise_px=0.5)
    start = (cv2.Rodrigues(cv2.Rodrigues(R)[0] + 0.01)[0], t + 0.03)
    refined = refine_pose_weighted(*start, uv, xyz, K, np.ones(60), mask_D=~outlier, loss="l2")
    assert pose_error(*refined, R, t)[0] < 0.05
    few = np.zeros(60, dtype=bool)
    few[:2] = True
    same = refine_pose_weighted(*start, uv, xyz, K, np.ones(60), mask_D=few)
    np.testing.assert_array_equal(same[0], start[0])
    with pytest.raises(SolverInputError, match="loss"):
        refine_pose_weighted(*start, uv, xyz, K, np.ones(60), loss="tukey")


@pytest.mark.parametrize("method", ["prosac", "official"])
def test_failure_paths_return_a_reason(method):
    cfg = SolverConfig(method=method)
    rng = np.random.default_rng(10)
    _, _, uv, xyz, peak, _ = make_problem(rng, 30, outlier_fraction=0.0)

    three = solve_pose(uv[:3], xyz[:3], K, peak[:3], cfg)
    assert not three.success and "too few detections" in three.reason
    assert three.inliers.shape == (3,) and not three.inliers.any() and np.isnan(three.R).all()

    nan_uv = np.full_like(uv, np.nan)
    all_nan = solve_pose(nan_uv, xyz, K, peak, cfg)
    assert not all_nan.success and "NaN" in all_nan.reason

    line = np.linspace(0, 1, 30)[:, None] * np.array([1.0, 2.0, 3.0]) + np.array([0.0, 0.0, 5.0])
    collinear = solve_pose(uv, line, K, peak, cfg)
    assert not collinear.success and "collinear" in collinear.reason

    empty = solve_pose(np.zeros((0, 2)), np.zeros((0, 3)), K, np.zeros(0), cfg)
    assert not empty.success and "too few" in empty.reason


def test_pure_outliers_fail_without_exception():
    rng = np.random.default_rng(11)
    _, _, uv, xyz, peak, _ = make_problem(rng, 40, outlier_fraction=0.0)
    shuffled = uv[rng.permutation(40)]
    for method in ("prosac", "official"):
        result = solve_pose(shuffled, xyz, K, peak, SolverConfig(method=method, refine=False))
        # Random 2D-3D pairs can agree by chance with a few points, never with most of them.
        assert not result.success or result.num_inliers < 12, (method, result.num_inliers)
        assert result.success or result.reason


def test_nan_rows_are_dropped_and_reported_as_outliers():
    rng = np.random.default_rng(12)
    R, t, uv, xyz, peak, _ = make_problem(rng, 120, outlier_fraction=0.2)
    uv[:5] = np.nan
    xyz[5:8] = np.inf
    result = solve_pose(uv, xyz, K, peak**2)
    assert result.success
    assert not result.inliers[:8].any()
    rot, trans = pose_error(result.R, result.t, R, t)
    assert rot < 0.1 and trans < 0.01


def test_official_baseline_recovers_clean_poses():
    rng = np.random.default_rng(13)
    cfg = SolverConfig(method="official")
    for _ in range(5):
        R, t, uv, xyz, peak, _ = make_problem(rng, 150, outlier_fraction=0.3, noise_px=0.5)
        result = solve_pose(uv, xyz, K, peak**2, cfg)
        assert result.success, result.reason
        rot, trans = pose_error(result.R, result.t, R, t)
        assert rot < 0.1 and trans < 0.01
        assert result.timings["ransac"] > 0 and result.timings["refine"] > 0


def test_p3p_ke_contains_the_true_pose():
    rng = np.random.default_rng(14)
    found = 0
    for _ in range(100):
        R, t, uv, xyz, _, _ = make_problem(rng, 3, outlier_fraction=0.0, noise_px=0.0)
        solutions = p3p_ke(bearings(uv, K), xyz)
        assert len(solutions) <= 4
        rays = bearings(uv, K)
        for R_s, t_s in solutions:  # every solution puts the 3 points on their lines of sight (either side)
            cosines = np.sum(rays * _unit(xyz @ R_s.T + t_s), axis=1)
            np.testing.assert_allclose(np.abs(cosines), 1.0, atol=1e-9)
        # Element-wise (arccos in the angular error turns round-off eps into sqrt(eps)).
        found += any(np.abs(R_s - R).max() < 1e-7 and np.abs(t_s - t).max() < 1e-6 for R_s, t_s in solutions)
    # Only the official degeneracy guards (e.g. |k3 . b3| < 1e-4) may drop the true pose.
    assert found >= 97


def test_official_ransac_inliers_follow_the_bearing_tolerance():
    rng = np.random.default_rng(15)
    R, t, uv, xyz, peak, outlier = make_problem(rng, 100, outlier_fraction=0.4, noise_px=0.5)
    rays = bearings(uv, K)
    R_est, t_est, inliers = official_ransac(rays, xyz, peak**2, np.random.default_rng(0))
    assert max(pose_error(R_est, t_est, R, t)) < 0.5
    cosines = np.sum(rays * _unit(xyz @ R_est.T + t_est), axis=1)
    np.testing.assert_array_equal(inliers, cosines > 1 - 1e-3)
    assert inliers[~outlier].all()


def _unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"method": "magsac"}, "method"),
        ({"refine_loss": "tukey"}, "refine_loss"),
        ({"ransac_threshold_px": 0.0}, "ransac_threshold_px"),
        ({"ransac_threshold_deg": 95.0}, "ransac_threshold_deg"),
        ({"confidence": 1.0}, "confidence"),
        ({"weight_exponent": -1.0}, "weight_exponent"),
        ({"min_detections": 3}, "min_detections"),
        ({"ransac_iterations": 0}, "ransac_iterations"),
        ({"refine_threshold_factors": [2.0, 3.0]}, "refine_threshold_factors"),
        ({"refine_threshold_factors": [0.5]}, "refine_threshold_factors"),
        ({"ransac_samplers": []}, "ransac_samplers"),
        ({"ransac_samplers": ["prosac", "prosac"]}, "ransac_samplers"),
        ({"ransac_samplers": ["magsac"]}, "ransac_samplers"),
        ({"ransac_samplers": "uniform"}, "ransac_samplers"),
    ],
)
def test_bad_config_raises(changes, match):
    with pytest.raises(SolverInputError, match=match):
        SolverConfig(**changes).validate()


def test_bad_shapes_raise():
    uv, xyz, w = np.zeros((10, 2)), np.zeros((10, 3)), np.ones(10)
    with pytest.raises(SolverInputError, match="xyz"):
        solve_pose(uv, xyz[:9], K, w)
    with pytest.raises(SolverInputError, match="weights"):
        solve_pose(uv, xyz, K, w[:9])
    with pytest.raises(SolverInputError, match="uv"):
        solve_pose(uv.T, xyz, K, w)
    with pytest.raises(SolverInputError, match="K"):
        solve_pose(uv, xyz, np.eye(4), w)


@pytest.mark.skipif(importlib.util.find_spec("poselib") is not None, reason="poselib is installed")
def test_poselib_method_needs_the_optional_package():
    with pytest.raises(SolverInputError, match="poselib"):
        SolverConfig(method="poselib").validate()


@pytest.mark.skipif(importlib.util.find_spec("poselib") is None, reason="optional poselib not installed")
def test_poselib_method_recovers_poses():
    rng = np.random.default_rng(16)
    for _ in range(5):
        R, t, uv, xyz, peak, _ = make_problem(rng, 200)
        result = solve_pose(uv, xyz, K, peak**2, SolverConfig(method="poselib"))
        assert result.success
        rot, trans = pose_error(result.R, result.t, R, t)
        assert rot < 0.1 and trans < 0.01


def test_reprojection_inliers_use_the_final_pose():
    rng = np.random.default_rng(17)
    R, t, uv, xyz, peak, _ = make_problem(rng, 100, outlier_fraction=0.3)
    result = solve_pose(uv, xyz, K, peak**2)
    projected, depth = project(xyz, result.R, result.t, K)
    expected = (np.linalg.norm(projected - uv, axis=1) < 4.0) & (depth > 0)
    np.testing.assert_array_equal(result.inliers, expected)


def test_wider_inlier_thresholds_recover_the_near_landmarks_a_far_fitting_pose_misses():
    """The failure seen on the synthetic val sessions: 20 far landmarks (5-7 m, 2 px noise, a narrow part of the
    image) fit by a pose 15 cm off, at which the 12 near ones (1.5 m, 0.5 px noise) are 22-33 px away, outside the
    12 px threshold. Refined on the far inliers, the pose stays at their optimum; re-selected at 4x, 3x, 2x, 1.5x the
    threshold first, it takes the near ones back in."""
    rng = np.random.default_rng(9)
    far, near = 20, 12
    depth = np.concatenate([rng.uniform(5.0, 7.0, far), rng.uniform(1.3, 1.7, near)])
    pixels = np.concatenate([rng.uniform([270, 140], [370, 210], (far, 2)),
                             rng.uniform([40, 40], [WIDTH - 40, HEIGHT - 40], (near, 2))])
    xyz = (np.concatenate([pixels, np.ones((far + near, 1))], 1) @ np.linalg.inv(K).T) * depth[:, None]
    noise = np.concatenate([np.full(far, 2.0), np.full(near, 0.5)])
    uv = pixels + rng.normal(0.0, 1.0, pixels.shape) * noise[:, None]  # the true pose is the identity
    weights, is_far = np.ones(far + near), np.arange(far + near) < far
    R0, t0 = refine_pose_weighted(np.eye(3), np.zeros(3), uv, xyz, K, weights, is_far, loss="l2", iterations=100)
    errors0 = np.linalg.norm(project(xyz, R0, t0, K)[0] - uv, axis=1)
    threshold = 12.0
    assert pose_error(R0, t0, np.eye(3), np.zeros(3))[1] > 0.1
    assert np.all(errors0[is_far] < threshold) and np.all((errors0[~is_far] > threshold + 5)
                                                          & (errors0[~is_far] < 4 * threshold))
    results = {}
    for factors in ([], [4.0, 3.0, 2.0, 1.5]):
        cfg = SolverConfig(ransac_threshold_px=threshold, refine_threshold_factors=factors)
        R, t, inliers = _refine_reselecting(R0, t0, uv, xyz, K, weights, errors0 < threshold, threshold, cfg)
        results[len(factors)] = (pose_error(R, t, np.eye(3), np.zeros(3))[1], inliers.sum())
    assert results[0][0] > 0.1 and results[0][1] == far  # the rounds at the threshold alone stay on the far fit
    assert results[4][0] < 0.02 and results[4][1] == far + near


def decoy_problem(rng, true_n=60, decoy_n=35, noise_n=20):
    """A camera whose 60 true matches have low peaks (v in [0.35, 0.6]) and 35 confident false detections (v in
    [0.8, 1]) that agree with each other: the same landmarks seen from a pose 67 cm away (a repeated structure),
    plus 20 random ones. Returns the true (R, t), uv, xyz and the peaks."""
    R, t, uv, xyz, _, _ = make_problem(rng, true_n + decoy_n + noise_n, outlier_fraction=0.0)
    decoys = slice(true_n, true_n + decoy_n)
    uv[decoys] = project(xyz[decoys], R, t + np.array([0.6, 0.0, 0.3]), K)[0] + rng.normal(0.0, 1.0, (decoy_n, 2))
    uv[true_n + decoy_n:] = rng.uniform([0, 0], (WIDTH, HEIGHT), (noise_n, 2))
    peak = np.concatenate([rng.uniform(0.35, 0.6, true_n), rng.uniform(0.8, 1.0, decoy_n),
                           rng.uniform(0.3, 0.5, noise_n)])
    return R, t, uv, xyz, peak


def test_a_uniform_sampler_after_prosac_finds_the_pose_that_confident_false_detections_hide():
    """The seed-9 failure: PROSAC draws from the confident decoys first, finds their consistent 35 and stops; a second,
    uniform run finds the 60 true matches, and the solver keeps the pose with more inliers."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        R, t, uv, xyz, peak = decoy_problem(rng)
        prosac = solve_pose(uv, xyz, K, peak**2, SolverConfig(ransac_samplers=["prosac"]))
        both = solve_pose(uv, xyz, K, peak**2, SolverConfig(ransac_samplers=["prosac", "uniform"]))
        assert prosac.success and pose_error(prosac.R, prosac.t, R, t)[1] > 0.3
        assert both.success and pose_error(both.R, both.t, R, t)[1] < 0.02
        assert both.num_inliers > prosac.num_inliers and both.inliers[:60].mean() > 0.95
        assert both.timings["ransac"] > 0 and both.timings["refine"] > 0


def test_samplers_keep_the_pose_with_the_most_inliers_whatever_their_order():
    rng = np.random.default_rng(1)
    R, t, uv, xyz, peak = decoy_problem(rng)
    a = solve_pose(uv, xyz, K, peak**2, SolverConfig(ransac_samplers=["prosac", "uniform"]))
    b = solve_pose(uv, xyz, K, peak**2, SolverConfig(ransac_samplers=["uniform", "prosac"]))
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)


def test_one_match_a_group_is_the_one_with_the_smallest_error():
    errors = np.array([3.0, 1.0, 2.0, 0.5, 9.0, 1.0])
    groups = np.array([7, 7, 7, 2, 2, 5])
    mask = np.array([True, True, True, False, True, True])
    # group 7: the 1 px match of three; group 2: the 0.5 px match is not masked, so the 9 px one; group 5 alone
    np.testing.assert_array_equal(one_per_group(errors, mask, groups), [False, True, False, False, True, True])
    np.testing.assert_array_equal(one_per_group(errors, mask, None), mask)


def test_candidates_of_one_landmark_count_once_as_the_one_the_pose_reprojects_best():
    """Each landmark matched twice (its detection and a candidate 3 px off, both within the 4 px threshold): with
    the groups the inliers hold one match a landmark, the nearer one, and the pose is as good as from the
    detections alone; without them both count."""
    rng = np.random.default_rng(5)
    R, t, uv, xyz, peak, _ = make_problem(rng, 60, outlier_fraction=0.0, noise_px=0.5)
    offset = rng.normal(size=(60, 2))
    candidates = uv + 3.0 * offset / np.linalg.norm(offset, axis=1, keepdims=True)
    uv2, xyz2 = np.concatenate([uv, candidates]), np.concatenate([xyz, xyz])
    weights, groups = np.concatenate([peak, 0.5 * peak]) ** 2, np.tile(np.arange(60), 2)
    both = solve_pose(uv2, xyz2, K, weights)
    once = solve_pose(uv2, xyz2, K, weights, groups_D=groups)
    assert both.success and once.success
    assert both.num_inliers > 60 and once.num_inliers == 60
    assert np.array_equal(np.sort(groups[once.inliers]), np.arange(60))
    errors = reprojection_errors(once.R, once.t, uv2, xyz2, K)
    np.testing.assert_array_equal(once.inliers, one_per_group(errors, errors < 4.0, groups))
    assert once.inliers[:60].sum() >= 55  # the detections, 0.5 px off, beat the 3 px candidates
    alone = solve_pose(uv, xyz, K, peak ** 2)
    rot_once, trans_once = pose_error(once.R, once.t, R, t)
    rot_alone, trans_alone = pose_error(alone.R, alone.t, R, t)
    assert rot_once < 2 * rot_alone + 0.02 and trans_once < 2 * trans_alone + 0.005
    with pytest.raises(SolverInputError, match="groups_D"):
        solve_pose(uv2, xyz2, K, weights, groups_D=groups[:10])
