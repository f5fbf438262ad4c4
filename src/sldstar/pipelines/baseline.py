"""Structure-based localization with SIFT, hloc-style (``python src/baseline.py``; see docs/baseline.md).

The reference point of the paper's main comparison (hloc, Indoor-6 Table 4), built from COLMAP's pieces
(every pycolmap call is in :mod:`sldstar.scene.colmap`):

1. features   COLMAP SIFT of the train images -> ``features-<h>.db`` (a COLMAP database)
2. map        pose-guided pairs, matching, epipolar verification with the known train poses, triangulation
              with those poses held fixed -> ``map-<h>.npz``: every train keypoint, its descriptor and its 3D
              point (or -1)
3. retrieval  a bag of SIFT words: a vocabulary of ``retrieval.vocabulary_size`` words by k-means (OpenCV) on
              a sample of the train descriptors, tf-idf vectors of the train images -> ``retrieval-<h>.npz``
4. localize   per query image: SIFT (timed), the ``top_k`` train images of highest tf-idf cosine similarity,
              mutual nearest neighbours with Lowe's ratio test against each of them, the matched train
              keypoints' 3D points, COLMAP's LO-RANSAC P3P + refinement -> cam_from_world

Stages 1-3 are cached under ``<paths.models_dir>/<scene>/sift_baseline/`` and keyed by their settings and the
train images (see :mod:`sldstar.pipelines.artifacts`): a second run does only stage 4, an interrupted run
resumes at the first stage not done. Stage 4 writes ``metrics.json`` and ``poses.txt`` into the Hydra run
folder with the keys and columns of :mod:`sldstar.pipelines.localize`, plus ``map_size_mb`` and the median
time per query of each step (``time_extraction_s``, ``time_retrieval_s``, ``time_matching_s``,
``time_pnp_s``; ``time_per_image_s`` is the median of their per-image sums).
"""

from __future__ import annotations

import logging
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from omegaconf import DictConfig

from sldstar.evaluation.metrics import localization_metrics, pose_errors
from sldstar.evaluation.view_coverage import write_view_coverage
from sldstar.io_utils import atomic_path, config_hash
from sldstar.pipelines.artifacts import DIGESTS_FILE, FileDigests, plain_config, run_stage
from sldstar.pipelines.localize import metrics_table, write_evaluation
from sldstar.pipelines.prepare import ensure_scene
from sldstar.pipelines.tracking import hydra_run_dir, make_logger
from sldstar.scene.colmap import (
    FeatureMap,
    SiftExtractor,
    estimate_absolute_pose,
    extract_sift_database,
    triangulate_feature_map,
)
from sldstar.scene.indoor6 import Indoor6Scene

log = logging.getLogger(__name__)

METHOD = "sift_baseline"


# ----------------------------------------------------------------------------------------------
# Stages
# ----------------------------------------------------------------------------------------------


def baseline_dir(models_dir, scene: Indoor6Scene) -> Path:
    return Path(models_dir) / scene.name / METHOD


def _train_identity(scene: Indoor6Scene, digests: FileDigests) -> dict:
    """What the map depends on in the scene: its folder and the contents of the train images and poses (a
    regenerated scene with the same train images keeps its map)."""
    ids = scene.split_indices("train")
    files = [scene.image_path(scene.image_names[i]) for i in ids]
    files += [p.with_name(p.name.replace(".color.jpg", ".pose.txt")) for p in files]
    fingerprint = digests.fingerprint(files)
    digests.save()
    return {"scene": str(scene.scene_dir), "train_files": config_hash({"files": fingerprint})}


def save_feature_map(fmap: FeatureMap, path: Path) -> None:
    with atomic_path(path) as tmp:
        np.savez(tmp, image_names=np.array(fmap.image_names), offsets=fmap.offsets, keypoints=fmap.keypoints,
                 descriptors=fmap.descriptors, point_index=fmap.point_index, xyz=fmap.xyz)


def load_feature_map(path: Path) -> FeatureMap:
    with np.load(path) as z:
        return FeatureMap([str(n) for n in z["image_names"]], z["offsets"], z["keypoints"], z["descriptors"],
                          z["point_index"], z["xyz"])


def build_stages(scene: Indoor6Scene, cfg, models_dir, progress: bool = True) -> tuple[dict[str, Path], dict]:
    """Run (or skip) the features, map and retrieval stages; returns their files and keys."""
    cfg = plain_config(cfg)
    out = baseline_dir(models_dir, scene)
    ids = scene.split_indices("train")
    names = [scene.image_names[i] for i in ids]
    frames = [scene.frames[i] for i in ids]
    K = np.stack([f.K for f in frames])
    R, t = scene.poses(ids)
    threads = int(cfg["num_threads"])
    digests = FileDigests(scene.scene_dir / DIGESTS_FILE)

    key_features = {"stage": "features", **_train_identity(scene, digests), "features": cfg["features"]}
    features_db = out / f"features-{config_hash(key_features)}.db"
    run_stage("baseline.features", [features_db], key_features, lambda: extract_sift_database(
        scene.images_dir, names, K, np.array([f.width for f in frames]), np.array([f.height for f in frames]),
        features_db, num_threads=threads, **cfg["features"]))

    key_map = {**key_features, "stage": "map", "map": cfg["map"]}
    map_path = out / f"map-{config_hash(key_map)}.npz"

    def make_map() -> None:
        work = out / f"map-{config_hash(key_map)}.work"
        fmap = triangulate_feature_map(features_db, scene.images_dir, names, R, t, work, num_threads=threads,
                                       progress=progress, **cfg["map"])
        save_feature_map(fmap, map_path)

    run_stage("baseline.map", [map_path], key_map, make_map)

    key_retrieval = {**key_map, "stage": "retrieval", "retrieval": _index_settings(cfg["retrieval"])}
    retrieval_path = out / f"retrieval-{config_hash(key_retrieval)}.npz"

    def make_index() -> None:
        fmap = load_feature_map(map_path)
        index = BagOfWords.fit(fmap, **_index_settings(cfg["retrieval"]))
        index.save(retrieval_path)

    run_stage("baseline.retrieval", [retrieval_path], key_retrieval, make_index)
    return {"features": features_db, "map": map_path, "retrieval": retrieval_path}, key_retrieval


def _index_settings(retrieval_cfg: dict) -> dict:
    """The retrieval settings the index depends on (``top_k`` is a query-time choice)."""
    return {k: retrieval_cfg[k] for k in ("vocabulary_size", "sample_descriptors", "kmeans_iterations", "seed")}


# ----------------------------------------------------------------------------------------------
# Retrieval: a bag of SIFT words
# ----------------------------------------------------------------------------------------------


def _unit_rows(descriptors: np.ndarray) -> np.ndarray:
    """uint8 SIFT (N, 128) -> float32 unit rows (dot product = cosine similarity)."""
    x = descriptors.astype(np.float32)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-6)
    return x


class BagOfWords:
    """tf-idf bag of visual words (Sivic & Zisserman 2003) over SIFT, cosine similarity between images.

    ``words`` (W, 128) unit centroids, ``idf`` (W,), ``vectors`` (I, W) unit tf-idf vectors of the map images.
    """

    def __init__(self, words: np.ndarray, idf: np.ndarray, vectors: np.ndarray):
        self.words, self.idf, self.vectors = words.astype(np.float32), idf.astype(np.float32), vectors

    @classmethod
    def fit(cls, fmap: FeatureMap, vocabulary_size: int, sample_descriptors: int, kmeans_iterations: int,
            seed: int) -> BagOfWords:
        rng = np.random.default_rng(seed)
        n = len(fmap.descriptors)
        if n < vocabulary_size:
            raise ValueError(f"baseline.retrieval.vocabulary_size={vocabulary_size} exceeds the {n} map descriptors")
        sample = _unit_rows(fmap.descriptors[rng.choice(n, size=min(n, sample_descriptors), replace=False)])
        cv2.setRNGSeed(int(seed))  # k-means++ seeding draws from OpenCV's generator
        criteria = (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, int(kmeans_iterations), 1e-4)
        _, _, centres = cv2.kmeans(sample, int(vocabulary_size), None, criteria, 1, cv2.KMEANS_PP_CENTERS)
        words = _unit_rows(centres)
        counts = np.stack([np.bincount(cls._assign(words, fmap.descriptors[fmap.rows(i)]), minlength=len(words))
                           for i in range(len(fmap.image_names))])
        idf = np.log(len(counts) / np.maximum((counts > 0).sum(axis=0), 1)).astype(np.float32)
        index = cls(words, idf, np.zeros((0, len(words)), np.float32))
        index.vectors = np.stack([index._tfidf(c) for c in counts])
        return index

    @staticmethod
    def _assign(words: np.ndarray, descriptors: np.ndarray) -> np.ndarray:
        """Nearest word of each descriptor (max cosine similarity = min L2 distance between unit vectors)."""
        return np.argmax(_unit_rows(descriptors) @ words.T, axis=1) if len(descriptors) else np.zeros(0, int)

    def _tfidf(self, counts: np.ndarray) -> np.ndarray:
        v = counts.astype(np.float32) / max(counts.sum(), 1) * self.idf
        return v / max(float(np.linalg.norm(v)), 1e-12)

    def query(self, descriptors: np.ndarray, top_k: int) -> np.ndarray:
        """Indices of the ``top_k`` map images most similar to a query's descriptors, best first."""
        counts = np.bincount(self._assign(self.words, descriptors), minlength=len(self.words))
        scores = self.vectors @ self._tfidf(counts)
        k = min(int(top_k), len(scores))
        best = np.argpartition(-scores, k - 1)[:k]
        return best[np.argsort(-scores[best], kind="stable")]

    def save(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            np.savez(tmp, words=self.words, idf=self.idf, vectors=self.vectors)

    @classmethod
    def load(cls, path: Path) -> BagOfWords:
        with np.load(path) as z:
            return cls(z["words"], z["idf"], z["vectors"])


# ----------------------------------------------------------------------------------------------
# Matching and localization
# ----------------------------------------------------------------------------------------------


def mutual_ratio_matches(query: np.ndarray, train: np.ndarray, ratio: float, mutual: bool = True) -> np.ndarray:
    """Matches (M, 2) [query row, train row] between unit descriptors (Nq, D), (Nt, D): the train nearest
    neighbour of a query descriptor, kept if its distance is below ``ratio`` times the second nearest's (Lowe)
    and, with ``mutual``, if the query descriptor is also the train descriptor's nearest neighbour.

    The same rule as hloc's ``nearest_neighbor`` matcher (distances sqrt(2 - 2 cos) of unit vectors). By hand
    rather than COLMAP's CPU matcher (``pycolmap.FeatureMatcher``), which costs 0.4 s per pair of 1.7k SIFT
    here against 0.02 s for one BLAS product.
    """
    if len(query) == 0 or len(train) < 2:
        return np.zeros((0, 2), np.int64)
    sim = query @ train.T
    top2 = np.argpartition(-sim, 1, axis=1)[:, :2]
    s2 = np.take_along_axis(sim, top2, axis=1)
    order = np.argsort(-s2, axis=1)
    nn = np.take_along_axis(top2, order[:, :1], axis=1)[:, 0]
    s_sorted = np.take_along_axis(s2, order, axis=1)
    d = np.sqrt(np.clip(2.0 - 2.0 * s_sorted, 0.0, None))
    keep = d[:, 0] < ratio * d[:, 1]
    if mutual:
        keep &= np.argmax(sim, axis=0)[nn] == np.arange(len(query))
    rows = np.flatnonzero(keep)
    return np.stack([rows, nn[rows]], axis=1).astype(np.int64)


class SiftLocalizer:
    """Query-time half of the baseline: the map, the retrieval index and the settings."""

    def __init__(self, fmap: FeatureMap, index: BagOfWords, cfg: dict):
        self.fmap, self.index, self.cfg = fmap, index, cfg
        self.extract = SiftExtractor(num_threads=int(cfg["num_threads"]), **cfg["features"])

    def localize(self, image_path: Path, K: np.ndarray, width: int, height: int) -> dict:
        """Pose and per-step seconds of one query image: keys success, R, t, num_matches, num_inliers,
        retrieved (train image indices), time_extraction / time_retrieval / time_matching / time_pnp."""
        m, r, p = self.cfg["matching"], self.cfg["retrieval"], self.cfg["pnp"]
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        kp, desc = self.extract(image_path)
        t1 = time.perf_counter()
        retrieved = self.index.query(desc, r["top_k"])
        t2 = time.perf_counter()
        q = _unit_rows(desc)
        pairs = []
        for i in retrieved:
            rows = self.fmap.rows(int(i))
            matches = mutual_ratio_matches(q, _unit_rows(self.fmap.descriptors[rows]), m["ratio"], m["mutual"])
            points = self.fmap.point_index[rows][matches[:, 1]]
            triangulated = points >= 0
            pairs.append(np.stack([matches[triangulated, 0], points[triangulated]], axis=1))
        # one correspondence per (query keypoint, 3D point): the same point seen in several retrieved images
        corr = np.unique(np.concatenate(pairs), axis=0) if pairs else np.zeros((0, 2), np.int64)
        t3 = time.perf_counter()
        pose = estimate_absolute_pose(kp[corr[:, 0]], self.fmap.xyz[corr[:, 1]], K, width, height,
                                      max_error_px=p["max_error_px"], random_seed=int(p["seed"]))
        t4 = time.perf_counter()
        ok = pose is not None and int(pose[2].sum()) >= int(p["min_num_inliers"])
        return {"success": ok, "R": pose[0] if ok else np.full((3, 3), np.nan),
                "t": pose[1] if ok else np.full(3, np.nan), "num_matches": len(corr),
                "num_inliers": int(pose[2].sum()) if pose is not None else 0, "retrieved": retrieved,
                "time_extraction": t1 - t0, "time_retrieval": t2 - t1, "time_matching": t3 - t2,
                "time_pnp": t4 - t3, "cpu_time": time.process_time() - cpu0}


def evaluate_baseline(scene: Indoor6Scene, cfg, models_dir, out_dir, split: str = "test",
                      max_images: int | None = None, progress: bool = True) -> dict:
    """Build (or reuse) the map and localize every image of ``split``; writes metrics.json, poses.txt and
    view_coverage.txt."""
    from tqdm import tqdm

    cfg = plain_config(cfg)
    files, _ = build_stages(scene, cfg, models_dir, progress)
    localizer = SiftLocalizer(load_feature_map(files["map"]), BagOfWords.load(files["retrieval"]), cfg)
    ids = scene.split_indices(split)
    if max_images:
        ids = ids[:max_images]
    n = len(ids)
    R_est, t_est = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    success = np.zeros(n, bool)
    num_matches, num_inliers = np.zeros(n, int), np.zeros(n, int)
    steps = ("extraction", "retrieval", "matching", "pnp")
    times = {s: np.zeros(n) for s in steps}
    cpu_times = np.zeros(n)
    for row, j in enumerate(tqdm(ids, desc=f"baseline: {split}", disable=not progress)):
        frame = scene.frames[j]
        res = localizer.localize(scene.image_path(frame.name), frame.K, frame.width, frame.height)
        success[row], R_est[row], t_est[row] = res["success"], res["R"], res["t"]
        num_matches[row], num_inliers[row] = res["num_matches"], res["num_inliers"]
        for s in steps:
            times[s][row] = res[f"time_{s}"]
        cpu_times[row] = res["cpu_time"]
    R_gt, t_gt = scene.poses(ids)
    rot_err, trans_err = pose_errors(R_est, t_est, R_gt, t_gt, success)
    metrics = localization_metrics(rot_err, trans_err)
    fmap = localizer.fmap
    metrics.update({
        "method": METHOD, "split": split, "scene": scene.name,
        **{f"time_{s}_s": float(np.median(times[s])) for s in steps},
        "time_per_image_s": float(np.median(sum(times.values()))),
        # CPU seconds of this process per query (all its threads): on a shared machine the fairer cost
        "cpu_time_per_image_s": float(np.median(cpu_times)),
        "timed_images": n,
        # what the localizer loads: keypoints, descriptors and point ids of the train images, the 3D points
        # (map-*.npz) and the vocabulary with the train images' tf-idf vectors (retrieval-*.npz)
        "map_size_mb": (files["map"].stat().st_size + files["retrieval"].stat().st_size) / 2**20,
        "num_map_images": len(fmap.image_names), "num_map_points": int(len(fmap.xyz)),
        "num_map_keypoints": int(len(fmap.keypoints)),
        "median_matches_per_image": float(np.median(num_matches)),
        "median_inliers_per_image": float(np.median(num_inliers)),
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "peak_memory_kind": "process_max_rss",
        "baseline": {k: cfg[k] for k in ("features", "map", "retrieval", "matching", "pnp")},
        "map_files": {k: str(v) for k, v in files.items()},
    })
    write_evaluation(out_dir, metrics, [scene.image_names[j] for j in ids], success, rot_err, trans_err,
                     num_matches, num_inliers, R_est, t_est)
    write_view_coverage(out_dir, scene, ids, rot_err, trans_err)
    print(metrics_table(f"{scene.name} ({METHOD})", metrics))
    return metrics


def run(cfg: DictConfig) -> float:
    scene = ensure_scene(cfg.scene)
    run_dir = Path(hydra_run_dir())
    logger = make_logger(cfg, run_dir, group=f"{scene.name}-{METHOD}", name=f"{scene.name}-{METHOD}",
                         job_type="baseline")
    metrics = evaluate_baseline(scene, cfg.baseline, cfg.paths.models_dir, run_dir, split=cfg.split,
                                max_images=cfg.max_images)
    if logger:
        logger.log_metrics({f"{cfg.split}/{k}": v for k, v in metrics.items()
                            if isinstance(v, int | float) and not isinstance(v, bool)})
        logger.finalize("success")
    return metrics["recall_5cm_5deg"]
