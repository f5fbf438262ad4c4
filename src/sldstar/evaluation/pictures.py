"""Pictures of a prepared scene: the paper's Fig. 4 (top view of mesh, SfM points and selected landmarks) and
Fig. 3 (patches of one landmark across training images, one row per visibility label source)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from PIL import Image

from sldstar.geometry import project
from sldstar.io_utils import atomic_path
from sldstar.scene.colmap import read_model
from sldstar.scene.indoor6 import read_image
from sldstar.visibility.tsdf import read_mesh

log = logging.getLogger(__name__)


def _pyplot():
    # here, not at the top: the non-interactive backend must be chosen before pyplot is imported, and a module
    # that imports this one must not have its backend switched
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def top_view(out_path: Path, landmarks_N3: np.ndarray, sfm_xyz_P3: np.ndarray | None = None,
             mesh_vertices_V3: np.ndarray | None = None, camera_centers_M3: np.ndarray | None = None,
             title: str = "", max_points: int = 60000, seed: int = 0) -> Path:
    """Top view (x-y plane, metres): mesh vertices grey, SfM points black, landmarks coloured by selection order."""
    plt = _pyplot()
    rng = np.random.default_rng(seed)

    def sub(a):
        return a if len(a) <= max_points else a[rng.choice(len(a), max_points, replace=False)]

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    if mesh_vertices_V3 is not None and len(mesh_vertices_V3):
        v = sub(mesh_vertices_V3)
        ax.scatter(v[:, 0], v[:, 1], s=0.2, c="0.75", label="dense mesh", rasterized=True)
    if sfm_xyz_P3 is not None and len(sfm_xyz_P3):
        p = sub(sfm_xyz_P3)
        ax.scatter(p[:, 0], p[:, 1], s=0.2, c="k", alpha=0.25, label="SfM points", rasterized=True)
    if camera_centers_M3 is not None:
        ax.plot(camera_centers_M3[:, 0], camera_centers_M3[:, 1], ".", ms=2, c="tab:blue", label="train cameras")
    sc = ax.scatter(landmarks_N3[:, 0], landmarks_N3[:, 1], s=12, c=np.arange(len(landmarks_N3)), cmap="plasma",
                    edgecolors="k", linewidths=0.3, label=f"{len(landmarks_N3)} landmarks")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="selection order")
    # Frame the scene, not the few far-off SfM outliers: landmarks and cameras plus a margin.
    framed = [landmarks_N3[:, :2]] + ([camera_centers_M3[:, :2]] if camera_centers_M3 is not None else [])
    extent = np.concatenate(framed)
    lo, hi = extent.min(0) - 0.5, extent.max(0) + 0.5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "top view")
    ax.legend(loc="upper right", markerscale=4, fontsize=8)
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    return out_path


def landmark_patches(scene, landmark_xyz: np.ndarray, visibility_rows: dict[str, np.ndarray], columns: np.ndarray,
                     out_path: Path, patch: int = 64, per_row: int = 10, seed: int = 0, title: str = "") -> Path:
    """Mosaic: for each label source, patches around one landmark's projection in images labelled visible.

    visibility_rows: source -> (M,) bool row of the landmark's visibility; columns: frames to draw from (train).
    """
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    sources = list(visibility_rows)
    fig, axes = plt.subplots(len(sources), per_row, figsize=(per_row * 1.1, len(sources) * 1.3), dpi=110,
                             squeeze=False)
    for r, source in enumerate(sources):
        visible = columns[visibility_rows[source][columns]]
        chosen = rng.choice(visible, min(per_row, len(visible)), replace=False) if len(visible) else []
        chosen = sorted(chosen, key=lambda j: (scene.frames[j].intrinsics.session, j))
        for c in range(per_row):
            ax = axes[r, c]
            ax.axis("off")
            if c >= len(chosen):
                continue
            frame = scene.frames[chosen[c]]
            uv, _ = project(landmark_xyz[None], frame.R, frame.t, frame.K)
            u, v = uv[0]
            half = patch // 2
            img = Image.fromarray(read_image(scene.image_path(frame.name)))
            crop = img.crop((int(u) - half, int(v) - half, int(u) + half, int(v) + half))
            ax.imshow(np.asarray(crop))
            ax.plot([half], [half], "s", mfc="none", mec="lime", ms=6)
            ax.set_title(f"s{frame.intrinsics.session}", fontsize=6)
        axes[r, 0].text(-0.1, 0.5, f"{source}\n({len(visible)} imgs)", transform=axes[r, 0].transAxes,
                        ha="right", va="center", fontsize=8)
    fig.suptitle(title or "one landmark across training images, per label source", fontsize=9)
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    return out_path


def picture_paths(prepared) -> tuple[Path, Path]:
    """Where the pictures of a prepared scene go: <scene>/reports/top_view-<N><tag>.png, landmark_patches-...png."""
    reports = prepared.scene.scene_dir / "reports"
    stem = f"{prepared.num_landmarks}{prepared.tag}"
    return reports / f"top_view-{stem}.png", reports / f"landmark_patches-{stem}.png"


def draw_pictures(prepared) -> list[Path]:
    """Both pictures for a prepared scene (at :func:`picture_paths`); ``prepare`` runs this as a keyed stage."""
    scene = prepared.scene
    top, mosaic = picture_paths(prepared)
    landmarks = prepared.landmarks
    train = scene.split_indices("train")
    verts = None
    if prepared.mesh_path is not None and Path(prepared.mesh_path).exists():
        verts = np.asarray(read_mesh(prepared.mesh_path).vertices)
    model = read_model(scene.colmap_dir())
    R, t = scene.poses(train)
    centers = -np.einsum("mji,mj->mi", R, t)
    top_view(top, landmarks, model.xyz, verts, centers, title=f"{scene.name}: {len(landmarks)} landmarks")
    rows = {s: prepared.visibility(s) for s in prepared.visibility_paths}
    # The landmark whose label sources disagree most is the most telling one to show.
    counts = np.stack([r[:, train].sum(1) for r in rows.values()])
    lm = int(np.argmax(counts.max(0) - counts.min(0))) if len(rows) > 1 else 0
    landmark_patches(scene, landmarks[lm], {s: r[lm] for s, r in rows.items()}, train, mosaic,
                     title=f"{scene.name}: landmark {lm}")
    log.info("pictures: %s, %s", top, mosaic)
    return [top, mosaic]
