"""Scene preparation: landmark selection, dense mesh, visibility labels (``python src/prepare.py``).

Stages run in order; each writes config-keyed artifacts (see :mod:`sldstar.pipelines.artifacts`), so a second
run with the same config does no work and a run with another config never reuses stale outputs:

1. scene       generate the synthetic scene if needed, validate the Indoor-6 files
2. landmarks   ordered greedy selection from the SfM model -> landmarks/landmarks-<N><tag>.txt
               and the SfM-track labels -> landmarks/visibility-<N><tag>_sfm.txt
3. mesh        monocular depth -> robust affine alignment to the SfM points -> TSDF fusion -> mesh/mesh-<h>.ply
4. visibility  per label source (mesh | sfm_depth) -> landmarks/visibility-<N><tag>_<source>.txt
5. report      label precision/recall against the synthetic ground truth; pictures (top view, patch mosaic);
               view coverage: each val / test camera's distance to the training cameras (any scene)

``<tag>`` is the configured tag followed by a hash of the selection config and the SfM model, so landmark sets
made with different settings live side by side.

Each stage's key holds, besides its settings, a content fingerprint of every input it reads (:class:`SceneInputs`):
an edited pose, intrinsics file, SfM model, depth map or landmark file re-runs exactly the stages that read it.
Generation holds a lock on the scene folder and each stage a lock on its outputs, so a second ``prepare`` waits
and then reuses the result (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from sldstar.evaluation.pictures import draw_pictures, picture_paths
from sldstar.evaluation.view_coverage import DEFAULT_MAX_ANGLE_DEG, coverage_report
from sldstar.io_utils import array_hash, atomic_write_text, config_hash
from sldstar.landmarks.selection import SelectionConfig, select_from_model, sfm_visibility
from sldstar.pipelines.artifacts import (
    DIGESTS_FILE,
    FileDigests,
    hold_lock,
    remove_stale_generation,
    run_stage,
    scene_lock_file,
)
from sldstar.pipelines.artifacts import plain_config as _plain
from sldstar.pipelines.validate import validate_config
from sldstar.scene.colmap import read_model
from sldstar.scene.indoor6 import (
    Indoor6Scene,
    SceneFormatError,
    read_depth,
    read_landmarks,
    read_visibility,
    session_of,
    write_landmarks,
    write_visibility,
)
from sldstar.scene.synthetic import SyntheticSceneConfig, generate_scene, ground_truth_mesh_path
from sldstar.visibility.depth_alignment import (
    DepthAlignmentConfig,
    DepthDataError,
    align_depths,
    depth_at_image_size,
    track_length_mask,
)
from sldstar.visibility.mesh_visibility import MeshVisibilityConfig, mesh_visibility
from sldstar.visibility.quality import (
    GT_MAX_OFFSET_M,
    ground_truth_visibility,
    label_quality,
    mesh_accuracy,
    quality_table,
)
from sldstar.visibility.sfm_depth import sfm_depth_visibility
from sldstar.visibility.tsdf import fuse_tsdf, read_mesh, write_mesh

log = logging.getLogger(__name__)

VISIBILITY_SOURCES = ("mesh", "sfm", "sfm_depth")


# ----------------------------------------------------------------------------------------------
# Stage 1: the scene
# ----------------------------------------------------------------------------------------------


def ensure_scene(scene_cfg, progress: bool = True) -> Indoor6Scene:
    """Open the configured scene; a synthetic scene is generated first (cached by its config hash).

    Generation holds the scene's lock (``<root>/.locks/<name>.lock``): a second process waits for the first one's
    scene and reuses it instead of replacing the folder under it; temporary folders of an interrupted generation
    are removed under that lock."""
    scene_cfg = _plain(scene_cfg)
    root = Path(scene_cfg["root"])
    if scene_cfg["kind"] == "synthetic":
        gen_cfg = SyntheticSceneConfig(**scene_cfg.get("generator", {}))
        with hold_lock(scene_lock_file(root, scene_cfg["name"]), f"scene {scene_cfg['name']}"):
            remove_stale_generation(root, scene_cfg["name"])
            scene = generate_scene(gen_cfg, root, scene_cfg["name"], progress=progress)
    else:
        scene = Indoor6Scene(root, scene_cfg["name"])
    scene.validate()
    return scene


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------


class SceneInputs:
    """Content fingerprints of what the stages (and training) read from a scene, for their keys.

    Poses and intrinsics are hashed as parsed (the scene has read every one of them already); files (SfM model,
    depth maps, images, label files, meshes) by their SHA-256 through :class:`FileDigests`, stored in
    ``<scene>/.digests.json``, so a file is read again only after its size or times changed.
    """

    def __init__(self, scene: Indoor6Scene):
        self.scene = scene
        self.digests = FileDigests(scene.scene_dir / DIGESTS_FILE)

    @cached_property
    def cameras(self) -> str:
        """K, R, t and image size of every frame (all of them: poses.txt and intrinsics.txt)."""
        return array_hash(*camera_arrays(self.scene))

    @cached_property
    def frames(self) -> str:
        """The image list and each image's COLMAP name (how SfM images map to frames)."""
        return config_hash([[f.name, f.intrinsics.colmap_name] for f in self.scene.frames])

    def split(self, name: str) -> str:
        return array_hash(self.scene.split_indices(name))

    def model(self) -> list:
        """[name, sha256] of the files of the SfM model (train images)."""
        return self.digests.fingerprint(p for p in self.scene.colmap_dir().glob("*") if not p.name.startswith("."))

    def file(self, path: Path | None) -> str | None:
        return None if path is None else self.digests.digest(path)

    def files(self, paths) -> dict:
        """One entry for many files (depth maps, images): their number and a hash of their [name, sha256] list."""
        listed = self.digests.fingerprint(paths)
        return {"count": len(listed), "sha256": config_hash(listed)}

    def images(self, indices=None) -> dict:
        frames = self.scene.frames if indices is None else [self.scene.frames[i] for i in indices]
        return self.files(self.scene.image_path(f.name) for f in frames)

    def save(self) -> None:
        self.digests.save()


@dataclass
class PreparedScene:
    """What training needs from preparation: the scene, the ordered landmarks and their label files."""

    scene: Indoor6Scene
    num_landmarks: int
    tag: str
    landmarks_path: Path
    visibility_paths: dict[str, Path] = field(default_factory=dict)
    mesh_path: Path | None = None
    inputs: SceneInputs | None = None

    def __post_init__(self):
        if self.inputs is None:
            self.inputs = SceneInputs(self.scene)

    @property
    def landmarks(self) -> np.ndarray:
        return read_landmarks(self.landmarks_path)

    def visibility(self, source: str) -> np.ndarray:
        if source not in self.visibility_paths:
            prepared = sorted(self.visibility_paths)
            raise ValueError(f"visibility source {source!r} was not prepared; prepared: {prepared}")
        return read_visibility(self.visibility_paths[source], shape=(self.num_landmarks, self.scene.num_images))


# ----------------------------------------------------------------------------------------------
# Helpers shared by the stages
# ----------------------------------------------------------------------------------------------


def frame_of_sfm_image(scene: Indoor6Scene, image_names: list[str]) -> np.ndarray:
    """Map each SfM image name to the scene frame whose intrinsics file names it (-1 if none)."""
    by_name = {f.intrinsics.colmap_name: f.index for f in scene.frames}
    by_base = {Path(n).name: i for n, i in by_name.items()}
    return np.array([by_name.get(n, by_base.get(Path(n).name, -1)) for n in image_names], dtype=np.int64)


def camera_arrays(scene: Indoor6Scene):
    """K (M,3,3), R (M,3,3), t (M,3), width (M,), height (M,) of all frames, at the original image size."""
    R, t = scene.poses()
    return (scene.intrinsics_matrices(), R, t, np.array([f.width for f in scene.frames]),
            np.array([f.height for f in scene.frames]))


# ----------------------------------------------------------------------------------------------
# Stage 2: landmarks
# ----------------------------------------------------------------------------------------------


def landmark_stage(scene: Indoor6Scene, scene_cfg: dict, inputs: SceneInputs | None = None) -> tuple[str, Path, Path]:
    """Landmark selection and the SfM-track labels; reads the SfM model and the frames' COLMAP names."""
    inputs = inputs or SceneInputs(scene)
    num = int(scene_cfg["num_landmarks"])
    sel_cfg = SelectionConfig(**scene_cfg.get("selection", {}))
    # a key left at null (the official behaviour) stays out of the hash, so scenes prepared before it existed keep
    # their landmark files
    selection = {k: v for k, v in _plain(scene_cfg.get("selection", {})).items() if v is not None}
    key = {"selection": selection, "num_landmarks": num, "model": inputs.model(), "frames": inputs.frames}
    inputs.save()
    tag = f"{scene_cfg.get('landmark_tag', '')}{config_hash(key)[:6]}"
    lm_path = scene.landmark_path(num, tag)
    sfm_vis_path = scene.visibility_path(num, tag, "_sfm")

    def compute():
        model = read_model(scene.colmap_dir())
        sessions = np.array([session_of(n) for n in model.image_names])
        selected, _ = select_from_model(model.xyz, model.track_offsets, model.track_images, model.R, model.t,
                                        sessions, num, sel_cfg)
        image_to_frame = frame_of_sfm_image(scene, model.image_names)
        vis = sfm_visibility(selected, model.track_offsets, model.track_images, image_to_frame, scene.num_images)
        write_visibility(sfm_vis_path, vis)
        write_landmarks(lm_path, model.xyz[selected])
        log.info("selected %d landmarks from %d SfM points", len(selected), model.num_points)

    run_stage("landmarks", [lm_path, sfm_vis_path], key, compute, lock_dir=scene.scene_dir, digests=inputs.digests)
    return tag, lm_path, sfm_vis_path


# ----------------------------------------------------------------------------------------------
# Stage 3: dense mesh
# ----------------------------------------------------------------------------------------------


@dataclass
class DepthSource:
    """Metric depth of a frame: the monocular map through the fitted affine map (a * d + b), at the image's
    resolution (a depth map of another size is resampled to it, or rejected naming the file: depth_at_image_size).
    A frame without an alignment (no fit: NaN scale) has no metric depth: ``metric`` returns None, which every
    consumer (TSDF fusion, the sfm_depth labels) reads as "no depth file"."""

    scene: Indoor6Scene
    files: list[Path | None]
    scale: np.ndarray
    shift: np.ndarray

    def raw(self, j: int) -> np.ndarray:
        if self.files[j] is None:
            raise FileNotFoundError(f"no depth map for {self.scene.image_names[j]} in {self.scene.depth_dir}")
        frame = self.scene.frames[j]
        return depth_at_image_size(read_depth(self.files[j]), frame.width, frame.height, str(self.files[j]))

    def metric(self, j: int) -> np.ndarray | None:
        if not (np.isfinite(self.scale[j]) and np.isfinite(self.shift[j])):
            return None
        d = self.raw(j)
        out = self.scale[j] * d + self.shift[j]
        out[~np.isfinite(d) | (d <= 0) | (out <= 0)] = 0.0  # 0 = no depth for TSDF / lookups
        return out


@contextlib.contextmanager
def depth_errors_named(scene: Indoor6Scene, files: list[Path | None]):
    """Re-raise a DepthDataError about one image's depth map (``err.frame``) as a SceneFormatError naming its file
    and the image's size: the visibility package knows images by index only."""
    try:
        yield
    except DepthDataError as err:
        j = err.frame
        if j is None or files[j] is None:
            raise
        frame = scene.frames[j]
        raise SceneFormatError(files[j], f"{err}; its image {frame.name} is {frame.width}x{frame.height} "
                                         "pixels") from err


def depth_files(scene: Indoor6Scene) -> list[Path | None]:
    """Per frame: the monocular depth file, else the release's metric scaled_depth file, else None."""
    files = []
    for name in scene.image_names:
        mono, scaled = scene.mono_depth_path(name), scene.depth_path(name)
        files.append(mono if mono.exists() else scaled if scaled.exists() else None)
    return files


def mesh_stage(scene: Indoor6Scene, scene_cfg: dict, progress: bool = True,
               inputs: SceneInputs | None = None) -> tuple[Path, DepthSource, Path]:
    """Depth alignment + TSDF fusion; reads the SfM model, the depth maps, every camera and the train split.
    Returns the mesh, the aligned depth and the alignment record."""
    files = depth_files(scene)
    if not any(f is not None for f in files):
        raise FileNotFoundError(
            f"{scene.depth_dir}: no depth maps found (expected depth/<image>.npy monocular depth, e.g. from a "
            "monocular depth network, or the release's depth/<image>.scaled_depth.npy); the mesh visibility source "
            "needs them (use visibility=sfm to train without)")
    inputs = inputs or SceneInputs(scene)
    align_cfg_dict = _plain(scene_cfg.get("alignment", {}))
    tsdf_cfg = _plain(scene_cfg.get("tsdf", {}))
    key = {"alignment": align_cfg_dict, "tsdf": tsdf_cfg, "model": inputs.model(),
           "depth": inputs.files(f for f in files if f is not None), "cameras": inputs.cameras,
           "frames": inputs.frames, "train": inputs.split("train")}
    inputs.save()
    h = config_hash(key)[:10]
    mesh_dir = scene.scene_dir / "mesh"
    mesh_path, align_path = mesh_dir / f"mesh-{h}.ply", mesh_dir / f"alignment-{h}.json"
    train = scene.split_indices("train")
    K, R, t, W, H = camera_arrays(scene)

    def compute():
        model = read_model(scene.colmap_dir())
        frame = frame_of_sfm_image(scene, model.image_names)
        point_of_obs = np.repeat(np.arange(model.num_points), model.track_lengths())
        obs_frame = frame[model.track_images]
        # Paper: prune 3D points seen in fewer than N images (distinct images), and use train images only.
        use = track_length_mask(point_of_obs, obs_frame, int(align_cfg_dict.get("min_point_track_length", 50)))
        use &= (obs_frame >= 0) & np.isin(obs_frame, train)
        cfg = DepthAlignmentConfig(**align_cfg_dict)
        provisional = DepthSource(scene, files, np.ones(len(files)), np.zeros(len(files)))
        with depth_errors_named(scene, files):  # W, H: a depth map of another resolution is sampled to scale
            result = align_depths(provisional.raw, K, R, t, obs_frame, model.track_xy, model.xyz[point_of_obs],
                                  cfg, obs_mask=use, width=W, height=H, progress=progress)
        kept = np.asarray(result.kept) & np.isin(np.arange(scene.num_images), train)
        report = {
            "images_train": int(len(train)), "images_kept": int(kept.sum()),
            "scale": np.asarray(result.scale).tolist(), "shift": np.asarray(result.shift).tolist(),
            "kept": kept.tolist(), "num_points": np.asarray(result.num_points).tolist(),
            "mean_residual_m": np.asarray(result.mean_residual_m).tolist(), "reason": list(result.reason),
        }
        log.info("depth alignment: kept %d of %d train images", kept.sum(), len(train))
        if kept.sum() == 0:
            raise RuntimeError(f"depth alignment kept no image (reasons: {sorted(set(result.reason))}); "
                               f"check the depth maps in {scene.depth_dir} or relax scene.alignment.*")
        source = DepthSource(scene, files, np.asarray(result.scale), np.asarray(result.shift))
        with depth_errors_named(scene, files):
            mesh = fuse_tsdf(source.metric, K, R, t, W, H, np.flatnonzero(kept), progress=progress, **tsdf_cfg)
        write_mesh(mesh, mesh_path)
        atomic_write_text(align_path, json.dumps(report))

    run_stage("mesh", [mesh_path, align_path], key, compute, lock_dir=scene.scene_dir, digests=inputs.digests)
    report = json.loads(align_path.read_text())  # verified by run_stage: its content is what the stage wrote
    print(f"dense mesh: {report['images_kept']} of {report['images_train']} train images kept after depth "
          f"alignment -> {mesh_path}")
    return mesh_path, DepthSource(scene, files, np.array(report["scale"]), np.array(report["shift"])), align_path


# ----------------------------------------------------------------------------------------------
# Stage 4: visibility
# ----------------------------------------------------------------------------------------------


def visibility_stage(scene, source, num, tag, lm_path, sfm_vis_path, mesh_info, params,
                     inputs: SceneInputs | None = None) -> Path:
    """Labels of one source; reads the landmarks, every camera and the mesh (mesh) or the SfM labels and the
    aligned depth maps (sfm_depth)."""
    if source == "sfm":
        return sfm_vis_path
    inputs = inputs or SceneInputs(scene)
    K, R, t, W, H = camera_arrays(scene)
    mesh_path, depth, align_path = mesh_info
    key = {"source": source, "params": params, "landmarks": inputs.file(lm_path), "cameras": inputs.cameras}
    if source == "mesh":
        key["mesh"] = inputs.file(mesh_path)
    else:  # sfm_depth: the metric depth maps are the raw files through the fitted alignment
        key.update(sfm_labels=inputs.file(sfm_vis_path), alignment=inputs.file(align_path),
                   depth=inputs.files(f for f in depth.files if f is not None))
    inputs.save()
    # The label file name carries a hash of what made it, so labels from other mesh or threshold settings never
    # overwrite each other and a trained ensemble (keyed by this name) always knows which labels it saw.
    path = scene.visibility_path(num, tag, f"_{source}-{config_hash(key)[:6]}")

    def compute():
        landmarks = read_landmarks(lm_path)
        if source == "mesh":
            vis = mesh_visibility(read_mesh(mesh_path), landmarks, K, R, t, W, H, MeshVisibilityConfig(**params),
                                  progress=True)
        elif source == "sfm_depth":
            sfm_vis = read_visibility(sfm_vis_path, shape=(num, scene.num_images))
            with depth_errors_named(scene, depth.files):
                vis, _normals = sfm_depth_visibility(sfm_vis, landmarks, K, R, t, W, H, depth.metric,
                                                     progress=True, **params)
        else:
            raise ValueError(f"unknown visibility source {source!r}; expected one of {VISIBILITY_SOURCES}")
        write_visibility(path, vis)

    run_stage(f"visibility:{source}", [path], key, compute, lock_dir=scene.scene_dir, digests=inputs.digests)
    return path


# ----------------------------------------------------------------------------------------------
# Stage 5: label quality against the synthetic ground truth
# ----------------------------------------------------------------------------------------------


def label_quality_stage(prepared: PreparedScene, scene_cfg: dict) -> Path | None:
    scene = prepared.scene
    gt_mesh = ground_truth_mesh_path(scene.root, scene.name)
    if not gt_mesh.exists():
        log.info("no ground-truth mesh at %s: label quality report skipped", gt_mesh)
        return None
    out = scene.scene_dir / "reports" / f"label_quality-{prepared.num_landmarks}{prepared.tag}.md"
    inputs = prepared.inputs
    key = {"sources": {s: inputs.file(p) for s, p in prepared.visibility_paths.items()},
           "gt": inputs.file(gt_mesh), "mesh": inputs.file(prepared.mesh_path),
           "landmarks": inputs.file(prepared.landmarks_path), "cameras": inputs.cameras, "train": inputs.split("train")}
    inputs.save()

    def compute():
        K, R, t, W, H = camera_arrays(scene)
        truth, offset = ground_truth_visibility(read_mesh(gt_mesh), prepared.landmarks, K, R, t, W, H)
        log.info("ground truth: %d of %d landmarks within %.0f cm of the true surface (median offset %.1f mm)",
                 (offset <= GT_MAX_OFFSET_M).sum(), len(offset), 100 * GT_MAX_OFFSET_M, 1000 * np.median(offset))
        train = scene.split_indices("train")
        rows = {s: label_quality(prepared.visibility(s), truth, columns=train) for s in prepared.visibility_paths}
        table = quality_table(rows)
        atomic_write_text(out, f"# Label quality on {scene.name} (train images, vs ground-truth visibility)\n\n"
                               f"{table}\n\nGround truth: landmarks snapped to the exact mesh (median offset "
                               f"{1000 * np.median(offset):.1f} mm; {(offset > GT_MAX_OFFSET_M).sum()} farther than "
                               f"{100 * GT_MAX_OFFSET_M:.0f} cm count as visible nowhere), unoccluded and "
                               "front-facing.\n")
        scalars = {s: {k: v for k, v in r.items() if np.ndim(v) == 0} for s, r in rows.items()}
        if prepared.mesh_path is not None:
            acc = mesh_accuracy(read_mesh(prepared.mesh_path), read_mesh(gt_mesh))
            scalars["mesh_accuracy"] = acc
            text = out.read_text() + (f"\nDense mesh vs the true surface: median {100 * acc['median_m']:.1f} cm, "
                                      f"90 % within {100 * acc['p90_m']:.1f} cm ({acc['num_vertices']} vertices).\n")
            atomic_write_text(out, text)
        atomic_write_text(out.with_suffix(".json"), json.dumps(scalars, default=float, indent=1))

    run_stage("label_quality", [out], key, compute, lock_dir=scene.scene_dir, digests=inputs.digests)
    print(out.read_text())
    return out


def view_coverage_stage(scene: Indoor6Scene, inputs: SceneInputs | None = None,
                        max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> Path:
    """``reports/view_coverage.md`` / ``.json``: how far each val and test camera is from the training cameras
    (sldstar.evaluation.view_coverage); reads every camera and the splits. Any scene with query poses (Indoor-6
    ships them; a val session's distances say whether it can stand in for the test session's views)."""
    inputs = inputs or SceneInputs(scene)
    key = {"cameras": inputs.cameras, "frames": inputs.frames, "max_angle_deg": float(max_angle_deg),
           **{split: inputs.split(split) for split in ("train", "val", "test")}}
    inputs.save()
    out = scene.scene_dir / "reports" / "view_coverage.md"

    def compute():
        text, data = coverage_report(scene, max_angle_deg=max_angle_deg)
        atomic_write_text(out.with_suffix(".json"), json.dumps(data, indent=1))
        atomic_write_text(out, text)

    run_stage("view_coverage", [out, out.with_suffix(".json")], key, compute, lock_dir=scene.scene_dir,
              digests=inputs.digests)
    print(out.read_text())
    return out


def pictures_stage(prepared: PreparedScene) -> list[Path]:
    """The top view and the landmark patch mosaic; reads the landmarks, the SfM model, the mesh, the labels, the
    train cameras and the train images."""
    scene, inputs = prepared.scene, prepared.inputs
    train = scene.split_indices("train")
    key = {"landmarks": inputs.file(prepared.landmarks_path), "model": inputs.model(),
           "mesh": inputs.file(prepared.mesh_path),
           "labels": {s: inputs.file(p) for s, p in prepared.visibility_paths.items()},
           "cameras": inputs.cameras, "train": inputs.split("train"), "images": inputs.images(train)}
    inputs.save()
    outputs = list(picture_paths(prepared))
    run_stage("pictures", outputs, key, lambda: draw_pictures(prepared), lock_dir=scene.scene_dir,
              digests=inputs.digests)
    return outputs


# ----------------------------------------------------------------------------------------------
# Entry points
# ----------------------------------------------------------------------------------------------


def prepare_scene(scene_cfg, sources=VISIBILITY_SOURCES, params: dict | None = None, label_quality: bool = True,
                  pictures: bool = True, progress: bool = True) -> PreparedScene:
    """Run every stage for ``sources`` (subset of mesh | sfm | sfm_depth); ``params[source]`` are its thresholds."""
    scene_cfg = _plain(scene_cfg)
    params = params or {}
    unknown = set(sources) - set(VISIBILITY_SOURCES) - {"file"}
    if unknown:
        raise ValueError(f"unknown visibility sources {sorted(unknown)}; expected {VISIBILITY_SOURCES}")
    scene = ensure_scene(scene_cfg, progress=progress)
    inputs = SceneInputs(scene)
    num = int(scene_cfg["num_landmarks"])
    tag, lm_path, sfm_vis_path = landmark_stage(scene, scene_cfg, inputs)
    prepared = PreparedScene(scene, num, tag, lm_path, {"sfm": sfm_vis_path}, inputs=inputs)
    mesh_info = None
    if {"mesh", "sfm_depth"} & set(sources):
        mesh_info = mesh_stage(scene, scene_cfg, progress=progress, inputs=inputs)
        prepared.mesh_path = mesh_info[0]
    for source in sources:
        if source in ("mesh", "sfm_depth"):
            prepared.visibility_paths[source] = visibility_stage(
                scene, source, num, tag, lm_path, sfm_vis_path, mesh_info, _plain(params.get(source, {})), inputs)
    if label_quality and scene_cfg["kind"] == "synthetic":
        label_quality_stage(prepared, scene_cfg)
    if pictures:
        pictures_stage(prepared)
    return prepared


def released_labels(scene_cfg, vis_cfg) -> PreparedScene:
    """Landmarks and visibility shipped with a downloaded Indoor-6 scene (visibility=release), used as they are."""
    scene = ensure_scene(scene_cfg)
    lm_path = scene.landmarks_dir / vis_cfg.landmark_file
    vis_path = scene.landmarks_dir / vis_cfg.visibility_file
    num = len(read_landmarks(lm_path))
    read_visibility(vis_path, shape=(num, scene.num_images))  # validate the shape once, with a clear error
    return PreparedScene(scene, num, lm_path.stem.split("-", 1)[1], lm_path, {"file": vis_path})


def prepare_from_config(cfg: DictConfig) -> PreparedScene:
    """Preparation as configured in a train/prepare config (the selected visibility source always included)."""
    vis = cfg.visibility
    if vis.source == "file":
        prepared = released_labels(cfg.scene, vis)
    else:
        sources = list(dict.fromkeys([*cfg.prepare.sources, vis.source]))
        # the other sources with their own group's thresholds (not the code defaults), the selected one as configured
        params = {s: _plain(c.params) for s, c in (cfg.prepare.get("source_configs") or {}).items()}
        params[vis.source] = _plain(vis.params)
        prepared = prepare_scene(cfg.scene, sources, params, label_quality=cfg.prepare.label_quality,
                                 pictures=cfg.prepare.pictures)
    if cfg.prepare.view_coverage_angle_deg is not None:  # any scene, any labels: it reads only the cameras
        view_coverage_stage(prepared.scene, prepared.inputs, cfg.prepare.view_coverage_angle_deg)
    return prepared


def run(cfg: DictConfig) -> None:
    validate_config(cfg)
    prepared = prepare_from_config(cfg)
    print(f"landmarks: {prepared.landmarks_path}")
    for s, p in prepared.visibility_paths.items():
        print(f"visibility[{s}]: {p}")
