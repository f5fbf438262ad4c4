"""Scene preparation: landmark selection, dense mesh, visibility labels (``python src/prepare.py``).

Stages run in order; each writes config-keyed artifacts (see :mod:`sldstar.pipelines.artifacts`), so a second
run with the same config does no work and a run with another config never reuses stale outputs:

1. scene       generate the synthetic scene if needed, validate the Indoor-6 files
2. landmarks   ordered greedy selection from the SfM model -> landmarks/landmarks-<N><tag>.txt
               and the SfM-track labels -> landmarks/visibility-<N><tag>_sfm.txt
3. mesh        monocular depth -> robust affine alignment to the SfM points -> TSDF fusion -> mesh/mesh-<h>.ply
4. visibility  per label source (mesh | sfm_depth) -> landmarks/visibility-<N><tag>_<source>.txt
5. report      label precision/recall against the synthetic ground truth; pictures (top view, patch mosaic)

``<tag>`` is the configured tag followed by a hash of the selection config and the SfM model, so landmark sets
made with different settings live side by side.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from sldstar.io_utils import atomic_write_text, config_hash
from sldstar.pipelines.artifacts import fingerprint, run_stage
from sldstar.pipelines.artifacts import plain_config as _plain
from sldstar.scene.indoor6 import Indoor6Scene, read_depth, read_landmarks, read_visibility, session_of
from sldstar.visibility.depth_alignment import depth_at_image_size

log = logging.getLogger(__name__)

VISIBILITY_SOURCES = ("mesh", "sfm", "sfm_depth")


# ----------------------------------------------------------------------------------------------
# Stage 1: the scene
# ----------------------------------------------------------------------------------------------


def ensure_scene(scene_cfg, progress: bool = True) -> Indoor6Scene:
    """Open the configured scene; a synthetic scene is generated first (cached by its config hash)."""
    scene_cfg = _plain(scene_cfg)
    root = Path(scene_cfg["root"])
    if scene_cfg["kind"] == "synthetic":
        from sldstar.scene.synthetic import SyntheticSceneConfig, generate_scene

        gen_cfg = SyntheticSceneConfig(**scene_cfg.get("generator", {}))
        scene = generate_scene(gen_cfg, root, scene_cfg["name"], progress=progress)
    else:
        scene = Indoor6Scene(root, scene_cfg["name"])
    scene.validate()
    return scene


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------


@dataclass
class PreparedScene:
    """What training needs from preparation: the scene, the ordered landmarks and their label files."""

    scene: Indoor6Scene
    num_landmarks: int
    tag: str
    landmarks_path: Path
    visibility_paths: dict[str, Path] = field(default_factory=dict)
    mesh_path: Path | None = None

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


def _model_files(scene: Indoor6Scene) -> list[Path]:
    return sorted(scene.colmap_dir().glob("*"))


# ----------------------------------------------------------------------------------------------
# Stage 2: landmarks
# ----------------------------------------------------------------------------------------------


def landmark_stage(scene: Indoor6Scene, scene_cfg: dict) -> tuple[str, Path, Path, dict]:
    from sldstar.landmarks.selection import SelectionConfig, select_from_model, sfm_visibility
    from sldstar.scene.colmap import read_model

    num = int(scene_cfg["num_landmarks"])
    sel_cfg = SelectionConfig(**scene_cfg.get("selection", {}))
    key = {"selection": _plain(scene_cfg.get("selection", {})), "num_landmarks": num,
           "model": fingerprint(_model_files(scene))}
    tag = f"{scene_cfg.get('landmark_tag', '')}{config_hash(key)[:6]}"
    lm_path = scene.landmark_path(num, tag)
    sfm_vis_path = scene.visibility_path(num, tag, "_sfm")

    def compute():
        from sldstar.scene.indoor6 import write_landmarks, write_visibility

        model = read_model(scene.colmap_dir())
        sessions = np.array([session_of(n) for n in model.image_names])
        selected, _ = select_from_model(model.xyz, model.track_offsets, model.track_images, model.R, model.t,
                                        sessions, num, sel_cfg)
        image_to_frame = frame_of_sfm_image(scene, model.image_names)
        vis = sfm_visibility(selected, model.track_offsets, model.track_images, image_to_frame, scene.num_images)
        write_visibility(sfm_vis_path, vis)
        write_landmarks(lm_path, model.xyz[selected])
        log.info("selected %d landmarks from %d SfM points", len(selected), model.num_points)

    run_stage("landmarks", [lm_path, sfm_vis_path], key, compute)
    return tag, lm_path, sfm_vis_path, key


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


def depth_files(scene: Indoor6Scene) -> list[Path | None]:
    """Per frame: the monocular depth file, else the release's metric scaled_depth file, else None."""
    files = []
    for name in scene.image_names:
        mono, scaled = scene.mono_depth_path(name), scene.depth_path(name)
        files.append(mono if mono.exists() else scaled if scaled.exists() else None)
    return files


def mesh_stage(scene: Indoor6Scene, scene_cfg: dict, progress: bool = True) -> tuple[Path, DepthSource, dict]:
    from sldstar.scene.colmap import read_model
    from sldstar.visibility.depth_alignment import DepthAlignmentConfig, align_depths, track_length_mask
    from sldstar.visibility.tsdf import fuse_tsdf, write_mesh

    files = depth_files(scene)
    if not any(f is not None for f in files):
        raise FileNotFoundError(
            f"{scene.depth_dir}: no depth maps found (expected depth/<image>.npy monocular depth, e.g. from a "
            "monocular depth network, or the release's depth/<image>.scaled_depth.npy); the mesh visibility source "
            "needs them (use visibility=sfm to train without)")
    align_cfg_dict = _plain(scene_cfg.get("alignment", {}))
    tsdf_cfg = _plain(scene_cfg.get("tsdf", {}))
    key = {"alignment": align_cfg_dict, "tsdf": tsdf_cfg, "model": fingerprint(_model_files(scene)),
           "depth": fingerprint([f for f in files if f is not None])}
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
        result = align_depths(provisional.raw, K, R, t, obs_frame, model.track_xy, model.xyz[point_of_obs], cfg,
                              obs_mask=use, width=W, height=H, progress=progress)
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
        mesh = fuse_tsdf(source.metric, K, R, t, W, H, np.flatnonzero(kept), progress=progress, **tsdf_cfg)
        write_mesh(mesh, mesh_path)
        atomic_write_text(align_path, json.dumps(report))

    run_stage("mesh", [mesh_path, align_path], key, compute)
    report = json.loads(align_path.read_text())
    print(f"dense mesh: {report['images_kept']} of {report['images_train']} train images kept after depth "
          f"alignment -> {mesh_path}")
    return mesh_path, DepthSource(scene, files, np.array(report["scale"]), np.array(report["shift"])), key


# ----------------------------------------------------------------------------------------------
# Stage 4: visibility
# ----------------------------------------------------------------------------------------------


def visibility_stage(scene, source, num, tag, lm_path, sfm_vis_path, lm_key, mesh_info, params) -> Path:
    from sldstar.scene.indoor6 import write_visibility

    if source == "sfm":
        return sfm_vis_path
    K, R, t, W, H = camera_arrays(scene)
    mesh_path, depth, mesh_key = mesh_info
    key = {"source": source, "params": params, "landmarks": config_hash(lm_key), "mesh": config_hash(mesh_key)}
    # The label file name carries a hash of what made it, so labels from other mesh or threshold settings never
    # overwrite each other and a trained ensemble (keyed by this name) always knows which labels it saw.
    path = scene.visibility_path(num, tag, f"_{source}-{config_hash(key)[:6]}")

    def compute():
        landmarks = read_landmarks(lm_path)
        if source == "mesh":
            from sldstar.visibility.mesh_visibility import MeshVisibilityConfig, mesh_visibility
            from sldstar.visibility.tsdf import read_mesh

            vis = mesh_visibility(read_mesh(mesh_path), landmarks, K, R, t, W, H, MeshVisibilityConfig(**params),
                                  progress=True)
        elif source == "sfm_depth":
            from sldstar.visibility.sfm_depth import sfm_depth_visibility

            sfm_vis = read_visibility(sfm_vis_path, shape=(num, scene.num_images))
            vis, _normals = sfm_depth_visibility(sfm_vis, landmarks, K, R, t, W, H, depth.metric, progress=True,
                                                 **params)
        else:
            raise ValueError(f"unknown visibility source {source!r}; expected one of {VISIBILITY_SOURCES}")
        write_visibility(path, vis)

    run_stage(f"visibility:{source}", [path], key, compute)
    return path


# ----------------------------------------------------------------------------------------------
# Stage 5: label quality against the synthetic ground truth
# ----------------------------------------------------------------------------------------------


def label_quality_stage(prepared: PreparedScene, scene_cfg: dict) -> Path | None:
    from sldstar.scene.synthetic import ground_truth_mesh_path
    from sldstar.visibility.quality import (
        GT_MAX_OFFSET_M,
        ground_truth_visibility,
        label_quality,
        mesh_accuracy,
        quality_table,
    )
    from sldstar.visibility.tsdf import read_mesh

    scene = prepared.scene
    gt_mesh = ground_truth_mesh_path(scene.root, scene.name)
    if not gt_mesh.exists():
        log.info("no ground-truth mesh at %s: label quality report skipped", gt_mesh)
        return None
    out = scene.scene_dir / "reports" / f"label_quality-{prepared.num_landmarks}{prepared.tag}.md"
    key = {"sources": {s: fingerprint([p]) for s, p in prepared.visibility_paths.items()},
           "gt": fingerprint([gt_mesh]), "mesh": fingerprint([prepared.mesh_path] if prepared.mesh_path else [])}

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

    run_stage("label_quality", [out], key, compute)
    print(out.read_text())
    return out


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
    num = int(scene_cfg["num_landmarks"])
    tag, lm_path, sfm_vis_path, lm_key = landmark_stage(scene, scene_cfg)
    prepared = PreparedScene(scene, num, tag, lm_path, {"sfm": sfm_vis_path})
    mesh_info = None
    if {"mesh", "sfm_depth"} & set(sources):
        mesh_info = mesh_stage(scene, scene_cfg, progress=progress)
        prepared.mesh_path = mesh_info[0]
    for source in sources:
        if source in ("mesh", "sfm_depth"):
            prepared.visibility_paths[source] = visibility_stage(
                scene, source, num, tag, lm_path, sfm_vis_path, lm_key, mesh_info, _plain(params.get(source, {})))
    if label_quality and scene_cfg["kind"] == "synthetic":
        label_quality_stage(prepared, scene_cfg)
    if pictures:
        from sldstar.evaluation.pictures import prepare_pictures

        prepare_pictures(prepared)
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
        return released_labels(cfg.scene, vis)
    sources = list(dict.fromkeys([*cfg.prepare.sources, vis.source]))
    # the other sources with their own group's thresholds (not the code defaults), the selected one as configured
    params = {s: _plain(c.params) for s, c in (cfg.prepare.get("source_configs") or {}).items()}
    params[vis.source] = _plain(vis.params)
    return prepare_scene(cfg.scene, sources, params, label_quality=cfg.prepare.label_quality,
                         pictures=cfg.prepare.pictures)


def run(cfg: DictConfig) -> None:
    prepared = prepare_from_config(cfg)
    print(f"landmarks: {prepared.landmarks_path}")
    for s, p in prepared.visibility_paths.items():
        print(f"visibility[{s}]: {p}")
