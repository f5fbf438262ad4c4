"""Localization and detection metrics on hand-made poses and detections with known errors."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sldstar.evaluation import metrics as metrics_module
from sldstar.evaluation.metrics import (
    DETECTION_METRIC_KEYS,
    LOCALIZATION_METRIC_KEYS,
    METRIC_KEYS,
    MetricsInputError,
    detection_errors,
    detection_metrics,
    localization_metrics,
    pose_errors,
)
from sldstar.geometry import camera_center, intrinsics_matrix, look_at, project, to_camera

K = intrinsics_matrix(450.0, 450.0, 320.0, 176.0)


def perturbed(R_gt, t_gt, rot_deg, shift_m, seed):
    """A pose whose rotation differs by exactly rot_deg and whose camera centre moved by exactly shift_m."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    R = Rotation.from_rotvec(np.radians(rot_deg) * axis).as_matrix() @ R_gt
    centre = camera_center(R_gt, t_gt) + shift_m * direction
    return R, -R @ centre


def make_poses(errors):
    R_gt, t_gt, R_est, t_est = [], [], [], []
    for i, (rot_deg, shift_m) in enumerate(errors):
        R, t = look_at(np.array([i, -3.0, 1.5]), np.array([i + 0.5, 2.0, 1.0]))
        R_gt.append(R), t_gt.append(t)
        Re, te = perturbed(R, t, rot_deg, shift_m, seed=i)
        R_est.append(Re), t_est.append(te)
    return np.array(R_est), np.array(t_est), np.array(R_gt), np.array(t_gt)


def test_known_perturbations_give_known_errors_and_recalls():
    known = [(3.0, 0.04), (0.5, 0.015), (1.0, 0.08), (7.0, 0.03), (0.2, 0.002)]
    R_est, t_est, R_gt, t_gt = make_poses(known)
    success = np.array([True, True, True, True, False])
    rot, trans = pose_errors(R_est, t_est, R_gt, t_gt, success)
    np.testing.assert_allclose(rot[:4], [3.0, 0.5, 1.0, 7.0], atol=1e-9)
    np.testing.assert_allclose(trans[:4], [0.04, 0.015, 0.08, 0.03], atol=1e-12)
    assert rot[4] == 180.0 and trans[4] == np.inf  # a failure, whatever its pose says

    m = localization_metrics(rot, trans)
    assert set(m) == set(LOCALIZATION_METRIC_KEYS)
    # Image 0 (4 cm, 3 deg) counts for 5cm/5deg but not 2cm/2deg.
    assert m["recall_1cm_1deg"] == 0.0
    assert m["recall_2cm_2deg"] == pytest.approx(1 / 5)  # image 1
    assert m["recall_5cm_5deg"] == pytest.approx(2 / 5)  # images 0, 1
    assert m["recall_10cm_10deg"] == pytest.approx(4 / 5)
    assert m["recall_5deg"] == pytest.approx(3 / 5)  # images 0, 1, 2
    assert m["recall_10deg"] == pytest.approx(4 / 5)
    assert m["recall_5cm"] == pytest.approx(3 / 5)  # images 0, 1, 3
    assert m["recall_10cm"] == pytest.approx(4 / 5)
    assert m["median_rot_err_deg"] == pytest.approx(3.0)
    assert m["median_trans_err_cm"] == pytest.approx(4.0)
    assert m["num_images"] == 5 and m["num_failures"] == 1


def test_thresholds_are_strict():
    m = localization_metrics(np.array([5.0, 4.999999, 1.0, 2.0]), np.array([0.01, 0.049999, 0.05, 0.02]))
    assert m["recall_5cm_5deg"] == pytest.approx(2 / 4)  # (5.0 deg, 1 cm) and (1 deg, 5 cm) fail
    assert m["recall_5deg"] == pytest.approx(3 / 4)
    assert m["recall_5cm"] == pytest.approx(3 / 4)
    assert m["recall_1cm_1deg"] == 0.0  # (1.0 deg, 5 cm) and (5 deg, 1 cm): both on a boundary
    assert m["recall_2cm_2deg"] == 0.0  # (2.0 deg, 2 cm) exactly on the boundary


def test_failures_and_non_finite_estimates():
    R_est, t_est, R_gt, t_gt = make_poses([(1.0, 0.01)] * 3)
    R_est[1] = np.nan
    rot, trans = pose_errors(R_est, t_est, R_gt, t_gt, np.array([False, True, False]))
    assert rot.tolist() == [180.0] * 3 and np.isinf(trans).all()
    m = localization_metrics(rot, trans)
    assert m["num_failures"] == 3 and m["recall_10cm_10deg"] == 0.0
    assert m["median_trans_err_cm"] == np.inf and m["median_rot_err_deg"] == 180.0


def test_pose_error_shapes_are_checked():
    R_est, t_est, R_gt, t_gt = make_poses([(1.0, 0.01)] * 2)
    with pytest.raises(MetricsInputError, match="t_gt"):
        pose_errors(R_est, t_est, R_gt, t_gt[:1], np.ones(2, bool))
    with pytest.raises(MetricsInputError, match="non-empty"):
        localization_metrics(np.zeros(0), np.zeros(0))
    with pytest.raises(MetricsInputError):
        localization_metrics(np.zeros(3), np.zeros(2))


def test_detection_errors_against_hand_computed_values():
    R, t = np.eye(3), np.zeros(3)
    xyz = np.array([[0.0, 0.0, 4.0], [1.0, -0.5, 2.0], [0.0, 0.0, -3.0]])
    gt_uv, _ = project(xyz, R, t, K)
    cam = to_camera(xyz, R, t)
    uv_det = gt_uv + np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 1.0]])
    pixel, angular = detection_errors(uv_det, gt_uv, cam, K)
    assert pixel[0] == pytest.approx(5.0) and pixel[1] == pytest.approx(0.0) and pixel[2] == np.inf
    # On the optical axis, a detection (3, 4) px off the principal point is atan(5 / f) away.
    assert angular[0] == pytest.approx(math.degrees(math.atan(5.0 / 450.0)), rel=1e-9)
    assert angular[1] == pytest.approx(0.0, abs=1e-6)
    assert angular[2] > 90.0  # behind the camera
    # One K per detection gives the same result.
    pixel_d, angular_d = detection_errors(uv_det, gt_uv, cam, np.repeat(K[None], 3, 0))
    np.testing.assert_allclose(angular_d, angular)
    np.testing.assert_array_equal(pixel_d, pixel)


def test_detection_metrics_medians_first_landmarks_and_counts():
    K2 = intrinsics_matrix(900.0, 900.0, 640.0, 360.0)
    cam = np.tile([[0.0, 0.0, 5.0]], (5, 1))
    gt_uv = np.tile([[320.0, 176.0]], (5, 1))
    offsets = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    uv_det = gt_uv + offsets[:, None] * np.array([1.0, 0.0])
    Ks = np.stack([K, K, K2, K, K2])
    ids = np.array([5, 150, 99, 100, 3])
    m = detection_metrics(uv_det, gt_uv, cam, Ks, ids, np.array([2, 0, 3]))
    assert set(m) == set(DETECTION_METRIC_KEYS)
    assert m["median_pixel_err_px"] == pytest.approx(3.0)
    assert m["median_pixel_err_px_first100"] == pytest.approx(3.0)  # ids 5, 99, 3 -> 1, 3, 10 px
    _, angular = detection_errors(uv_det, gt_uv, cam, Ks)
    assert m["median_angular_err_deg"] == pytest.approx(np.median(angular))
    assert m["median_angular_err_deg_first100"] == pytest.approx(np.median(angular[[0, 2, 4]]))
    assert m["num_detections"] == 5 and m["detections_per_image"] == pytest.approx(5 / 3)

    empty = detection_metrics(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3)), K, np.zeros(0, int),
                              np.array([0, 0]))
    assert math.isnan(empty["median_pixel_err_px"]) and empty["detections_per_image"] == 0.0
    with pytest.raises(MetricsInputError, match="summing"):
        detection_metrics(uv_det, gt_uv, cam, Ks, ids, np.array([1, 1]))
    with pytest.raises(MetricsInputError, match="K"):
        detection_errors(uv_det, gt_uv, cam, np.eye(4))


def test_every_metric_key_is_documented():
    assert METRIC_KEYS == LOCALIZATION_METRIC_KEYS + DETECTION_METRIC_KEYS
    assert len(set(METRIC_KEYS)) == len(METRIC_KEYS)
    for key in METRIC_KEYS:
        assert f"\n{key} " in metrics_module.__doc__, key


def test_detection_metrics_split_the_detections_by_what_their_landmark_truly_is():
    """Visible, occluded (in view but hidden) and out of view: shares of all detections, the pixel error of the
    visible and of the occluded ones, the angular error of the out-of-view ones."""
    from sldstar.evaluation.metrics import detection_metrics

    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cam = np.array([[0.0, 0.0, 2.0]] * 4)
    gt = np.full((4, 2), 50.0)
    det = gt + np.array([[1.0, 0.0], [3.0, 0.0], [40.0, 0.0], [30.0, 0.0]])
    visible = np.array([True, True, False, False])
    in_view = np.array([True, True, True, False])
    m = detection_metrics(det, gt, cam, np.repeat(K[None], 4, 0), np.arange(4), np.array([4]), visible, in_view)
    assert m["visible_share_of_detections"] == 0.5
    assert m["occluded_share_of_detections"] == 0.25 and m["out_of_view_share_of_detections"] == 0.25
    assert m["median_pixel_err_visible_px"] == 2.0 and m["median_pixel_err_px"] == 16.5
    assert m["median_pixel_err_occluded_px"] == 40.0
    assert m["median_angular_err_out_of_view_deg"] == pytest.approx(np.degrees(np.arctan(30.0 / 100.0)))
    plain = detection_metrics(det, gt, cam, np.repeat(K[None], 4, 0), np.arange(4), np.array([4]))
    assert np.isnan(plain["visible_share_of_detections"]) and np.isnan(plain["occluded_share_of_detections"])
    assert np.isnan(plain["median_pixel_err_occluded_px"]) and np.isnan(plain["median_angular_err_out_of_view_deg"])
