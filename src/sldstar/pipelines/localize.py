"""Evaluation of a trained ensemble (``python src/localize.py run_dir=...``; also the end of ``src/train.py``).

Per image: decode + resize -> members -> heatmap detections (peak v, sub-pixel uv) -> prune v <= threshold ->
weights w = v^e -> PROSAC + weighted refinement -> cam_from_world -> errors against the ground-truth pose.

The settings come from the folder evaluated, with what the caller sets on top (sldstar.localization.settings):
``localize.py run_dir=<run>`` gives the answer the run gave.

Outputs in the output folder (the Hydra run dir):

- ``metrics.json``: the keys of sldstar.evaluation.metrics (recall as a fraction, medians, detection errors) plus
  ``time_decode_s`` / ``time_network_s`` / ``time_detection_s`` / ``time_solver_s`` (median per image; decoding
  includes resizing to the network input) and ``time_per_image_s`` (median of their per-image sum),
  ``model_size_mb`` (fp32 weights of all members), ``checkpoint_size_mb`` (files on disk), ``peak_memory_mb``,
  ``predictions_cached``, ``timed_images`` (the images the times are medians over: all, or RETIME_IMAGES for
  cached detections), the settings used (``split``, ``inference``, ``landmarks``, ``solver``), ``runtime`` /
  ``inference_precision`` (who ran the networks) and ``export_size_mb`` (its exported files; 0 for torch).
- ``evaluation.json`` (the settings used) and ``ensemble_dir.txt``: the folder is a run folder that
  ``localize.py run_dir=`` evaluates again with the same settings.
- ``poses.txt``: one line per image, columns documented in its header and in the README.
- ``view_coverage.txt``: per image its distance to the nearest training camera and to the nearest one looking the
  same way, beside its pose errors (sldstar.evaluation.view_coverage): whether a lost image is a view the training
  images lack.
- ``poses_colmap/``: the estimated poses of the localized images as a COLMAP text model (cameras.txt,
  images.txt, an empty points3D.txt), in the SfM model's world frame, named as the scene's image files.

Detections are cached in ``<ensemble>/predictions/<hash>.npz``, keyed by the checkpoints' and the images' content
(SHA-256, recorded in done.json and the scene's digest records), the frames' intrinsics and the detection settings;
a solver-only change (weight exponent, thresholds) re-solves from the cache, running the networks only on
RETIME_IMAGES images to time them in this job. A cache that cannot be read back, or does not hold the arrays this
evaluation needs, is rebuilt with a warning naming it. With ``landmarks=retriangulated`` the landmarks' points
are re-triangulated once from the ensemble's detections in the train images (:func:`landmark_positions`).
"""

from __future__ import annotations

import json
import logging
import resource
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from sldstar.data import image_cache  # called through the module: tests time a slowed-down decoder
from sldstar.evaluation.metrics import detection_metrics, exact_error, localization_metrics, pose_errors
from sldstar.evaluation.view_coverage import write_view_coverage
from sldstar.geometry import matrix_to_quat_wxyz, project
from sldstar.io_utils import array_hash, atomic_path, atomic_write_text, config_hash, zip_problem
from sldstar.landmarks import retriangulation
from sldstar.localization.detections import match_weights
from sldstar.localization.ensemble import ENSEMBLE_POINTER, Ensemble, find_ensemble_dir, image_matches
from sldstar.localization.settings import DETECTION_KEYS, TOP_KEYS, EvaluationSettings, resolve_settings
from sldstar.localization.solver import solve_pose
from sldstar.pipelines.artifacts import DIGESTS_FILE, FileDigests, plain_config
from sldstar.pipelines.members import checkpoint_digest
from sldstar.pipelines.tracking import finish_logger, hydra_run_dir, log_job_overrides, make_logger
from sldstar.pipelines.validate import validate_config
from sldstar.scene.colmap import write_posed_images
from sldstar.scene.indoor6 import Indoor6Scene
from sldstar.visibility.quality import exact_visibility_of_frames

log = logging.getLogger(__name__)

POSES_HEADER = ("# image_name success rot_err_deg trans_err_m num_detections num_inliers "
                "qw qx qy qz tx ty tz  (estimated cam_from_world; NaN on failure)")
COLMAP_DIR = "poses_colmap"  # the estimated poses as a COLMAP text model


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


RETIME_IMAGES = 8  # images re-timed when the detections come from the cache
RETRIANGULATION_SPLIT = "train"  # the posed mapping images the landmarks are re-triangulated from


def predict(ensemble, ensemble_dir: Path, scene, frame_ids: np.ndarray, detection: dict, inference: str,
            downsample: int, use_cache: bool = True, progress: bool = True) -> dict:
    """Detections of the ensemble on the given frames (cached). ``detection``: the solver group's detection keys.
    Returns arrays peak (n,N), uv (n,N,2), detected (n,N), K (n,3,3) at network resolution, the candidates across
    input scales candidate_peak (n,C,N), candidate_uv (n,C,N,2), candidate_detected (n,C,N) (C = 0 without
    ``candidate_scales``), and time_decode /
    time_network / time_detection (k,) in seconds for the first k frames: k = n when the networks ran,
    k = RETIME_IMAGES when the detections came from the cache.

    Cached detections are re-timed on a few images rather than trusting the stored times: those were measured
    whenever the cache was written (another process, maybe a busy machine), and a sweep's time axis must compare
    jobs measured under the same conditions."""
    cache = predictions_cache(ensemble, ensemble_dir, scene, frame_ids, detection, downsample)
    num_candidates = len(detection.get("candidate_scales") or ())
    out = (_read_predictions(cache, len(frame_ids), len(ensemble.landmark_ids), num_candidates) if use_cache
           else None)
    if out is not None:
        timed = _run_networks(ensemble, scene, frame_ids[:RETIME_IMAGES], detection, inference, downsample,
                              progress=False)
        out.update({k: v for k, v in timed.items() if k.startswith("time_")})
        out["cached"] = True
        return out
    out = _run_networks(ensemble, scene, frame_ids, detection, inference, downsample, progress)
    with atomic_path(cache) as tmp:  # detections only: a cached run re-times itself
        np.savez(tmp, **{k: v for k, v in out.items() if not k.startswith("time_")})
    out["cached"] = False
    return out


def predictions_cache(ensemble, ensemble_dir: Path, scene, frame_ids: np.ndarray, detection: dict,
                      downsample: int) -> Path:
    """Where :func:`predict` keeps these detections: ``<ensemble>/predictions/<hash>.npz``, the hash of the
    checkpoints' and images' content, the frames' intrinsics, the detection settings and the runtime."""
    ckpts = sorted(ensemble_dir.glob("member_*/best.ckpt"))
    digests = FileDigests(scene.scene_dir / DIGESTS_FILE)
    frames = [scene.frames[i] for i in frame_ids]
    key = {"checkpoints": [[p.parent.name, checkpoint_digest(p)] for p in ckpts],
           "frames": [f.name for f in frames], "images": [digests.digest(scene.image_path(f.name)) for f in frames],
           "intrinsics": array_hash(np.array([[f.width, f.height, *f.K.ravel()] for f in frames])),
           "detection": detection, "downsample": downsample, "scene": str(scene.scene_dir)}
    digests.save()
    if (ensemble.runtime, ensemble.precision) != ("torch", "float32"):  # (the key caches were written with before)
        key["runtime"] = [ensemble.runtime, ensemble.precision]
    return ensemble_dir / "predictions" / f"{config_hash(key)}.npz"


def detection_settings(settings: EvaluationSettings, refine: bool = True) -> dict:
    """The solver group's detection keys, the key of the predictions cache. ``refine_scales`` and
    ``candidate_scales`` are left out where they are empty (so caches written before the keys stay valid) and for
    ``refine=False``: the re-triangulation detects at the native input only, as measured (docs/cpu_training.md,
    "Refinement across input scales"), and at a fifth of the network time on the train images."""
    group = settings.solver_group()
    detection = {k: group[k] for k in DETECTION_KEYS}
    for key in ("refine_scales", "candidate_scales"):
        if not refine or not detection[key]:
            del detection[key]
    return detection


def ensemble_scene(ensemble_dir: Path):
    """The scene an ensemble was trained on and its image downsampling, as its ``ensemble.json`` records them."""
    entry = json.loads((Path(ensemble_dir) / "ensemble.json").read_text())["scene"]
    return Indoor6Scene(entry["root"], entry["name"]), int(entry["image_downsample"])


def landmark_positions(ensemble, ensemble_dir: Path, scene, settings: EvaluationSettings, downsample: int,
                       progress: bool = True) -> np.ndarray:
    """(N, 3) the points the localizer uses for the ensemble's landmarks, in ``ensemble.landmark_ids`` order, as
    ``settings.landmarks`` says: the members' SfM points, or those re-triangulated from the ensemble's detections
    in the scene's train images (sldstar.landmarks.retriangulation), kept in
    ``<ensemble>/landmarks/retriangulated-<hash>.npz`` (the hash of those detections' cache and the method's
    constants), so that only the first evaluation runs the networks on the train images."""
    if settings.landmarks == "sfm":
        return ensemble.landmarks_xyz
    detection = detection_settings(settings, refine=False)
    frame_ids = scene.split_indices(RETRIANGULATION_SPLIT)
    detections = predictions_cache(ensemble, ensemble_dir, scene, frame_ids, detection, downsample)
    key = {"detections": detections.stem, "gate_px": retriangulation.GATE_PX,
           "scale_px": retriangulation.HUBER_SCALE_PX, "min_views": retriangulation.MIN_VIEWS}
    path = ensemble_dir / "landmarks" / f"retriangulated-{config_hash(key)}.npz"
    if path.is_file():
        problem = zip_problem(path)
        if problem is None:
            with np.load(path) as z:
                if np.array_equal(z["landmark_ids"], ensemble.landmark_ids):
                    return z["xyz"]
            problem = "holds other landmark ids"
        log.warning("%s: re-triangulated landmarks %s; rebuilt", path, problem)
    log.info("re-triangulating %d landmarks from the ensemble's detections in %d %s images",
             len(ensemble.landmark_ids), len(frame_ids), RETRIANGULATION_SPLIT)
    pred = predict(ensemble, ensemble_dir, scene, frame_ids, detection, settings.inference, downsample,
                   progress=progress)
    R, t = scene.poses(frame_ids)
    result = retriangulation.retriangulate(ensemble.landmarks_xyz, pred["uv"], pred["detected"], R, t, pred["K"])
    moved = result.num_views > 0
    if moved.any():
        shift_cm = 100 * np.linalg.norm(result.xyz - ensemble.landmarks_xyz, axis=1)[moved]
        log.info("re-triangulated %d of %d landmarks (median %.0f detections each), moved by a median %.1f cm "
                 "(90th percentile %.1f cm)", moved.sum(), len(moved), np.median(result.num_views[moved]),
                 np.median(shift_cm), np.percentile(shift_cm, 90))
    else:
        log.warning("no landmark has %d detections near its SfM point in the %s images: the SfM points are kept",
                    retriangulation.MIN_VIEWS, RETRIANGULATION_SPLIT)
    with atomic_path(path) as tmp:
        np.savez(tmp, xyz=result.xyz, num_views=result.num_views, landmark_ids=ensemble.landmark_ids,
                 sfm_xyz=ensemble.landmarks_xyz)
    return result.xyz


PREDICTION_SHAPES = {"peak": ("n", "N"), "uv": ("n", "N", 2), "detected": ("n", "N"), "K": ("n", 3, 3)}
#: The candidates across input scales (C = 0 without ``candidate_scales``; caches written before the key lack them).
CANDIDATE_SHAPES = {"candidate_peak": ("n", "C", "N"), "candidate_uv": ("n", "C", "N", 2),
                    "candidate_detected": ("n", "C", "N")}


def _candidate_arrays(n: int, C: int, N: int) -> dict:
    """Zeroed candidate arrays of CANDIDATE_SHAPES for n frames, C candidate scales, N landmarks."""
    return {"candidate_peak": np.zeros((n, C, N), np.float32), "candidate_uv": np.zeros((n, C, N, 2), np.float32),
            "candidate_detected": np.zeros((n, C, N), bool)}


def _read_predictions(cache: Path, n: int, N: int, C: int = 0) -> dict | None:
    """The cached detections of ``n`` frames x ``N`` landmarks (and ``C`` candidate scales), verified; None (with
    a warning naming the file and what is wrong) when there is none or it cannot be used, so that it is rebuilt."""
    if not cache.exists():
        return None
    problem = zip_problem(cache)
    out = None
    if problem is None:
        try:
            with np.load(cache) as z:
                out = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as err:
            problem = f"unreadable ({err})"
    if out is not None:
        sizes = {"n": n, "N": N, "C": C}
        if not C:  # nothing to read: a cache of a run without candidate scales, maybe written before the key
            out.update(_candidate_arrays(n, 0, N))
        for name, dims in {**PREDICTION_SHAPES, **CANDIDATE_SHAPES}.items():
            expected = tuple(sizes.get(d, d) for d in dims)
            if name not in out:
                problem = f"has no array {name!r}"
            elif out[name].shape != expected:
                problem = f"array {name!r} has shape {out[name].shape}, expected {expected}"
            if problem:
                break
    if problem is None:
        return out
    log.warning("%s: cached detections %s; rebuilt", cache, problem)
    return None


def _run_networks(ensemble, scene, frame_ids: np.ndarray, detection: dict, inference: str, downsample: int,
                  progress: bool) -> dict:
    """Decode each frame, run the ensemble and the heatmap detection on it, timing each step (the arrays of
    predict)."""
    n, N = len(frame_ids), len(ensemble.landmark_ids)
    refine_scales, candidate_scales = detection.get("refine_scales") or (), detection.get("candidate_scales") or ()
    C = len(candidate_scales)
    out = {"peak": np.zeros((n, N), np.float32), "uv": np.zeros((n, N, 2), np.float32),
           "detected": np.zeros((n, N), bool), "K": np.zeros((n, 3, 3)), "time_decode": np.zeros(n),
           "time_network": np.zeros(n), "time_detection": np.zeros(n), **_candidate_arrays(n, C, N)}
    sizes = ensemble.input_sizes(refine_scales, candidate_scales)
    for row, j in enumerate(tqdm(frame_ids, desc="localize: networks", disable=not progress)):
        frame = scene.frames[j]
        K, size = image_cache.training_intrinsics(frame, downsample)
        if tuple(size) != tuple(ensemble.image_size):
            raise ValueError(f"{frame.name}: network input would be {size}, but the ensemble was trained at "
                             f"{tuple(ensemble.image_size)}; use the scene.image_downsample it was trained with")
        t_start = time.perf_counter()  # decoding and resizing count: the official images/s includes them
        inputs = [torch.from_numpy(image_cache.load_resized_image(scene.image_path(frame.name),
                                                                   (frame.width, frame.height), s))
                  .permute(2, 0, 1)[None].float().div(255.0) for s in sizes]
        t_decoded = time.perf_counter()
        det, t_network, t_detection = ensemble.detect_at_sizes(inputs, inference, detection["detection_threshold"],
                                                               detection["window"], detection["detection_method"],
                                                               refine_scales, candidate_scales)
        out["peak"][row], out["uv"][row], out["detected"][row] = det.peak[0], det.uv[0], det.detected[0]
        out["candidate_peak"][row], out["candidate_uv"][row] = det.candidate_peak[:, 0], det.candidate_uv[:, 0]
        out["candidate_detected"][row] = det.candidate_detected[:, 0]
        out["K"][row], out["time_decode"][row] = K, t_decoded - t_start
        out["time_network"][row], out["time_detection"][row] = t_network, t_detection
    return out


def evaluate_ensemble(run_dir, settings: EvaluationSettings | dict | None = None, out_dir=None,
                      device: str = "auto", use_cache: bool = True, logger=None, progress: bool = True,
                      runtime: str = "torch", precision: str = "float32") -> dict:
    """Localize every image of a split with the ensemble of ``run_dir``; write metrics.json, poses.txt,
    poses_colmap/, evaluation.json and ensemble_dir.txt into ``out_dir`` (default: the ensemble folder).

    ``run_dir``: an ensemble folder or a run folder (see find_ensemble_dir). ``settings``: the settings to use
    (EvaluationSettings), or changes to the folder's recorded ones (a dict in the layout of evaluation.json,
    e.g. ``{"solver": {"weight_exponent": 1.0}}``), or None for the recorded ones as they are.
    ``runtime`` / ``precision``: who runs the networks (sldstar.localization.runtime; exported runtimes run on the
    CPU), an execution choice like ``device``, not a setting of the run.
    """
    ensemble_dir = find_ensemble_dir(run_dir)
    out_dir = Path(out_dir or ensemble_dir)
    if not isinstance(settings, EvaluationSettings):
        settings = resolve_settings(run_dir, settings)
    cfg, split, inference = settings.solver, settings.split, settings.inference
    detection = detection_settings(settings)  # the keys of the predictions cache
    scene, downsample = ensemble_scene(ensemble_dir)
    frame_ids = scene.split_indices(split)
    if settings.max_images:
        frame_ids = frame_ids[:settings.max_images]
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    ensemble = Ensemble.from_dir(ensemble_dir, "cpu" if runtime != "torch" else resolve_device(device), runtime,
                                 precision)
    if ensemble.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    pred = predict(ensemble, ensemble_dir, scene, frame_ids, detection, inference, downsample, use_cache, progress)
    ids = ensemble.landmark_ids
    xyz_all = landmark_positions(ensemble, ensemble_dir, scene, settings, downsample, progress)
    truly_visible = exact_visibility_of_frames(scene, xyz_all, frame_ids)  # (N, n), or None without ground truth
    n = len(frame_ids)
    R_est, t_est = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    success = np.zeros(n, bool)
    num_det, num_inl, t_solve = np.zeros(n, int), np.zeros(n, int), np.zeros(n)
    num_matches, num_candidates, candidate_inliers = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    det_uv, det_gt_uv, det_cam, det_K, det_ids, det_visible, det_in_view = [], [], [], [], [], [], []
    for row, j in enumerate(frame_ids):
        frame = scene.frames[j]
        mask = pred["detected"][row]
        uv, xyz = pred["uv"][row][mask].astype(np.float64), xyz_all[mask]
        num_det[row] = mask.sum()
        columns, match_uv, match_peak, candidate = image_matches(
            pred["peak"][row], pred["uv"][row], mask, pred["candidate_peak"][row], pred["candidate_uv"][row],
            pred["candidate_detected"][row])
        t0 = time.perf_counter()
        res = solve_pose(match_uv, xyz_all[columns], pred["K"][row],
                         match_weights(match_peak, candidate, cfg.weight_exponent), cfg, groups_D=columns)
        t_solve[row] = time.perf_counter() - t0
        success[row], num_inl[row], num_matches[row] = res.success, res.num_inliers, len(columns)
        num_candidates[row], candidate_inliers[row] = candidate.sum(), (res.inliers & candidate).sum()
        if res.success:
            R_est[row], t_est[row] = res.R, res.t
        gt_uv, z = project(xyz, frame.R, frame.t, pred["K"][row])
        width, height = ensemble.image_size
        det_in_view.append((z > 0) & (gt_uv[:, 0] >= 0) & (gt_uv[:, 0] < width) & (gt_uv[:, 1] >= 0)
                           & (gt_uv[:, 1] < height))
        det_uv.append(uv), det_gt_uv.append(gt_uv), det_ids.append(ids[mask])
        det_cam.append(xyz @ frame.R.T + frame.t), det_K.append(np.repeat(pred["K"][row][None], len(uv), 0))
        if truly_visible is not None:
            det_visible.append(truly_visible[mask, row])
    R_gt, t_gt = scene.poses(frame_ids)
    rot_err, trans_err = pose_errors(R_est, t_est, R_gt, t_gt, success)
    metrics = localization_metrics(rot_err, trans_err)
    metrics.update(detection_metrics(np.concatenate(det_uv), np.concatenate(det_gt_uv), np.concatenate(det_cam),
                                     np.concatenate(det_K), np.concatenate(det_ids), num_det,
                                     np.concatenate(det_visible) if truly_visible is not None else None,
                                     np.concatenate(det_in_view)))
    metrics["visible_landmarks_per_image"] = (float(truly_visible.sum(0).mean()) if truly_visible is not None
                                              else float("nan"))
    # the candidates across input scales (solver.candidate_scales) given to the solver, and those among its inliers
    metrics["candidates_per_image"] = float(num_candidates.mean())
    metrics["candidate_inliers_per_image"] = float(candidate_inliers.mean())
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    ckpt_mb = sum(p.stat().st_size for p in ensemble_dir.glob("member_*/best.ckpt")) / 2**20
    metrics.update({
        "split": split, "num_members": len(ensemble.members), "num_landmarks": int(len(ids)),
        "inference": inference, "device": str(ensemble.device), "runtime": runtime, "inference_precision": precision,
        "export_size_mb": sum(f.stat().st_size for f in ensemble.export_files) / 2**20,
        "time_decode_s": float(np.median(pred["time_decode"])),
        "time_network_s": float(np.median(pred["time_network"])),
        "time_detection_s": float(np.median(pred["time_detection"])),
        "time_solver_s": float(np.median(t_solve)),
        # per-image sums over the timed frames (all of them, or the first RETIME_IMAGES of a cached run)
        "time_per_image_s": float(np.median(pred["time_decode"] + pred["time_network"] + pred["time_detection"]
                                            + t_solve[:len(pred["time_network"])])),
        "timed_images": int(len(pred["time_network"])),
        "model_size_mb": ensemble.checkpoint_bytes / 2**20, "checkpoint_size_mb": ckpt_mb,
        "peak_memory_mb": (torch.cuda.max_memory_allocated() / 2**20 if ensemble.device.type == "cuda"
                           else peak_rss_mb),
        "peak_memory_kind": "cuda_max_allocated" if ensemble.device.type == "cuda" else "process_max_rss",
        # On the CPU the process's max RSS is a lifetime figure: when the evaluation runs inside train.py, the
        # training peak may dominate it. Run localize.py for the inference-only figure.
        "peak_memory_from_earlier_work": bool(ensemble.device.type != "cuda" and peak_rss_mb <= rss_before / 1024.0),
        "predictions_cached": bool(pred["cached"]),
        "max_images": settings.max_images, "landmarks": settings.landmarks, "solver": settings.solver_group(),
        "ensemble_dir": str(ensemble_dir),
    })
    write_evaluation(out_dir, metrics, [scene.image_names[j] for j in frame_ids], success, rot_err, trans_err,
                     num_matches, num_inl, R_est, t_est)
    settings.write(out_dir)
    if out_dir.resolve() != ensemble_dir.resolve():
        atomic_write_text(out_dir / ENSEMBLE_POINTER, f"{ensemble_dir}\n")
    write_view_coverage(out_dir, scene, frame_ids, rot_err, trans_err)
    if truly_visible is not None:
        atomic_write_text(out_dir / "detections.txt", _detection_table(
            [scene.image_names[j] for j in frame_ids], det_uv, det_gt_uv, det_visible, truly_visible))
    write_colmap_poses(out_dir / COLMAP_DIR, scene, frame_ids[success], R_est[success], t_est[success])
    print(metrics_table(scene.name, metrics))
    if logger is not None:
        logger.log_metrics({f"{split}/{k}": v for k, v in metrics.items()
                            if isinstance(v, int | float) and not isinstance(v, bool)})
    return metrics


DETECTIONS_HEADER = ("# image_name detections on_visible visible_landmarks median_pixel_err_visible_px  "
                     "(on_visible: detections of truly visible landmarks; pixels of the network input)")


def _detection_table(names, uv, uv_gt, on_visible, truly_visible_Nn) -> str:
    """detections.txt: per image, how many detections, how many of them on truly visible landmarks, how many
    landmarks are truly visible, and the median pixel error of the detections on visible ones."""
    lines = [DETECTIONS_HEADER]
    for row, name in enumerate(names):
        visible = on_visible[row]
        err = np.linalg.norm(uv[row][visible] - uv_gt[row][visible], axis=1)
        median = float(np.median(err)) if len(err) else float("nan")
        lines.append(f"{name} {len(visible)} {int(visible.sum())} {int(truly_visible_Nn[:, row].sum())} {median:.3f}")
    return "\n".join(lines) + "\n"


def write_colmap_poses(model_dir: Path, scene, frame_ids: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
    """The estimated poses (cam_from_world) of ``frame_ids`` as a COLMAP text model with the images' own
    intrinsics, named as the scene's image files (so COLMAP's GUI shows them with ``<scene>/images``)."""
    frames = [scene.frames[j] for j in frame_ids]
    write_posed_images(model_dir, [f.name for f in frames], np.array([f.K for f in frames]).reshape(-1, 3, 3),
                       np.array([f.width for f in frames], int), np.array([f.height for f in frames], int),
                       np.asarray(R).reshape(-1, 3, 3), np.asarray(t).reshape(-1, 3))


def write_evaluation(out_dir, metrics: dict, image_names: list[str], success, rot_err, trans_err, num_detections,
                     num_inliers, R_est, t_est) -> None:
    """``metrics.json`` and ``poses.txt`` of an evaluation (any localizer: the columns are in POSES_HEADER).

    Per image (n,): success, rot_err (deg), trans_err (m), num_detections (2D-3D correspondences given to the
    solver), num_inliers, R_est (n, 3, 3), t_est (n, 3) estimated cam_from_world (NaN on failure)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=1, default=float))
    lines = [POSES_HEADER]
    for row, name in enumerate(image_names):
        q, tt = matrix_to_quat_wxyz(R_est[row]), t_est[row]
        lines.append(f"{name} {int(success[row])} {exact_error(rot_err[row])} {exact_error(trans_err[row])} "
                     f"{num_detections[row]} {num_inliers[row]} " + " ".join(f"{v:.8f}" for v in (*q, *tt)))
    atomic_write_text(out_dir / "poses.txt", "\n".join(lines) + "\n")


def metrics_table(scene_name: str, m: dict) -> str:
    """The official console table (official ``main.py --action test``), plus timing."""
    head = ("| scene | median trans (cm) | median rot (deg) | 1cm1deg | 2cm2deg | 5cm5deg | 10cm10deg | 5deg | "
            "median px err | median ang err (deg) | detections/img | time/img (s) |")
    sep = "|" + "---|" * 12
    nan = float("nan")
    row = (f"| {scene_name} | {m['median_trans_err_cm']:.4g} | {m['median_rot_err_deg']:.4g} | "
           f"{m['recall_1cm_1deg']:.2%} | {m['recall_2cm_2deg']:.2%} | {m['recall_5cm_5deg']:.2%} | "
           f"{m['recall_10cm_10deg']:.2%} | {m['recall_5deg']:.2%} | {m.get('median_pixel_err_px', nan):.4g} | "
           f"{m.get('median_angular_err_deg', nan):.4g} | {m.get('detections_per_image', nan):.1f} | "
           f"{m['time_per_image_s']:.3f} |")
    return "\n".join([head, sep, row])


def requested_settings(cfg: DictConfig) -> dict:
    """The evaluation settings a localize config sets (layout of evaluation.json): every key that is not ``???``
    (conf/localize.yaml leaves them unset, so that they come from the run)."""
    requested = {k: cfg[k] for k in TOP_KEYS if k != "solver" and not OmegaConf.is_missing(cfg, k)}
    requested["solver"] = {k: cfg.solver[k] for k in cfg.solver if not OmegaConf.is_missing(cfg.solver, k)}
    return plain_config(OmegaConf.create(requested))


def run(cfg: DictConfig) -> float:
    validate_config(cfg)
    ensemble_dir = find_ensemble_dir(cfg.run_dir)
    settings = resolve_settings(cfg.run_dir, requested_settings(cfg))
    run_dir = Path(hydra_run_dir())
    logger = make_logger(cfg, run_dir, group=ensemble_dir.name, name=f"{ensemble_dir.name}-localize",
                         job_type="localize")
    log_job_overrides(logger)
    metrics = evaluate_ensemble(cfg.run_dir, settings, out_dir=run_dir, device=cfg.device, logger=logger or None,
                                runtime=cfg.runtime, precision=cfg.inference_precision)
    if logger:
        logger.finalize("success")
        finish_logger(logger)
    return metrics["recall_5cm_5deg"]
