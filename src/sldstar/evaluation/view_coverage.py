"""How far each query camera is from the training cameras: what views of the scene the detectors never saw.

A detector learns a landmark's look from the training images that see it. A query camera far from every training
camera, or near ones that all look another way, sees the landmarks from where no training patch showed them; on
the synthetic scenes that is where test images are lost that a val session near the training walk does not warn
about (docs/cpu_training.md, "Seed 6's lost stretch"). Two distances per query image:

- ``nearest_camera_m``: to the nearest training camera centre;
- ``nearest_view_m``: to the nearest training camera whose optical axis is within ``max_angle_deg`` of the query's
  (inf when none is).

Poses are cam_from_world (x_cam = R x_world + t), as the scene's ``pose.txt`` files hold them. Prepare writes a
scene's report (``reports/view_coverage.md`` / ``.json``); each evaluation (an ensemble's, the SIFT baseline's)
writes ``view_coverage.txt`` beside its ``poses.txt`` with the pose errors, so that a lost image can be read against
its distance from the training views.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sldstar.evaluation.metrics import exact_error
from sldstar.geometry import camera_center
from sldstar.io_utils import atomic_write_text

#: The default angle between optical axes within which a training camera counts as looking the same way (deg).
DEFAULT_MAX_ANGLE_DEG = 30.0


@dataclass
class ViewCoverage:
    """Per query image (n,): distances in metres to the training cameras (see the module docstring)."""

    nearest_camera_m: np.ndarray
    nearest_view_m: np.ndarray
    max_angle_deg: float


def centres_and_axes(R_M33: np.ndarray, t_M3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (M, 3) and unit optical axes R^T (0, 0, 1) (M, 3) in world coordinates."""
    R, t = np.asarray(R_M33, np.float64).reshape(-1, 3, 3), np.asarray(t_M3, np.float64).reshape(-1, 3)
    return np.array([camera_center(Ri, ti) for Ri, ti in zip(R, t, strict=True)]).reshape(-1, 3), R[:, 2, :]


def view_coverage(R_query, t_query, R_train, t_train, max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> ViewCoverage:
    """Distances of n query cameras (R (n, 3, 3), t (n, 3)) to M >= 1 training cameras (R (M, 3, 3), t (M, 3))."""
    if not 0 < max_angle_deg <= 180:
        raise ValueError(f"max_angle_deg must be in (0, 180], got {max_angle_deg}")
    c_query, a_query = centres_and_axes(R_query, t_query)
    c_train, a_train = centres_and_axes(R_train, t_train)
    if len(c_train) == 0:
        raise ValueError("view_coverage needs at least one training camera")
    distance = np.linalg.norm(c_query[:, None, :] - c_train[None, :, :], axis=-1)  # (n, M)
    # compare cosines, not angles: arccos of a dot product that rounding pushed past 1 is NaN
    same_way = a_query @ a_train.T >= np.cos(np.radians(max_angle_deg)) - 1e-12
    nearest_view = np.where(same_way, distance, np.inf).min(axis=1)
    return ViewCoverage(distance.min(axis=1), nearest_view, float(max_angle_deg))


def coverage_of_split(scene, split: str, max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> ViewCoverage:
    """:func:`view_coverage` of a scene's ``split`` images against its train images (their pose files)."""
    R_train, t_train = scene.poses(scene.split_indices("train"))
    R_query, t_query = scene.poses(scene.split_indices(split))
    return view_coverage(R_query, t_query, R_train, t_train, max_angle_deg)


def _stats(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    if len(finite) == 0:  # np.quantile of all-inf values is NaN (inf - inf), not inf
        return {"median_m": float("inf"), "p90_m": float("inf"), "max_finite_m": float("nan"),
                "none_within_angle": int(len(values))}
    return {"median_m": float(np.median(values)), "p90_m": float(np.quantile(values, 0.9)),
            "max_finite_m": float(finite.max()), "none_within_angle": int(len(values) - len(finite))}


def coverage_summary(coverage: ViewCoverage) -> dict:
    """Median, 90th percentile and largest finite value of both distances, and how many images have no training
    camera within the angle (the median and percentile count those as infinitely far)."""
    return {"images": int(len(coverage.nearest_camera_m)), "max_angle_deg": coverage.max_angle_deg,
            "nearest_camera": _stats(coverage.nearest_camera_m), "nearest_view": _stats(coverage.nearest_view_m)}


def _metres(v: float) -> str:
    return "none" if not np.isfinite(v) else f"{v:.2f}"


def coverage_report(scene, splits=("val", "test"), max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG,
                    farthest: int = 10) -> tuple[str, dict]:
    """Markdown and JSON of the view coverage of ``splits`` (those with images): a summary row per split and its
    ``farthest`` images by ``nearest_view_m``; the JSON holds every image's two distances."""
    lines = [f"# View coverage of {scene.name}: query cameras against the {len(scene.split_indices('train'))} "
             "training cameras", "",
             f"Nearest camera: distance to the nearest training camera centre. Nearest view: to the nearest training "
             f"camera whose optical axis is within {max_angle_deg:g} deg of the image's ('none': no training camera "
             "looks that way). Distances in metres, in the poses' units.", "",
             "| split | images | nearest camera: median / p90 / max | nearest view: median / p90 / max | "
             "no view within the angle |", "|---|---|---|---|---|"]
    data, farthest_lines, views = {"max_angle_deg": float(max_angle_deg), "splits": {}}, [], {}
    for split in splits:
        ids = scene.split_indices(split)
        if len(ids) == 0:
            continue
        cov = coverage_of_split(scene, split, max_angle_deg)
        views[split] = (ids, cov.nearest_view_m)
        summary = coverage_summary(cov)
        cam, view = summary["nearest_camera"], summary["nearest_view"]
        lines.append(f"| {split} | {len(ids)} | {_metres(cam['median_m'])} / {_metres(cam['p90_m'])} / "
                     f"{_metres(cam['max_finite_m'])} | {_metres(view['median_m'])} / {_metres(view['p90_m'])} / "
                     f"{_metres(view['max_finite_m'])} | {view['none_within_angle']} |")
        names = [scene.image_names[j] for j in ids]
        data["splits"][split] = {**summary, "per_image": {
            n: {"nearest_camera_m": float(c), "nearest_view_m": float(v)}
            for n, c, v in zip(names, cov.nearest_camera_m, cov.nearest_view_m, strict=True)}}
        order = np.argsort(-cov.nearest_view_m, kind="stable")[:farthest]  # inf (no view) first
        farthest_lines += [f"| {split} | {names[k]} | {_metres(cov.nearest_camera_m[k])} | "
                           f"{_metres(cov.nearest_view_m[k])} |" for k in order]
    if "val" in views and "test" in views:
        beyond = beyond_val_views(views["val"][1], views["test"][1])
        names = [scene.image_names[j] for j in views["test"][0][beyond]]
        reach = float(views["val"][1].max())
        data["test_beyond_val"] = {"val_farthest_view_m": reach, "images": names}
        if names:
            verdict = (f"{len(names)} of the {len(views['test'][0])} test images are farther from a training view "
                       f"than every val image (nearest view beyond {reach:.2f} m): settings chosen on the val session "
                       f"have not met such views ({', '.join(names)}).")
        else:
            verdict = ("No test image is farther from a training view than every val image: the val session reaches "
                       "as far from the training views as the test session does.")
        lines += ["", verdict]
    if farthest_lines:
        lines += ["", f"The {farthest} images of each split farthest from a training view:", "",
                  "| split | image | nearest camera | nearest view |", "|---|---|---|---|", *farthest_lines]
    return "\n".join(lines) + "\n", data


def beyond_val_views(val_view_m: np.ndarray, test_view_m: np.ndarray) -> np.ndarray:
    """Positions of the test images whose nearest view (m) is farther than every val image's (inf counts as
    farthest: a test image no training camera looks like is beyond a val session that has none such)."""
    return np.flatnonzero(np.asarray(test_view_m) > np.max(val_view_m))


VIEW_COVERAGE_FILE = "view_coverage.txt"  # an evaluation's per-image table (sldstar.pipelines.localize)
VIEW_COVERAGE_HEADER = ("# image_name nearest_train_camera_m nearest_train_view_m rot_err_deg trans_err_m  "
                        "(nearest_train_view_m: nearest training camera looking within {angle:g} deg of the same "
                        "direction, inf if none; errors as in poses.txt)")


def view_coverage_table(image_names, coverage: ViewCoverage, rot_err_deg, trans_err_m) -> str:
    """``view_coverage.txt`` of an evaluation: per image its two distances and its pose errors."""
    lines = [VIEW_COVERAGE_HEADER.format(angle=coverage.max_angle_deg)]
    for row, name in enumerate(image_names):
        lines.append(f"{name} {coverage.nearest_camera_m[row]:.4f} {coverage.nearest_view_m[row]:.4f} "
                     f"{exact_error(rot_err_deg[row])} {exact_error(trans_err_m[row])}")
    return "\n".join(lines) + "\n"


def write_view_coverage(out_dir, scene, frame_ids, rot_err_deg, trans_err_m,
                        max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> Path:
    """``<out_dir>/view_coverage.txt`` of an evaluation of the images ``frame_ids`` (n,) of ``scene``, with their
    pose errors (n,) in degrees and metres; distances against the scene's train images."""
    R, t = scene.poses(frame_ids)
    coverage = view_coverage(R, t, *scene.poses(scene.split_indices("train")), max_angle_deg)
    path = Path(out_dir) / VIEW_COVERAGE_FILE
    atomic_write_text(path, view_coverage_table([scene.image_names[j] for j in frame_ids], coverage, rot_err_deg,
                                                trans_err_m))
    return path
