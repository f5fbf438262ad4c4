"""What limits the poses of a trained ensemble: the solver, or the detections' pixel noise?

    python benchmarks/bench_pose_limit.py --ensemble data/models/synthetic/<ensemble>            # val split
    python benchmarks/bench_pose_limit.py --ensemble <ensemble or run> --override solver.ransac_threshold_px=8

On one split, with the settings the ensemble records (sldstar.localization.settings; --override changes one), the
detections (cached by sldstar.pipelines.localize.predict) are solved four ways with the same solver, on the landmark
points the localizer uses (the record's ``landmarks``: SfM or re-triangulated):

- ``solver``: every detection, as the evaluation does;
- ``oracle inliers``: only the detections within the RANSAC threshold of their landmark's true projection (no
  outlier left: what a perfect outlier rejection would give);
- ``iid noise``: the true projections of those same landmarks, plus independent Gaussian noise with the
  per-axis standard deviation the inliers have on this split (what detections that are unbiased and independent
  would give);
- ``exact``: the true projections of those landmarks without noise (the solver's own floor).

If ``solver`` is close to ``oracle inliers``, false detections do not cost poses; if ``oracle inliers`` is close
to ``iid noise``, the pixel error of the detections sets the pose error and only better detections (or more of
them) help. Prints a markdown table with the command.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sldstar.evaluation.metrics import FAILURE_ROT_ERR_DEG, FAILURE_TRANS_ERR_M, localization_metrics
from sldstar.geometry import pose_error, project
from sldstar.localization.detections import detection_weights
from sldstar.localization.ensemble import Ensemble, find_ensemble_dir
from sldstar.localization.settings import overrides_from_dotlist, resolve_settings
from sldstar.localization.solver import solve_pose
from sldstar.pipelines.localize import detection_settings, ensemble_scene, landmark_positions, predict


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ensemble", required=True, type=Path, help="ensemble folder, or a training run that has one")
    p.add_argument("--split", default="val", help="scene split (default val: choose settings there)")
    p.add_argument("--override", action="append", default=[], help="evaluation setting, e.g. solver.window=5")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated noise")
    a = p.parse_args(argv)
    ensemble_dir = find_ensemble_dir(a.ensemble)
    settings = resolve_settings(ensemble_dir, overrides_from_dotlist(a.override))
    cfg = settings.solver
    detection = detection_settings(settings)  # the pipeline's predictions-cache key
    scene, downsample = ensemble_scene(ensemble_dir)
    frames = scene.split_indices(a.split)
    ensemble = Ensemble.from_dir(ensemble_dir, "cpu")
    pred = predict(ensemble, ensemble_dir, scene, frames, detection, "sequential", downsample, progress=False)
    # the points the localizer uses (settings.landmarks: SfM or re-triangulated), for the solver and the projections
    xyz = landmark_positions(ensemble, ensemble_dir, scene, settings, downsample, progress=False)
    R_true, t_true = scene.poses()
    threshold = cfg.ransac_threshold_px  # pixels of the network input, as the detections

    per_image, residuals = [], []
    for i, frame in enumerate(frames):
        found = np.flatnonzero(pred["detected"][i])
        K = pred["K"][i]
        true_uv = project(xyz[found], R_true[frame], t_true[frame], K)[0]
        offset = pred["uv"][i][found] - true_uv
        inlier = np.linalg.norm(offset, axis=1) < threshold
        residuals.append(offset[inlier])
        per_image.append((found, true_uv, inlier, K))
    noise_std = np.concatenate(residuals).std(axis=0)  # (2,) px per axis over the split's inliers

    rng = np.random.default_rng(a.seed)
    errors: dict[str, list] = {"solver": [], "oracle inliers": [], "iid noise": [], "exact": []}
    failed = (FAILURE_ROT_ERR_DEG, FAILURE_TRANS_ERR_M)
    for i, (found, true_uv, inlier, K) in enumerate(per_image):
        frame = frames[i]
        weights = detection_weights(pred["peak"][i][found], cfg.weight_exponent)
        keep = found[inlier]
        cases = {"solver": (pred["uv"][i][found], found, weights),
                 "oracle inliers": (pred["uv"][i][keep], keep, weights[inlier]),
                 "iid noise": (true_uv[inlier] + rng.normal(0.0, noise_std, (len(keep), 2)), keep, weights[inlier]),
                 "exact": (true_uv[inlier], keep, weights[inlier])}
        for name, (uv, ids, w) in cases.items():
            result = solve_pose(uv, xyz[ids], K, w, cfg)
            errors[name].append(pose_error(result.R, result.t, R_true[frame], t_true[frame])
                                if result.success else failed)

    cmd = "python benchmarks/bench_pose_limit.py " + " ".join(argv if argv is not None else sys.argv[1:])
    inliers = np.mean([inl.sum() for _, _, inl, _ in per_image])
    print(f"# What limits the poses: {ensemble_dir.name}, {scene.name} {a.split} ({len(frames)} images)")
    print(f"command: `{cmd.strip()}`; solver {cfg.method}, RANSAC {threshold} px, v^{cfg.weight_exponent}; "
          f"{np.mean([len(f) for f, _, _, _ in per_image]):.1f} detections and {inliers:.1f} oracle inliers per "
          f"image, inlier noise std {noise_std[0]:.2f} / {noise_std[1]:.2f} px (x / y)\n")
    print("| detections solved | 2 cm / 2 deg | 5 cm / 5 deg | median trans (cm) | median rot (deg) |")
    print("|---|---|---|---|---|")
    for name, errs in errors.items():
        m = localization_metrics(*np.array(errs, float).T)
        print(f"| {name} | {m['recall_2cm_2deg']:.1%} | {m['recall_5cm_5deg']:.1%} | {m['median_trans_err_cm']:.2f} | "
              f"{m['median_rot_err_deg']:.3f} |")


if __name__ == "__main__":
    main()
