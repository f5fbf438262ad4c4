"""Landmark visibility by ray casting a dense mesh (paper section "Occlusion Reasoning", docs/official_code.md §3).

A landmark p is visible in image I iff
  1. it is in front of the camera, ``z = (R p + t)_z > min_depth_m``, and projects inside the image
     (``margin_px`` from the border);
  2. the first mesh hit along the ray from the camera centre C through p has a depth that agrees with z:
     ``|z_mesh - z| <= max(depth_tolerance_m, depth_tolerance_rel * z)`` (metres);
  3. the mesh normal at that hit makes an angle of at most ``max_normal_angle_deg`` with the direction
     from p to C (the surface faces the camera; back faces and grazing views fail).

Only the landmark rays that pass test 1 are cast (``open3d.t.geometry.RaycastingScene.cast_rays``), in
chunks; no depth image is ever rendered. Each ray is ``C + s (p - C)``, so the landmark sits at s = 1 and
the hit's depth is ``z_mesh = s_hit * z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
from tqdm import tqdm

from sldstar.geometry import camera_center, inside_image, project_many
from sldstar.visibility.depth_alignment import as_cameras
from sldstar.visibility.tsdf import MeshError


@dataclass
class MeshVisibilityConfig:
    """Thresholds of :func:`mesh_visibility` (metres, degrees, pixels)."""

    min_depth_m: float = 0.1  # landmark z in the camera must exceed this
    depth_tolerance_m: float = 0.05  # |z_mesh - z| allowed: max(depth_tolerance_m, depth_tolerance_rel * z)
    depth_tolerance_rel: float = 0.03
    max_normal_angle_deg: float = 80.0  # between the mesh normal at the hit and the landmark->camera direction
    margin_px: float = 0.0  # the projection must lie at least this far inside the image border

    def __post_init__(self):
        if self.min_depth_m < 0 or self.depth_tolerance_m < 0 or self.depth_tolerance_rel < 0:
            raise ValueError("min_depth_m, depth_tolerance_m and depth_tolerance_rel must be >= 0")
        if not 0 < self.max_normal_angle_deg <= 180:
            raise ValueError(f"max_normal_angle_deg must be in (0, 180], got {self.max_normal_angle_deg}")
        if self.margin_px < 0:
            raise ValueError(f"margin_px must be >= 0, got {self.margin_px}")

    def depth_tolerance(self, z: np.ndarray) -> np.ndarray:
        """Allowed |z_mesh - z| in metres at landmark depth z (metres)."""
        return np.maximum(self.depth_tolerance_m, self.depth_tolerance_rel * z)


class MeshRaycaster:
    """A mesh prepared for ray casting: the open3d scene plus triangles and unit vertex normals.

    Build it once to reuse across :func:`mesh_visibility` calls. Accepts a legacy or tensor TriangleMesh;
    vertex normals are computed (on a copy) if the mesh has none.
    """

    def __init__(self, mesh: o3d.geometry.TriangleMesh | o3d.t.geometry.TriangleMesh):
        if isinstance(mesh, o3d.t.geometry.TriangleMesh):
            mesh = mesh.to_legacy()
        if not isinstance(mesh, o3d.geometry.TriangleMesh):
            raise TypeError(f"expected an open3d TriangleMesh, got {type(mesh).__name__}")
        if len(mesh.triangles) == 0:
            raise MeshError("cannot compute visibility against an empty mesh (no triangles)")
        if not mesh.has_vertex_normals():
            mesh = o3d.geometry.TriangleMesh(mesh)
            mesh.compute_vertex_normals()
        self.triangles = np.asarray(mesh.triangles, dtype=np.int64)
        normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
        self.vertex_normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def cast(self, origins_R3: np.ndarray, directions_R3: np.ndarray, nthreads: int = 0):
        """First hits of rays ``o + s d``: returns s_hit (R,) (inf on a miss, in units of |d|) and the unit
        interpolated vertex normal at the hit (R, 3) (NaN on a miss)."""
        rays = np.concatenate([origins_R3, directions_R3], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(o3c.Tensor(rays), nthreads=nthreads)
        s_hit = hit["t_hit"].numpy().astype(np.float64)
        normals = np.full((len(rays), 3), np.nan)
        ok = np.isfinite(s_hit)
        if np.any(ok):
            tri = self.triangles[hit["primitive_ids"].numpy()[ok].astype(np.int64)]  # (H, 3) vertex ids
            bary = hit["primitive_uvs"].numpy()[ok].astype(np.float64)  # open3d: p = (1-u-v) v0 + u v1 + v v2
            w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
            n = np.einsum("hk,hkc->hc", w, self.vertex_normals[tri])
            normals[ok] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return s_hit, normals


def mesh_visibility(mesh, landmarks, K, R, t, width, height, cfg: MeshVisibilityConfig | None = None,
                    chunk: int = 1 << 20, progress: bool = False, nthreads: int = 0) -> np.ndarray:
    """Visibility (N, M) bool of N landmarks (world, metres) in M images by ray casting ``mesh``.

    Args:
        mesh: open3d TriangleMesh (legacy or tensor) or a prepared :class:`MeshRaycaster`.
        landmarks: (N, 3) world points. K, R, t: (M, 3, 3) (or one (3, 3)), (M, 3, 3), (M, 3) cam_from_world.
        width, height: image sizes in pixels, (M,) or scalars.
        cfg: thresholds (module docstring). chunk: rays per ray-casting call (bounds memory; the
            projection is batched over images so that one batch has about ``chunk`` landmark-image pairs).
        nthreads: open3d ray-casting threads (0 = all cores).
    """
    cfg = cfg or MeshVisibilityConfig()
    caster = mesh if isinstance(mesh, MeshRaycaster) else MeshRaycaster(mesh)
    cams = as_cameras(K, R, t, width, height, require_size=True)
    X = np.asarray(landmarks, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise ValueError(f"landmarks must be a finite (N, 3) array, got shape {X.shape}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    n, m = len(X), cams.num_images
    vis = np.zeros((n, m), dtype=bool)
    if n == 0 or m == 0:
        return vis
    centres = np.stack([camera_center(cams.R[j], cams.t[j]) for j in range(m)])
    cos_max = np.cos(np.radians(cfg.max_normal_angle_deg))
    images_per_batch = max(1, chunk // n)
    batches = range(0, m, images_per_batch)
    if progress:
        batches = tqdm(batches, desc="mesh visibility", unit="batch")
    for b0 in batches:
        b1 = min(b0 + images_per_batch, m)
        uv, z = project_many(X, cams.R[b0:b1], cams.t[b0:b1], cams.K[b0:b1])  # (B, N, 2), (B, N)
        margin = cfg.margin_px
        candidate = (z > cfg.min_depth_m) & inside_image(uv - margin, cams.width[b0:b1, None] - 2 * margin,
                                                         cams.height[b0:b1, None] - 2 * margin)
        img, lm = np.nonzero(candidate)
        for r0 in range(0, len(img), chunk):
            ii, ll = img[r0:r0 + chunk], lm[r0:r0 + chunk]
            origin = centres[b0 + ii]
            direction = X[ll] - origin  # landmark at s = 1
            s_hit, normal = caster.cast(origin, direction, nthreads=nthreads)
            zz = z[ii, ll]
            depth_ok = np.abs(s_hit - 1.0) * zz <= cfg.depth_tolerance(zz)  # False on a miss (inf)
            to_camera = -direction / np.linalg.norm(direction, axis=1, keepdims=True)
            with np.errstate(invalid="ignore"):
                facing = np.sum(normal * to_camera, axis=1) >= cos_max  # NaN (miss) -> False
            vis[ll, b0 + ii] = depth_ok & facing
    return vis
