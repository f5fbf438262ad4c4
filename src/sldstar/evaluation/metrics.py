"""Localization and detection metrics (official ``inference.py``: ``inference``, ``compute_error``; paper Tables 1-4).

Pose errors follow the paper and the official code: rotation error
dR = arccos((tr(R_gt^T R_est) - 1) / 2) in degrees, translation error dt = ||C_est - C_gt|| (camera-centre
distance, metres), both from :mod:`sldstar.geometry`. A failed localization counts as dR = 180 deg and
dt = inf (the official code used 1800 m; inf can never pass a threshold and keeps medians honest: the
median is inf once more than half the images fail).

Recalls are FRACTIONS in [0, 1] over all images, with strict ``<`` on every threshold (as the official).

METRIC_KEYS (``localization_metrics`` then ``detection_metrics``):

=============================  ===========================================================================
key                            meaning
=============================  ===========================================================================
recall_1cm_1deg                fraction of images with dt < 1 cm and dR < 1 deg
recall_2cm_2deg                fraction with dt < 2 cm and dR < 2 deg
recall_5cm_5deg                fraction with dt < 5 cm and dR < 5 deg (the paper's main metric)
recall_10cm_10deg              fraction with dt < 10 cm and dR < 10 deg
recall_5deg                    fraction with dR < 5 deg (rotation only)
recall_10deg                   fraction with dR < 10 deg (rotation only)
recall_5cm                     fraction with dt < 5 cm (translation only)
recall_10cm                    fraction with dt < 10 cm (translation only)
median_rot_err_deg             median dR over all images, failures included (degrees)
median_trans_err_cm            median dt over all images, failures included (centimetres)
num_images                     number of evaluated images
num_failures                   images without a pose (dt not finite)
median_pixel_err_px            median over all detections of ||K P / z - uv|| (pixels of the detector input)
median_angular_err_deg         median over all detections of the angle between the detected bearing and
                               the ground-truth landmark direction (degrees)
median_pixel_err_px_first100   the same, restricted to landmark ids < 100 (paper Table 1)
median_angular_err_deg_first100  the same, restricted to landmark ids < 100 (paper Table 1)
num_detections                 total number of detections
detections_per_image           mean number of detections per evaluated image
visible_share_of_detections    fraction of the detections whose landmark is truly visible in the image
                               (unoccluded and in view; NaN when no visibility reference is given)
occluded_share_of_detections   fraction whose landmark projects into the image but is hidden (or faces away)
out_of_view_share_of_detections  fraction whose landmark projects outside the image or lies behind the camera
median_pixel_err_visible_px    median pixel error over the detections of truly visible landmarks
median_angular_err_visible_deg the same, angular
median_pixel_err_occluded_px   median pixel error over the detections of occluded landmarks: small means the
                               detector fires where the hidden landmark projects, a match PnP can still use
median_angular_err_out_of_view_deg  median angular error over the detections of landmarks out of view (a
                               few degrees: just outside the border; tens: fired on something else)
=============================  ===========================================================================

Medians over an empty set are NaN.
"""

from __future__ import annotations

import numpy as np

from sldstar.geometry import angle_between_deg, bearings, pose_error

FAILURE_ROT_ERR_DEG = 180.0
FAILURE_TRANS_ERR_M = np.inf
# (name, translation threshold in metres or None, rotation threshold in degrees or None)
RECALL_THRESHOLDS = (
    ("recall_1cm_1deg", 0.01, 1.0),
    ("recall_2cm_2deg", 0.02, 2.0),
    ("recall_5cm_5deg", 0.05, 5.0),
    ("recall_10cm_10deg", 0.10, 10.0),
    ("recall_5deg", None, 5.0),
    ("recall_10deg", None, 10.0),
    ("recall_5cm", 0.05, None),
    ("recall_10cm", 0.10, None),
)
LOCALIZATION_METRIC_KEYS = tuple(name for name, _, _ in RECALL_THRESHOLDS) + (
    "median_rot_err_deg", "median_trans_err_cm", "num_images", "num_failures")
DETECTION_METRIC_KEYS = (
    "median_pixel_err_px", "median_angular_err_deg", "median_pixel_err_px_first100",
    "median_angular_err_deg_first100", "num_detections", "detections_per_image", "visible_share_of_detections",
    "occluded_share_of_detections", "out_of_view_share_of_detections",
    "median_pixel_err_visible_px", "median_angular_err_visible_deg", "median_pixel_err_occluded_px",
    "median_angular_err_out_of_view_deg")
METRIC_KEYS = LOCALIZATION_METRIC_KEYS + DETECTION_METRIC_KEYS
# Paper Table 1 reports the angular error of the first 100 landmarks separately.
FIRST_LANDMARKS = 100


class MetricsInputError(ValueError):
    """Arrays passed to a metric function do not have the expected shapes."""


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def pose_errors(R_est, t_est, R_gt, t_gt, success) -> tuple[np.ndarray, np.ndarray]:
    """Per-image pose errors.

    Args:
        R_est (n, 3, 3), t_est (n, 3): estimated cam_from_world poses (ignored where not successful).
        R_gt (n, 3, 3), t_gt (n, 3): ground-truth cam_from_world poses.
        success (n,): bool, whether the solver returned a pose.

    Returns:
        rot_err_deg (n,) and trans_err_m (n,); failures (or non-finite estimates) are 180 deg and inf.
    """
    R_est, t_est = np.asarray(R_est, dtype=np.float64), np.asarray(t_est, dtype=np.float64)
    R_gt, t_gt = np.asarray(R_gt, dtype=np.float64), np.asarray(t_gt, dtype=np.float64)
    success = np.asarray(success, dtype=bool)
    n = len(success)
    for name, array, shape in (("R_est", R_est, (n, 3, 3)), ("t_est", t_est, (n, 3)),
                               ("R_gt", R_gt, (n, 3, 3)), ("t_gt", t_gt, (n, 3))):
        if array.shape != shape:
            raise MetricsInputError(f"{name} must have shape {shape} (n = len(success)), got {array.shape}")
    rot = np.full(n, FAILURE_ROT_ERR_DEG)
    trans = np.full(n, FAILURE_TRANS_ERR_M)
    valid = success & np.isfinite(R_est).all((1, 2)) & np.isfinite(t_est).all(1)
    for i in np.flatnonzero(valid):
        rot[i], trans[i] = pose_error(R_est[i], t_est[i], R_gt[i], t_gt[i])
    return rot, trans


def exact_error(value: float) -> str:
    """A pose error as ``poses.txt`` and ``view_coverage.txt`` write it: the shortest text that reads back as the
    same float, so that re-thresholding the file (src/compare.py) gives metrics.json's recalls; 4 decimals would put
    an error of 0.01996 m at 0.0200, outside 2 cm."""
    return repr(float(value))


def within(rot_err_deg: np.ndarray, trans_err_m: np.ndarray, max_trans_m: float | None,
           max_rot_deg: float | None) -> np.ndarray:
    """(n,) bool: which images are within both thresholds (strict ``<``; None: no threshold on that error)."""
    passed = np.ones(len(rot_err_deg), dtype=bool)
    if max_trans_m is not None:
        passed &= trans_err_m < max_trans_m
    if max_rot_deg is not None:
        passed &= rot_err_deg < max_rot_deg
    return passed


def localization_metrics(rot_err_deg, trans_err_m) -> dict:
    """Recalls (fractions, strict ``<``), medians and counts; keys ``LOCALIZATION_METRIC_KEYS``.

    Args:
        rot_err_deg (n,): rotation errors in degrees; trans_err_m (n,): translation errors in metres
            (inf marks a failure, as :func:`pose_errors` returns).
    """
    rot = np.asarray(rot_err_deg, dtype=np.float64)
    trans = np.asarray(trans_err_m, dtype=np.float64)
    if rot.ndim != 1 or rot.shape != trans.shape or len(rot) == 0:
        raise MetricsInputError(f"rot_err_deg and trans_err_m must be equal-length non-empty 1-D arrays, got "
                                f"{rot.shape} and {trans.shape}")
    metrics = {name: float(within(rot, trans, max_trans_m, max_rot_deg).mean())
               for name, max_trans_m, max_rot_deg in RECALL_THRESHOLDS}
    metrics["median_rot_err_deg"] = _median(rot)
    metrics["median_trans_err_cm"] = _median(trans) * 100.0
    metrics["num_images"] = len(rot)
    metrics["num_failures"] = int(np.sum(~np.isfinite(trans)))
    return metrics


def _bearings_per_detection(uv_D2: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit bearings (D, 3) for one K (3, 3) or one K per detection (D, 3, 3)."""
    if K.shape == (3, 3):
        return bearings(uv_D2, K)
    rays = np.empty((len(uv_D2), 3))
    # Usually a handful of distinct K (one per image, often all equal): one geometry.bearings call each.
    unique_K, group = np.unique(K.reshape(len(K), 9), axis=0, return_inverse=True)
    for g, K_flat in enumerate(unique_K):
        members = group.ravel() == g
        rays[members] = bearings(uv_D2[members], K_flat.reshape(3, 3))
    return rays


def detection_errors(uv_det_D2, landmark_uv_gt_D2, landmark_cam_D3, K) -> tuple[np.ndarray, np.ndarray]:
    """Per-detection errors against the ground truth.

    Args:
        uv_det_D2 (D, 2): detected pixels (detector input image).
        landmark_uv_gt_D2 (D, 2): ground-truth projections K P / z of the same landmarks.
        landmark_cam_D3 (D, 3): ground-truth camera-frame landmark points P = R_gt X + t_gt (metres).
        K: (3, 3), or (D, 3, 3) one per detection, intrinsics of the detector input image.

    Returns:
        pixel_err_px (D,): ||uv_gt - uv_det|| (inf where P is behind the camera, whose projection is
        meaningless), and angular_err_deg (D,): angle between the detected bearing K^-1 [u, v, 1] and the
        ground-truth direction P (the official checkpoint-selection metric, ``train.py`` ``train_patches``).
    """
    uv = np.asarray(uv_det_D2, dtype=np.float64)
    uv_gt = np.asarray(landmark_uv_gt_D2, dtype=np.float64)
    cam = np.asarray(landmark_cam_D3, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    num = len(uv) if uv.ndim == 2 else -1
    if uv.shape != (num, 2) or uv_gt.shape != (num, 2) or cam.shape != (num, 3):
        raise MetricsInputError(f"uv_det and landmark_uv_gt must be (D, 2) and landmark_cam (D, 3), got "
                                f"{uv.shape}, {uv_gt.shape}, {cam.shape}")
    if K.shape not in ((3, 3), (num, 3, 3)):
        raise MetricsInputError(f"K must be (3, 3) or ({num}, 3, 3), got {K.shape}")
    if num == 0:
        return np.zeros(0), np.zeros(0)
    pixel = np.where(cam[:, 2] > 0, np.linalg.norm(uv_gt - uv, axis=1), np.inf)
    angular = angle_between_deg(_bearings_per_detection(uv, K), cam)
    return pixel, angular


def detection_metrics(uv_det_D2, landmark_uv_gt_D2, landmark_cam_D3, K, landmark_ids_D,
                      detections_per_image_n, truly_visible_D=None, in_view_D=None) -> dict:
    """Median detection errors overall and for landmark ids < 100 (paper Table 1), detections per image.

    Args:
        uv_det_D2, landmark_uv_gt_D2, landmark_cam_D3, K: all detections of all images, concatenated, as
            :func:`detection_errors` takes them.
        landmark_ids_D (D,): global landmark id of each detection.
        detections_per_image_n (n,): number of detections of each evaluated image (zeros included); its
            sum must be D.
        truly_visible_D (D,) bool, optional: whether each detection's landmark is truly visible in its image
            (e.g. the exact visibility of a synthetic scene); the ``*_visible*`` keys are NaN without it.
        in_view_D (D,) bool, optional: whether each detection's landmark projects into its image in front of the
            camera; with ``truly_visible_D`` it splits the false detections into occluded and out of view.

    Returns:
        A dict with the keys ``DETECTION_METRIC_KEYS``.
    """
    pixel, angular = detection_errors(uv_det_D2, landmark_uv_gt_D2, landmark_cam_D3, K)
    ids = np.asarray(landmark_ids_D)
    counts = np.asarray(detections_per_image_n)
    if ids.shape != pixel.shape:
        raise MetricsInputError(f"landmark_ids must have shape {pixel.shape}, got {ids.shape}")
    if counts.ndim != 1 or len(counts) == 0 or counts.sum() != len(pixel):
        raise MetricsInputError(f"detections_per_image must be a non-empty 1-D array of counts summing to "
                                f"{len(pixel)} detections, got shape {counts.shape}, sum {counts.sum()}")
    first = ids < FIRST_LANDMARKS
    share = occluded = out_of_view = visible_pixel = visible_angular = float("nan")
    occluded_pixel = out_of_view_angular = float("nan")
    if truly_visible_D is not None:
        visible = np.asarray(truly_visible_D, dtype=bool)
        if visible.shape != pixel.shape:
            raise MetricsInputError(f"truly_visible must have shape {pixel.shape}, got {visible.shape}")
        share = float(visible.mean()) if len(visible) else float("nan")
        visible_pixel, visible_angular = _median(pixel[visible]), _median(angular[visible])
        if in_view_D is not None and len(visible):
            in_view = np.asarray(in_view_D, dtype=bool)
            if in_view.shape != pixel.shape:
                raise MetricsInputError(f"in_view must have shape {pixel.shape}, got {in_view.shape}")
            occluded = float((in_view & ~visible).mean())
            out_of_view = float((~in_view).mean())
            occluded_pixel = _median(pixel[in_view & ~visible])
            out_of_view_angular = _median(angular[~in_view])
    return {
        "median_pixel_err_px": _median(pixel),
        "median_angular_err_deg": _median(angular),
        "median_pixel_err_px_first100": _median(pixel[first]),
        "median_angular_err_deg_first100": _median(angular[first]),
        "num_detections": len(pixel),
        "detections_per_image": float(counts.mean()),
        "visible_share_of_detections": share,
        "occluded_share_of_detections": occluded,
        "out_of_view_share_of_detections": out_of_view,
        "median_pixel_err_visible_px": visible_pixel,
        "median_angular_err_visible_deg": visible_angular,
        "median_pixel_err_occluded_px": occluded_pixel,
        "median_angular_err_out_of_view_deg": out_of_view_angular,
    }
