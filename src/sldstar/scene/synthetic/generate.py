"""Generate a synthetic scene in the exact Indoor-6 layout (docs/official_code.md §1), cached by its config hash.

What is written, for ``generate_scene(cfg, root, name)``::

    <root>/<name>/images/image-XXXXXX.color.jpg             640x360 JPEG (quality cfg.jpeg_quality)
    <root>/<name>/images/image-XXXXXX.pose.txt              cam_from_world [R|t]
    <root>/<name>/images/image-XXXXXX.intrinsics.txt        "W H f cx cy 0 <s>-frameNNNNNN.jpg"
    <root>/<name>/train_test_val.pkl, <name>_{train,val,test}.txt
    <root>/<name>/depth/image-XXXXXX.color.npy              simulated monocular depth (see depth.py)
    <root>/<name>/synthetic_config.json                     config + hash; written LAST (the cache marker)
    <root>/indoor6-colmap/<name>-tr/sparse/0/*.bin          SfM of the train images (real SIFT matching)
    <root>/ground_truth/<name>/mesh.ply                     exact mesh: never read by training
    <root>/ground_truth/<name>/{synthetic_config,lighting,depth_affine,surfaces,generation_report}.json

Images are numbered in capture order: training sessions first (session ids 1..), then validation, then test
sessions; every session's COLMAP names are ``<session id>-frame<NNNNNN>.jpg``. Everything is generated
into a temporary sibling folder ``<root>/.<name>.generating-*`` and moved into place at the end, the scene
folder (which holds the marker) last, so an interrupted run never leaves a scene that looks complete.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from sldstar.evaluation.view_coverage import view_coverage
from sldstar.io_utils import atomic_write_bytes, atomic_write_text, config_hash
from sldstar.scene.colmap import oracle_model, reconstruct_with_known_poses, write_model
from sldstar.scene.indoor6 import (
    Indoor6Scene,
    Intrinsics,
    mono_depth_name,
    write_depth,
    write_intrinsics,
    write_pose,
    write_split,
)
from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.depth import simulate_monocular_depth
from sldstar.scene.synthetic.lighting import SessionLighting, sample_session_lighting
from sldstar.scene.synthetic.render import Raycaster, Renderer, visible_points
from sldstar.scene.synthetic.statistics import scene_statistics
from sldstar.scene.synthetic.textures import TextureAtlas, make_texture
from sldstar.scene.synthetic.trajectory import Coverage, Trajectory, plan_trajectory
from sldstar.scene.synthetic.world import World, WorldGenerationError, build_world, moved_world
from sldstar.visibility.tsdf import write_mesh

log = logging.getLogger(__name__)

#: Bump when a code change alters the generated scene for the same config: it is part of the cache hash.
GENERATOR_VERSION = 1
CONFIG_FILE = "synthetic_config.json"
REPORT_FILE = "generation_report.json"
MOVED_FILE = "moved_objects.json"  # session id -> furniture moved in it (config moved_objects_per_session)

# Independent random streams (SeedSequence([seed, stream, ...])): changing one stage's consumption of
# random numbers never changes another stage's output.
_STREAM_LAYOUT, _STREAM_TEXTURE, _STREAM_LIGHTING, _STREAM_TRAJECTORY = 1, 2, 3, 4
_STREAM_SENSOR, _STREAM_DEPTH, _STREAM_ORACLE = 5, 6, 7
# The difficulty options (config DIFFICULTY_FIELDS) draw from streams of their own: switching one on changes
# only what it is about, and with all of them off no stream above is consumed differently.
_STREAM_DIFFICULTY_WORLD, _STREAM_DIFFICULTY_LIGHT, _STREAM_DIFFICULTY_MOVES = 8, 9, 10


def _rng(cfg: SyntheticSceneConfig, stream: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(cfg.seed), stream, *map(int, keys)]))


# ----------------------------------------------------------------------------------------------
# Paths and cache
# ----------------------------------------------------------------------------------------------


def ground_truth_dir(root: str | os.PathLike, scene: str) -> Path:
    """``<root>/ground_truth/<scene>``: exact geometry and generator state, kept apart from the scene."""
    return Path(root) / "ground_truth" / scene


def ground_truth_mesh_path(root: str | os.PathLike, scene: str) -> Path:
    """The exact triangle mesh of a generated scene (world frame = pose frame, metres)."""
    return ground_truth_dir(root, scene) / "mesh.ply"


def scene_config_hash(cfg: SyntheticSceneConfig) -> str:
    """Cache key: hash of the config and :data:`GENERATOR_VERSION`."""
    return config_hash({"config": cfg.identity(), "generator_version": GENERATOR_VERSION})


def _colmap_dir(root: Path, name: str) -> Path:
    return root / "indoor6-colmap" / f"{name}-tr"


def is_generated(cfg: SyntheticSceneConfig, root: str | os.PathLike, name: str) -> bool:
    """True if ``<root>/<name>`` holds a complete scene generated with this config (same hash)."""
    root = Path(root)
    marker = root / name / CONFIG_FILE
    if not marker.is_file():
        return False
    try:
        stored = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    model = _colmap_dir(root, name) / "sparse" / "0"
    return (stored.get("hash") == scene_config_hash(cfg) and ground_truth_mesh_path(root, name).is_file()
            and all((model / f"{stem}.bin").is_file() for stem in ("cameras", "images", "points3D")))


def load_lighting(root: str | os.PathLike, scene: str) -> list[SessionLighting]:
    """The per-session lighting of a generated scene (ground truth; for tests and reports)."""
    data = json.loads((ground_truth_dir(root, scene) / "lighting.json").read_text())
    return [SessionLighting.from_dict(d) for d in data]


def load_generation_report(root: str | os.PathLike, scene: str) -> dict:
    """Timings (seconds) and statistics written by the generation of ``scene``."""
    return json.loads((ground_truth_dir(root, scene) / REPORT_FILE).read_text())


# ----------------------------------------------------------------------------------------------
# Sessions
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Frame:
    image_name: str  # image-XXXXXX.color.jpg
    colmap_name: str  # <session>-frameNNNNNN.jpg
    split: str
    session_id: int
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class Session:
    session_id: int
    split: str
    num_frames: int


def plan_sessions(cfg: SyntheticSceneConfig) -> list[Session]:
    """Session ids 1.. in capture order: train, then val, then test sessions."""
    kinds = ([("train", cfg.images_per_train_session)] * cfg.num_train_sessions
             + [("val", cfg.images_per_eval_session)] * cfg.num_val_sessions
             + [("test", cfg.images_per_eval_session)] * cfg.num_test_sessions)
    return [Session(k + 1, split, n) for k, (split, n) in enumerate(kinds)]


def session_lightings(world: World, cfg: SyntheticSceneConfig, sessions: list[Session]) -> list[SessionLighting]:
    """Lighting of every session; training sessions first, since test lighting is drawn away from theirs (each
    session has random streams of its own, so the order changes nothing else)."""
    out: dict[int, SessionLighting] = {}
    for s in sorted(sessions, key=lambda s: s.split != "train"):
        training = [out[t.session_id] for t in sessions if t.split == "train" and t.session_id in out]
        out[s.session_id] = sample_session_lighting(world, cfg, _rng(cfg, _STREAM_LIGHTING, s.session_id),
                                                    s.session_id, s.split, training,
                                                    _rng(cfg, _STREAM_DIFFICULTY_LIGHT, s.session_id))
    return [out[s.session_id] for s in sessions]


VAL_WALK_CANDIDATES = 8  # walks planned for each val session with val_views=far (planning is cheap: ~0.1 s each)


def farthest_walk(world: World, caster: Raycaster, cfg: SyntheticSceneConfig, session: Session, coverage: Coverage,
                  train: list[Trajectory], candidates: int = VAL_WALK_CANDIDATES) -> Trajectory:
    """Of ``candidates`` walks planned for a query session (the first from the session's own stream, the walk it
    gets with val_views=any), the one whose cameras are farthest from the training cameras looking their way: the
    largest median of sldstar.evaluation.view_coverage's nearest_view_m."""
    R_train, t_train = np.concatenate([tr.R for tr in train]), np.concatenate([tr.t for tr in train])
    best, best_score = None, -np.inf
    for k in range(candidates):
        keys = (session.session_id,) if k == 0 else (session.session_id, k)
        walk = plan_trajectory(world, caster, cfg, session.num_frames, _rng(cfg, _STREAM_TRAJECTORY, *keys),
                               coverage)
        score = float(np.median(view_coverage(walk.R, walk.t, R_train, t_train).nearest_view_m))
        if score > best_score:
            best, best_score = walk, score
    return best


def plan_trajectories(world: World, caster: Raycaster, cfg: SyntheticSceneConfig,
                      sessions: list[Session]) -> list[Trajectory]:
    """Trajectories of all sessions: the training sessions, then the validation and test sessions, which keep
    their views on what the training sessions mapped (see trajectory.Coverage); with val_views=far each val
    session walks the farthest of several walks from the training views (:func:`farthest_walk`). Every session
    draws from its own random stream, so the option changes the val sessions only."""
    coverage = Coverage(world)
    out: dict[int, Trajectory] = {}
    for s in sorted(sessions, key=lambda s: s.split != "train"):  # training sessions first
        train = s.split == "train"
        if s.split == "val" and cfg.val_views == "far":
            trained = [out[o.session_id] for o in sessions if o.split == "train"]
            out[s.session_id] = farthest_walk(world, caster, cfg, s, coverage, trained)
        else:
            out[s.session_id] = plan_trajectory(world, caster, cfg, s.num_frames,
                                                _rng(cfg, _STREAM_TRAJECTORY, s.session_id),
                                                None if train else coverage)
        if train:
            coverage.add_views(caster, out[s.session_id].R, out[s.session_id].t, cfg)
    return [out[s.session_id] for s in sessions]


def intrinsics_matrix_of(cfg: SyntheticSceneConfig) -> np.ndarray:
    """K with fx = fy = f and the principal point at the image centre (COLMAP's default)."""
    f = cfg.focal_px
    return np.array([[f, 0.0, cfg.width / 2.0], [0.0, f, cfg.height / 2.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        yield
        self.seconds[stage] = round(time.perf_counter() - start, 3)
        log.info("synthetic scene: %s took %.1f s", stage, self.seconds[stage])


def _progress(iterable, progress: bool, **kw):
    return tqdm(iterable, disable=not progress, **kw)


def _build_textures(world: World, cfg: SyntheticSceneConfig, progress: bool) -> TextureAtlas:
    textures = []
    for i, s in enumerate(_progress(world.surfaces, progress, desc="textures", unit="surface")):
        textures.append(textures[s.texture_of] if s.texture_of >= 0 else  # a repeated piece of furniture
                        make_texture(s.material, s.size_uv, cfg.texels_per_metre, cfg.texture_detail, s.params,
                                     _rng(cfg, _STREAM_TEXTURE, i)))
    return TextureAtlas(textures, np.array([s.size_uv for s in world.surfaces]))


def session_renderers(world: World, atlas: TextureAtlas, caster: Raycaster, cfg: SyntheticSceneConfig,
                      sessions: list[Session], trajectories: list[Trajectory]) -> tuple[dict[int, Renderer], dict]:
    """The renderer of every session, and the furniture moved in each (config moved_objects_per_session): the
    first session sees the world as built (the ground-truth mesh), every later one its own moved copy."""
    base = Renderer(world, atlas, caster, cfg.supersample, cfg.sensor_noise, cfg.vignetting, camera=cfg)
    renderers, moved = {}, {}
    for k, (s, traj) in enumerate(zip(sessions, trajectories, strict=True)):
        if k == 0 or cfg.moved_objects_per_session == 0:
            renderers[s.session_id] = base
            continue
        centres = -np.einsum("nji,nj->ni", traj.R, traj.t)
        moved_w, names = moved_world(world, cfg.moved_objects_per_session,
                                     _rng(cfg, _STREAM_DIFFICULTY_MOVES, s.session_id), centres)
        moved[s.session_id] = names
        renderers[s.session_id] = Renderer(moved_w, atlas, Raycaster(moved_w.vertices, moved_w.triangles),
                                           cfg.supersample, cfg.sensor_noise, cfg.vignetting, camera=cfg)
    return renderers, moved


def _encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV failed to encode a JPEG image")
    return buf.tobytes()


def _oracle_sfm(world: World, caster: Raycaster, cfg: SyntheticSceneConfig, names, K, R, t):
    """ORACLE SfM, FOR UNIT TESTS ONLY: points sampled on the true mesh, observed where truly visible."""
    rng = _rng(cfg, _STREAM_ORACLE)
    pts, normals, _ = world.sample_surface_points(cfg.oracle_num_points, rng)
    vis = np.stack([visible_points(caster, pts, normals, K, R[i], t[i], cfg.width, cfg.height)
                    for i in range(len(names))], axis=1)
    keep = vis.sum(axis=1) >= cfg.sfm_min_track_length
    I = len(names)
    return oracle_model(pts[keep], vis[keep], names, np.broadcast_to(K, (I, 3, 3)), R, t, np.full(I, cfg.width),
                        np.full(I, cfg.height), cfg.oracle_noise_px, rng)


def _run_sfm(world: World, caster: Raycaster, cfg: SyntheticSceneConfig, tmp_root: Path, name: str,
             train: list[tuple[str, str]], K: np.ndarray, R: np.ndarray, t: np.ndarray, progress: bool):
    """Sparse model of the train images into ``<tmp_root>/indoor6-colmap/<name>-tr/sparse/0``."""
    out_dir = _colmap_dir(tmp_root, name) / "sparse" / "0"
    colmap_names = [c for _, c in train]
    if cfg.sfm == "oracle":
        warnings.warn("synthetic scene with ORACLE SfM (sfm='oracle'): points are sampled on the true mesh; "
                      "use it for unit tests only", stacklevel=3)
        model = _oracle_sfm(world, caster, cfg, colmap_names, K, R, t)
        write_model(model, out_dir)
        return model
    work = tmp_root / "sfm_work"
    image_dir = work / "images"
    image_dir.mkdir(parents=True)
    for image_name, colmap_name in train:  # COLMAP sees the images under their session-prefixed names
        os.symlink((tmp_root / name / "images" / image_name).resolve(), image_dir / colmap_name)
    return reconstruct_with_known_poses(
        image_dir, colmap_names, K, R, t, cfg.width, cfg.height, work, out_dir,
        max_num_features=cfg.sfm_max_num_features, num_neighbors=cfg.sfm_num_neighbors,
        min_track_length=cfg.sfm_min_track_length, progress=progress)


def _generate_into(cfg: SyntheticSceneConfig, tmp_root: Path, name: str, progress: bool, workers: int = 2) -> dict:
    """Write the whole scene under ``tmp_root`` (same layout as under the final root); returns the report."""
    timer = _Timer()
    scene_dir = tmp_root / name
    images_dir = scene_dir / "images"
    depth_dir = scene_dir / "depth"
    gt_dir = ground_truth_dir(tmp_root, name)
    for d in (images_dir, depth_dir, gt_dir):
        d.mkdir(parents=True)

    with timer("world"):
        world = build_world(cfg, _rng(cfg, _STREAM_LAYOUT), _rng(cfg, _STREAM_DIFFICULTY_WORLD))
        caster = Raycaster(world.vertices, world.triangles)
    with timer("textures"):
        atlas = _build_textures(world, cfg, progress)
    sessions = plan_sessions(cfg)
    with timer("trajectories"):
        lightings = session_lightings(world, cfg, sessions)
        trajectories = plan_trajectories(world, caster, cfg, sessions)
        renderers, moved = session_renderers(world, atlas, caster, cfg, sessions, trajectories)

    K = intrinsics_matrix_of(cfg)
    frames: list[_Frame] = []
    for s, traj in zip(sessions, trajectories, strict=True):
        for j in range(len(traj)):
            frames.append(_Frame(f"image-{len(frames):06d}.color.jpg", f"{s.session_id}-frame{j:06d}.jpg", s.split,
                                 s.session_id, traj.R[j], traj.t[j]))
    lighting_of = {lt.session_id: lt for lt in lightings}

    def render_frame(k: int) -> tuple[float, float]:
        """Render, write and simulate the depth of frame k; returns the depth affine map (a, b)."""
        f = frames[k]
        rgb, depth = renderers[f.session_id].render(K, f.R, f.t, cfg.width, cfg.height, lighting_of[f.session_id],
                                                    _rng(cfg, _STREAM_SENSOR, k))
        if not np.all(np.isfinite(depth)):
            raise WorldGenerationError(f"{f.image_name}: {int(np.sum(~np.isfinite(depth)))} rays left the world "
                                       "(the room shell is not closed)")
        stem = images_dir / f.image_name[: -len("color.jpg")]
        atomic_write_bytes(images_dir / f.image_name, _encode_jpeg(rgb, cfg.jpeg_quality))
        write_pose(f"{stem}pose.txt", f.R, f.t)
        write_intrinsics(f"{stem}intrinsics.txt",
                         Intrinsics(cfg.width, cfg.height, K[0, 0], K[0, 2], K[1, 2], 0.0, f.colmap_name))
        mono, a, b = simulate_monocular_depth(depth, cfg, _rng(cfg, _STREAM_DEPTH, k))
        write_depth(depth_dir / mono_depth_name(f.image_name), mono)
        return a, b

    with timer("render"):
        # Frames are independent (each has its own random streams), so threads give identical files; they
        # pay off because open3d and large NumPy operations release the GIL.
        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            affine = list(_progress(pool.map(render_frame, range(len(frames))), progress, total=len(frames),
                                    desc="rendering", unit="image"))
    depth_affine = {f.image_name: {"a": a, "b": b} for f, (a, b) in zip(frames, affine, strict=True)}

    # The zero-padded running number makes capture order the sorted order: list position = global index.
    split = {s: [f.image_name for f in frames if f.split == s] for s in ("train", "val", "test")}
    split.update({f"{s}_idx": [i for i, f in enumerate(frames) if f.split == s] for s in ("train", "val", "test")})
    write_split(scene_dir / "train_test_val.pkl", split)
    for s in ("train", "val", "test"):
        atomic_write_text(scene_dir / f"{name}_{s}.txt", "".join(f"{n}\n" for n in split[s]))

    train = [f for f in frames if f.split == "train"]
    with timer("sfm"):
        model = _run_sfm(world, caster, cfg, tmp_root, name, [(f.image_name, f.colmap_name) for f in train], K,
                         np.stack([f.R for f in train]), np.stack([f.t for f in train]), progress)
    shutil.rmtree(tmp_root / "sfm_work", ignore_errors=True)

    mesh = world.legacy_mesh(atlas.mean_colours())
    write_mesh(mesh, ground_truth_mesh_path(tmp_root, name))
    with timer("statistics"):
        test = [f for f in frames if f.split == "test"]
        stats = scene_statistics(model, mesh, K, np.stack([f.R for f in test]), np.stack([f.t for f in test]),
                                 cfg.width, cfg.height)
    atomic_write_text(gt_dir / "lighting.json", json.dumps([lt.to_dict() for lt in lightings], indent=1))
    atomic_write_text(gt_dir / "depth_affine.json", json.dumps(depth_affine, indent=1))
    surfaces = [{"id": i, "name": s.name, "material": s.material, "role": s.role, "size_uv_m": list(s.size_uv)}
                for i, s in enumerate(world.surfaces)]
    atomic_write_text(gt_dir / "surfaces.json", json.dumps(surfaces, indent=1))
    if moved:
        atomic_write_text(gt_dir / MOVED_FILE, json.dumps({str(k): v for k, v in moved.items()}, indent=1))
    return {"seconds": timer.seconds, "statistics": stats, "num_images": len(frames),
            "num_surfaces": len(world.surfaces), "num_triangles": int(len(world.triangles)),
            "texels": int(len(atlas.texels)), "sfm": cfg.sfm}


def _install(tmp_root: Path, root: Path, name: str) -> None:
    """Move the generated folders into place: marker invalidated first, scene folder (with marker) last."""
    (root / name / CONFIG_FILE).unlink(missing_ok=True)  # an old scene stops looking complete right away
    moves = [(ground_truth_dir(tmp_root, name), ground_truth_dir(root, name)),
             (_colmap_dir(tmp_root, name), _colmap_dir(root, name)),
             (tmp_root / name, root / name)]
    for src, dst in moves:
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            trash = tmp_root / f".old-{dst.name}"
            os.replace(dst, trash)
            os.replace(src, dst)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(src, dst)


def _refuse_foreign_scene(root: Path, name: str) -> None:
    """Regeneration replaces ``<root>/<name>`` as a whole: refuse if it is not a scene this module made.

    Ours are recognised by the marker in the scene folder or, if an earlier replacement was interrupted
    after the marker had been removed, by the config copy in the ground-truth folder.
    """
    scene_dir = root / name
    if not scene_dir.exists() or not any(scene_dir.iterdir()):
        return
    if (scene_dir / CONFIG_FILE).is_file() or (ground_truth_dir(root, name) / CONFIG_FILE).is_file():
        return
    raise FileExistsError(f"{scene_dir} exists and is not a generated synthetic scene (no {CONFIG_FILE}); "
                          "refusing to replace it: choose another name or root")


def generate_scene(cfg: SyntheticSceneConfig, root: str | os.PathLike, name: str, force: bool = False,
                   progress: bool = True, workers: int = 2) -> Indoor6Scene:
    """Generate (or reuse) the synthetic scene ``<root>/<name>`` for ``cfg``; returns it as an Indoor6Scene.

    When ``<root>/<name>/synthetic_config.json`` exists with this config's hash (and the SfM model and
    ground-truth mesh exist), nothing is done unless ``force``. Otherwise the scene is generated into a
    temporary sibling folder and replaces the old one at the end. Timings and statistics (SfM points, mean
    track length, GT-visible points per test image) go to ``ground_truth/<name>/generation_report.json``.
    ``workers`` threads render (the files are identical for any number of workers).
    """
    if not isinstance(cfg, SyntheticSceneConfig):
        raise TypeError(f"cfg must be a SyntheticSceneConfig, got {type(cfg).__name__}")
    cfg.validate()
    root = Path(root)
    if not force and is_generated(cfg, root, name):
        log.info("synthetic scene %s: up to date (hash %s)", root / name, scene_config_hash(cfg))
        return Indoor6Scene(root, name)
    _refuse_foreign_scene(root, name)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{name}.generating-", dir=root))
    try:
        report = _generate_into(cfg, tmp_root, name, progress, workers=workers)
        report["seconds"]["total"] = round(time.perf_counter() - start, 3)
        marker = {"hash": scene_config_hash(cfg), "generator_version": GENERATOR_VERSION, "config": cfg.to_dict()}
        text = json.dumps(marker, indent=1, sort_keys=True)
        gt_dir = ground_truth_dir(tmp_root, name)
        atomic_write_text(gt_dir / CONFIG_FILE, text)
        atomic_write_text(gt_dir / REPORT_FILE, json.dumps(report, indent=1))
        atomic_write_text(tmp_root / name / CONFIG_FILE, text)  # LAST: the scene is complete
        _install(tmp_root, root, name)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    log.info("synthetic scene %s generated in %.1f s", root / name, time.perf_counter() - start)
    return Indoor6Scene(root, name)
