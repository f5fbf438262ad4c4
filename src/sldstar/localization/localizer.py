"""A Python API to localize images with a trained ensemble, without Hydra.

    from sldstar.localization.localizer import Localizer
    loc = Localizer.from_run("outputs/train/2026-12-13_15-00-00")     # or an ensemble folder
    loc = Localizer.from_run(run, runtime="openvino", precision="int8")  # exported networks (runtime.py)
    result = loc.localize(image_rgb_uint8, K)                            # K of that image, in its pixels
    result.R, result.t, result.success, result.inliers, result.timings
    loc.draw(image, K, result, "detections.png")                        # the paper's Fig. 6
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from sldstar.geometry import project, scale_intrinsics
from sldstar.io_utils import atomic_path
from sldstar.localization.detections import DetectionConfig, match_weights
from sldstar.localization.ensemble import Ensemble, find_ensemble_dir
from sldstar.localization.settings import resolve_settings
from sldstar.localization.solver import SolverConfig, solve_pose


@dataclass
class LocalizationResult:
    """Pose of one query image (cam_from_world, metres) and what produced it.

    uv (D, 2) the matches in the pixels of the image passed in: the detections, then any candidates across input
    scales (``solver.candidate_scales``; a landmark then appears more than once); landmark_ids (D,) their global
    ids; xyz (D, 3) their world coordinates; weights (D,) v^e (candidates: times CANDIDATE_WEIGHT); inliers (D,)
    bool; timings in seconds: network, detection, solver.
    """

    success: bool
    R: np.ndarray
    t: np.ndarray
    uv: np.ndarray
    landmark_ids: np.ndarray
    xyz: np.ndarray
    weights: np.ndarray
    inliers: np.ndarray
    reason: str = ""
    timings: dict = field(default_factory=dict)


def as_rgb_uint8(image) -> np.ndarray:
    """uint8 (H, W, 3) from uint8 or float-in-[0, 1] RGB or grayscale (H, W) / (H, W, 1); ValueError otherwise."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array (H, W, 3), got {type(image).__name__}")
    shape = image.shape
    if image.ndim == 3 and shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)  # grayscale: the same channel three times
    if image.ndim != 3 or image.shape[2] != 3:
        hint = " (RGBA: pass image[..., :3])" if image.ndim == 3 and image.shape[2] == 4 else ""
        raise ValueError(f"image must be RGB of shape (H, W, 3) or grayscale (H, W); got shape {shape}{hint}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: shape {shape}")
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.floating):
        lo, hi = (float(image.min()), float(image.max())) if np.isfinite(image).all() else (np.nan, np.nan)
        if not (0.0 <= lo and hi <= 1.0):
            raise ValueError(f"a float image must hold values in [0, 1], got range [{lo:g}, {hi:g}] (dtype "
                             f"{image.dtype}); for 0-255 values pass image.astype(np.uint8)")
        return np.round(image * 255.0).astype(np.uint8)
    raise ValueError(f"image must be uint8 or float in [0, 1], got dtype {image.dtype}")


def check_intrinsics(K, width: int, height: int) -> np.ndarray:
    """K as a float (3, 3) pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; ValueError
    showing the K passed otherwise. ``width``, ``height``: the image's size in pixels (for the message)."""
    try:
        K_arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"K must be a 3x3 matrix of numbers, got {K!r}") from err
    if K_arr.shape != (3, 3):
        raise ValueError(f"K must be 3x3 (intrinsics of the {width}x{height} image in its pixels), got shape "
                         f"{K_arr.shape}: {K_arr.tolist()}")
    if not np.all(np.isfinite(K_arr)):
        raise ValueError(f"K contains NaN or inf: {K_arr.tolist()}")
    if not (K_arr[0, 0] > 0 and K_arr[1, 1] > 0):
        raise ValueError(f"K must have positive focal lengths K[0, 0] and K[1, 1] (pixels), got {K_arr.tolist()}")
    if not np.allclose(K_arr[1, 0], 0) or not np.allclose(K_arr[2], [0, 0, 1]):
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K_arr.tolist()}")
    return K_arr


class Localizer:
    """Ensemble + detection settings + solver, applied to one image at a time.

    ``Localizer(ensemble)`` detects with the settings its members were validated with (their checkpoints'
    ``detection``; the defaults of DetectionConfig if they disagree) and solves with SolverConfig's defaults;
    ``Localizer.from_run(folder)`` uses the settings that folder was evaluated with. Each argument given
    replaces that setting.
    """

    def __init__(self, ensemble: Ensemble, solver: SolverConfig | None = None, detection_threshold: float | None = None,
                 window: int | None = None, detection_method: str | None = None, inference: str = "sequential",
                 refine_scales=None, candidate_scales=None):
        self.ensemble = ensemble
        self.solver = solver or SolverConfig()
        self.solver.validate()
        base = _members_detection(ensemble)
        detection = DetectionConfig(
            threshold=base.threshold if detection_threshold is None else detection_threshold,
            window=base.window if window is None else window,
            method=base.method if detection_method is None else detection_method,
            refine_scales=base.refine_scales if refine_scales is None else refine_scales,
            candidate_scales=base.candidate_scales if candidate_scales is None else candidate_scales)
        detection.validate()
        self.detection = {"threshold": detection.threshold, "window": detection.window, "method": detection.method,
                          "refine_scales": detection.refine_scales, "candidate_scales": detection.candidate_scales}
        self.inference = inference

    @classmethod
    def from_run(cls, run_dir: str | Path, device: str = "cpu", runtime: str = "torch", precision: str = "float32",
                 **overrides) -> Localizer:
        """The ensemble of a run, training run or ensemble folder with the settings it was evaluated with
        (sldstar.localization.settings), on the landmark points it was evaluated with (``landmarks``: the SfM
        points, or re-triangulated ones, computed from the scene's train images if no evaluation wrote them yet).
        ``overrides`` replace single settings: ``detection_threshold``, ``window``, ``detection_method``,
        ``refine_scales``, ``candidate_scales``, ``inference``, and ``solver`` (a SolverConfig replaces the run's
        solver, a dict of SolverConfig fields changes those fields only). ``runtime`` / ``precision``: who
        runs the networks (torch | onnxruntime | openvino; float32 | bfloat16 | int8, sldstar.localization.runtime);
        an exported runtime exports each member once, on first use."""
        unknown = sorted(set(overrides) - {"solver", "detection_threshold", "window", "detection_method",
                                           "refine_scales", "candidate_scales", "inference"})
        if unknown:
            raise TypeError(f"Localizer.from_run got unknown setting(s) {unknown}")
        solver = overrides.pop("solver", None)
        changes = {"solver": dict(solver) if isinstance(solver, Mapping) else {}}
        settings = resolve_settings(run_dir, changes)
        kwargs = {"solver": solver if isinstance(solver, SolverConfig) else settings.solver,
                  "detection_threshold": settings.detection.threshold, "window": settings.detection.window,
                  "detection_method": settings.detection.method, "refine_scales": settings.detection.refine_scales,
                  "candidate_scales": settings.detection.candidate_scales,
                  "inference": settings.inference, **overrides}
        ensemble_dir = find_ensemble_dir(run_dir)
        ensemble = Ensemble.from_dir(ensemble_dir, device, runtime, precision)
        if settings.landmarks != "sfm":
            # the points the run was evaluated with (computed once from the scene's train images, then read back)
            from sldstar.pipelines.localize import ensemble_scene, landmark_positions

            scene, downsample = ensemble_scene(ensemble_dir)
            ensemble.landmarks_xyz = landmark_positions(ensemble, ensemble_dir, scene, settings, downsample,
                                                        progress=False)
        return cls(ensemble, **kwargs)

    def check_image(self, image) -> np.ndarray:
        """The image as uint8 (H, W, 3), converted where that is unambiguous (see :meth:`localize`)."""
        image = as_rgb_uint8(image)
        height, width = image.shape[:2]
        need_w, need_h = self.ensemble.image_size
        if width < need_w or height < need_h:
            raise ValueError(f"image is {width}x{height} pixels, smaller than the network input {need_w}x{need_h}: "
                             "the ensemble was trained on images shrunk to that size and would see an upsampled "
                             "one; pass an image of at least that size")
        return image

    def _network_inputs(self, image_HW3: np.ndarray, K: np.ndarray):
        """Stretch to the training input size (PIL bilinear, as in training) and to each refinement scale's
        and candidate scale's (``Ensemble.input_sizes``); K scaled per axis to the first."""
        height, width = image_HW3.shape[:2]
        img = Image.fromarray(np.asarray(image_HW3, dtype=np.uint8))
        inputs = []
        for size in self.ensemble.input_sizes(self.detection["refine_scales"], self.detection["candidate_scales"]):
            resized = img if img.size == size else img.resize(size, resample=Image.BILINEAR)
            inputs.append(torch.from_numpy(np.asarray(resized)).permute(2, 0, 1)[None].float().div(255.0))
        sx, sy = self.ensemble.image_size[0] / width, self.ensemble.image_size[1] / height
        return inputs, scale_intrinsics(K, sx, sy), (sx, sy)

    def localize(self, image_HW3: np.ndarray, K: np.ndarray) -> LocalizationResult:
        """Localize an RGB image with intrinsics K (3, 3) in its own pixels.

        The image: uint8 (H, W, 3), or float in [0, 1] (converted to uint8 by rounding, as a decoded file would
        be), or grayscale (H, W) / (H, W, 1) (replicated to RGB, as PIL's ``convert("RGB")`` does for the
        training images); at least the network input size (images are only ever shrunk to it, as in training).
        Anything else raises ValueError saying what was passed and what is expected."""
        image_HW3 = self.check_image(image_HW3)
        K = check_intrinsics(K, image_HW3.shape[1], image_HW3.shape[0])
        inputs, K_net, (sx, sy) = self._network_inputs(image_HW3, K)
        d = self.detection
        det, t_network, t_detection = self.ensemble.detect_at_sizes(inputs, self.inference, d["threshold"],
                                                                    d["window"], d["method"], d["refine_scales"],
                                                                    d["candidate_scales"])
        t2 = time.perf_counter()
        columns, uv_net, peak, candidate = det.matches(0)
        weights = match_weights(peak, candidate, self.solver.weight_exponent)
        res = solve_pose(uv_net, self.ensemble.landmarks_xyz[columns], K_net, weights, self.solver, groups_D=columns)
        t3 = time.perf_counter()
        uv = uv_net / np.array([sx, sy])
        return LocalizationResult(res.success, res.R, res.t, uv, det.landmark_ids[columns],
                                  self.ensemble.landmarks_xyz[columns], weights, res.inliers,
                                  res.reason, {"network": t_network, "detection": t_detection, "solver": t3 - t2})

    def draw(self, image_HW3: np.ndarray, K: np.ndarray, result: LocalizationResult, out_path: str | Path,
             R_gt: np.ndarray | None = None, t_gt: np.ndarray | None = None) -> Path:
        """The paper's Fig. 6: detections over the query (inliers green, outliers red; size ~ weight) and, given
        the true pose, the true landmark projections (white crosses) joined to their detections."""
        # here, not at the top: only the figure needs matplotlib, and its non-interactive backend must be chosen
        # before pyplot is imported without switching the backend of the program that uses this API
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt


        fig, ax = plt.subplots(figsize=(image_HW3.shape[1] / 100, image_HW3.shape[0] / 100), dpi=100)
        ax.imshow(image_HW3)
        inl = result.inliers.astype(bool) if len(result.inliers) else np.zeros(len(result.uv), bool)
        size = 10 + 60 * (result.weights / max(result.weights.max(), 1e-9) if len(result.weights) else 0)
        if R_gt is not None:
            gt_uv, _ = project(result.xyz, R_gt, t_gt, K)
            for (u0, v0), (u1, v1) in zip(result.uv, gt_uv, strict=True):
                ax.plot([u0, u1], [v0, v1], "-", c="yellow", lw=0.7)
            ax.scatter(gt_uv[:, 0], gt_uv[:, 1], marker="x", c="white", s=12, lw=0.8)
        ax.scatter(result.uv[inl, 0], result.uv[inl, 1], s=size[inl] if np.ndim(size) else size, facecolors="none",
                   edgecolors="lime", lw=1.2)
        ax.scatter(result.uv[~inl, 0], result.uv[~inl, 1], s=size[~inl] if np.ndim(size) else size,
                   facecolors="none", edgecolors="red", lw=1.2)
        ax.set_title(f"{len(result.uv)} matches, {int(inl.sum())} inliers, "
                     f"{'ok' if result.success else 'failed: ' + result.reason}", fontsize=8)
        ax.axis("off")
        out_path = Path(out_path)
        with atomic_path(out_path) as tmp:
            fig.savefig(tmp, bbox_inches="tight")
        plt.close(fig)
        return out_path


def _members_detection(ensemble: Ensemble) -> DetectionConfig:
    """The detection settings the members were validated with (checkpoint hparams ``detection``), if they agree."""
    found = {tuple(sorted(dict(m.hparams.get("detection") or {}).items())) for m in ensemble.members}
    if len(found) != 1:
        return DetectionConfig()
    return DetectionConfig(**dict(found.pop()))
