"""Compare visibility label sources (e.g. mesh, sfm, sfm_depth) against a reference labelling."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from sldstar.visibility.mesh_visibility import MeshRaycaster, MeshVisibilityConfig, mesh_visibility
from sldstar.visibility.tsdf import read_mesh


def _ratio(num, den):
    """num / den elementwise, NaN where den == 0 (an undefined precision or recall)."""
    num = np.asarray(num, dtype=np.float64)
    den = np.asarray(den, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def label_quality(pred, truth, columns=None) -> dict:
    """Precision / recall / F1 of predicted visibility labels against reference labels.

    Args:
        pred, truth: (N, M) bool (landmarks x images).
        columns: optional image columns to evaluate (index array or (M,) bool mask), e.g. the train images.
    Returns:
        dict with the totals ``tp``, ``fp``, ``fn`` (int), ``precision``, ``recall``, ``f1`` (float, NaN when
        undefined), ``mean_positives_per_landmark`` (mean predicted positives per landmark), and per-landmark
        (N,) arrays ``positives_per_landmark`` (predicted), ``truth_positives_per_landmark``,
        ``tp_per_landmark``, ``precision_per_landmark``, ``recall_per_landmark``.
    """
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.ndim != 2 or pred.shape != truth.shape:
        raise ValueError(f"pred and truth must be (N, M) matrices of the same shape, got {pred.shape} and "
                         f"{truth.shape}")
    pred, truth = pred.astype(bool), truth.astype(bool)
    if columns is not None:
        columns = np.asarray(columns)
        if columns.dtype == bool and columns.shape != (pred.shape[1],):
            raise ValueError(f"a boolean column mask must have shape ({pred.shape[1]},), got {columns.shape}")
        if columns.dtype != bool and (not np.issubdtype(columns.dtype, np.integer)
                                      or np.any((columns < 0) | (columns >= pred.shape[1]))):
            raise ValueError(f"columns must be image indices in [0, {pred.shape[1]}) or a boolean mask")
        pred, truth = pred[:, columns], truth[:, columns]
    tp_l = np.sum(pred & truth, axis=1)
    pos_l = pred.sum(axis=1)
    true_l = truth.sum(axis=1)
    tp, fp, fn = int(tp_l.sum()), int(pos_l.sum() - tp_l.sum()), int(true_l.sum() - tp_l.sum())
    precision = float(_ratio(tp, tp + fp))
    recall = float(_ratio(tp, tp + fn))
    f1 = float(_ratio(2 * tp, 2 * tp + fp + fn))
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "mean_positives_per_landmark": float(pos_l.mean()) if len(pos_l) else float("nan"),
        "positives_per_landmark": pos_l,
        "truth_positives_per_landmark": true_l,
        "tp_per_landmark": tp_l,
        "precision_per_landmark": _ratio(tp_l, pos_l),
        "recall_per_landmark": _ratio(tp_l, true_l),
    }


def _fmt(value: float, digits: int = 3) -> str:
    return "-" if not np.isfinite(value) else f"{value:.{digits}f}"


def quality_table(metrics_by_source: dict[str, dict]) -> str:
    """Markdown table, one row per label source, from ``{source: label_quality(...)}``."""
    lines = ["| source | precision | recall | F1 | TP | FP | FN | labels / landmark |",
             "|---|---|---|---|---|---|---|---|"]
    for source, q in metrics_by_source.items():
        lines.append(f"| {source} | {_fmt(q['precision'])} | {_fmt(q['recall'])} | {_fmt(q['f1'])} | {q['tp']} | "
                     f"{q['fp']} | {q['fn']} | {_fmt(q['mean_positives_per_landmark'], 1)} |")
    return "\n".join(lines) + "\n"


# Ground truth for label quality: a landmark counts as a real surface point if it lies within this distance of
# the exact mesh (SfM triangulation noise is a few mm; points farther off are mislocated and every "visible"
# label of them is wrong), and is then visible where its closest surface point is unoccluded and front-facing.
GT_MAX_OFFSET_M = 0.05
GT_DEPTH_TOLERANCE_M = 0.02
GT_MAX_NORMAL_ANGLE_DEG = 85.0


def ground_truth_visibility(gt_mesh, landmarks_N3, K, R, t, width, height,
                            max_offset_m: float = GT_MAX_OFFSET_M) -> tuple[np.ndarray, np.ndarray]:
    """Exact visibility of landmarks against the true mesh of a synthetic scene.

    Each landmark is snapped to its closest point on the mesh; landmarks farther than ``max_offset_m`` are
    visible nowhere. The snapped points are tested with :func:`mesh_visibility` and tight tolerances.
    Returns (visibility (N, M) bool, distance of each landmark to the surface (N,) in metres).
    """
    caster = MeshRaycaster(gt_mesh)
    closest = caster.scene.compute_closest_points(o3d.core.Tensor(np.asarray(landmarks_N3, np.float32)))
    snapped = closest["points"].numpy().astype(np.float64)
    offset = np.linalg.norm(snapped - landmarks_N3, axis=1)
    cfg = MeshVisibilityConfig(depth_tolerance_m=GT_DEPTH_TOLERANCE_M, depth_tolerance_rel=0.0,
                               max_normal_angle_deg=GT_MAX_NORMAL_ANGLE_DEG)
    vis = mesh_visibility(caster, snapped, K, R, t, width, height, cfg)
    vis &= (offset <= max_offset_m)[:, None]
    return vis, offset


def exact_visibility_of_frames(scene, landmarks_N3, frame_ids) -> np.ndarray | None:
    """(N, n) bool: whether each landmark is truly visible in each of the given frames, by the exact mesh of a
    synthetic scene (``data/ground_truth/<scene>/mesh.ply``); None for a scene without one (e.g. Indoor-6)."""
    # here, not at the top: sldstar.scene.synthetic imports sldstar.visibility (its statistics cast rays on the
    # mesh), so a module-level import would be a cycle
    from sldstar.scene.synthetic import ground_truth_mesh_path

    path = ground_truth_mesh_path(scene.root, scene.name)
    if not path.exists():
        return None
    frame_ids = np.asarray(frame_ids)
    R, t = scene.poses(frame_ids)
    frames = [scene.frames[i] for i in frame_ids]
    vis, _ = ground_truth_visibility(read_mesh(path), np.asarray(landmarks_N3, np.float64),
                                     scene.intrinsics_matrices(frame_ids), R, t,
                                     np.array([f.width for f in frames]), np.array([f.height for f in frames]))
    return vis


def mesh_accuracy(mesh, gt_mesh) -> dict:
    """Distances (metres) from the vertices of a reconstructed mesh to the true surface: median, mean, 90 %."""
    gt = MeshRaycaster(gt_mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    d = gt.scene.compute_distance(o3d.core.Tensor(vertices)).numpy().astype(np.float64)
    return {"median_m": float(np.median(d)), "mean_m": float(d.mean()), "p90_m": float(np.quantile(d, 0.9)),
            "num_vertices": int(len(d))}
