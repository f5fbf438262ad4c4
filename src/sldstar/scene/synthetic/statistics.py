"""Statistics of a generated scene: is its SfM model dense and accurate enough for landmark localization?

Reported (and checked by the issue): the number of SfM points, their mean track length, their distance to
the exact mesh, and how many of them, and of a landmark selection of ``num_landmarks`` points (the project's
greedy selection, official ``utils/landmark_selection.py``), the exact mesh says are visible in each test image.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from sldstar.landmarks.selection import NotEnoughLandmarkCandidatesError, SelectionConfig, select_from_model
from sldstar.scene.colmap import SfMModel
from sldstar.scene.indoor6 import session_of
from sldstar.visibility.mesh_visibility import MeshRaycaster, mesh_visibility

#: Landmark-selection constants for a scene a few metres across: those of ``conf/scene/synthetic.yaml``
#: (the official ones, ``utils/landmark_selection.py``, assume Indoor-6's thousands of images: track length > 25,
#: radius 5 m).
SCENE_SCALE_SELECTION = {"min_track_length": 6, "max_depth_mean": 6.0, "min_angular_span": 0.15,
                         "initial_radius": 1.0}


def _summary(values: np.ndarray) -> dict:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"min": None, "median": None, "mean": None, "max": None}
    return {"min": float(v.min()), "median": float(np.median(v)), "mean": float(v.mean()), "max": float(v.max())}


def scene_statistics(model: SfMModel, mesh: o3d.geometry.TriangleMesh, K: np.ndarray, R_test: np.ndarray,
                     t_test: np.ndarray, width: int, height: int, num_landmarks: int = 300,
                     selection_cfg=None) -> dict:
    """JSON-ready statistics of an SfM model against the exact mesh and the test cameras (R (M, 3, 3), t (M, 3)).

    ``selection_cfg`` is a :class:`sldstar.landmarks.selection.SelectionConfig` (default:
    :data:`SCENE_SCALE_SELECTION`); if fewer candidates pass its filters than ``num_landmarks``, the
    landmark entry holds the error message instead of counts.
    """
    selection_cfg = selection_cfg or SelectionConfig(**SCENE_SCALE_SELECTION)
    caster = MeshRaycaster(mesh)
    pts = o3d.core.Tensor(model.xyz.astype(np.float32))
    dist = caster.scene.compute_distance(pts).numpy()
    lengths = model.track_lengths()
    stats = {
        "num_points": model.num_points,
        "num_train_images": model.num_images,
        "mean_track_length": float(lengths.mean()),
        "median_track_length": float(np.median(lengths)),
        "mean_reprojection_error_px": float(model.errors.mean()),
        "point_to_mesh_m": {**_summary(dist), "fraction_within_2cm": float(np.mean(dist < 0.02))},
    }
    vis_all = mesh_visibility(caster, model.xyz, K, R_test, t_test, width, height)
    stats["visible_sfm_points_per_test_image"] = _summary(vis_all.sum(axis=0))
    session = np.array([session_of(n) for n in model.image_names])
    try:
        chosen, _ = select_from_model(model.xyz, model.track_offsets, model.track_images, model.R, model.t,
                                      session, num_landmarks, selection_cfg)
    except NotEnoughLandmarkCandidatesError as err:
        stats["landmarks"] = {"num_landmarks": num_landmarks, "error": str(err)}
        return stats
    vis = mesh_visibility(caster, model.xyz[chosen], K, R_test, t_test, width, height)
    per_image = vis.sum(axis=0)
    stats["landmarks"] = {"num_landmarks": num_landmarks, "visible_per_test_image": _summary(per_image),
                          "fraction_of_test_images_with_40_or_more": float(np.mean(per_image >= 40))}
    return stats
