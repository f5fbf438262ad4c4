"""Ray-cast renderer of the synthetic world (open3d ``RaycastingScene``; shading vectorised in NumPy).

A pixel's colour: primary ray through the pixel centre (COLMAP convention: pixel (col, row) is centred at
(col + 0.5, row + 0.5)), first hit, texture albedo at the hit's surface (u, v), Lambertian irradiance from
the session's ambient light plus every point light that a shadow ray reaches, times the session exposure,
vignetting and sensor noise, then an sRGB-like gamma. With ``supersample = 2`` each pixel averages 2x2 rays
at (col + 0.25 / 0.75, row + 0.25 / 0.75) in linear radiance (anti-aliasing); depth is always the exact
z-depth of the pixel-centre ray.

Ray directions are ``R^T K^-1 [x, y, 1]``: their camera-frame z component is 1, so the hit distance that
open3d reports (in units of the direction length) *is* the z-depth in metres.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from sldstar.geometry import camera_center, inside_image, project
from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.lighting import LIGHT_SOFTENING_M2, SessionLighting
from sldstar.scene.synthetic.textures import TextureAtlas
from sldstar.scene.synthetic.world import World

SHADOW_OFFSET_M = 1e-3  # shadow rays start this far off the surface (no self-shadowing)
#: Camera model of the difficulty options (config auto_exposure, sensor_photons): the exposure of the default
#: scene's sessions is about TYPICAL_EXPOSURE (their lighting.json), and a metering camera aims at a mean linear
#: value of METERING_TARGET (EXPOSURE_TARGET x a mid albedo of 0.5), with its gain limited to AUTO_GAIN_RANGE.
TYPICAL_EXPOSURE = 1.1
METERING_TARGET = 0.125
AUTO_GAIN_RANGE = (0.25, 4.0)
_CHUNK = 1 << 19  # rays per open3d call: bounds peak memory


class Raycaster:
    """The world's triangles in an open3d ``RaycastingScene``."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3c.Tensor(np.asarray(vertices, np.float32)),
                                 o3c.Tensor(np.asarray(triangles, np.uint32)))

    @staticmethod
    def _rays(origins: np.ndarray, directions: np.ndarray) -> o3c.Tensor:
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3], rays[:, 3:] = origins, directions
        return o3c.Tensor(rays)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays o + s d: s (N,) float64 in units of |d| (inf on a miss), triangle ids (N,)
        int64 (-1 on a miss)."""
        s_out = np.empty(len(origins))
        prim_out = np.empty(len(origins), np.int64)
        for lo in range(0, len(origins), _CHUNK):
            hit = self.scene.cast_rays(self._rays(origins[lo:lo + _CHUNK], directions[lo:lo + _CHUNK]))
            s = hit["t_hit"].numpy().astype(np.float64)
            prim = hit["primitive_ids"].numpy().astype(np.int64)
            prim[~np.isfinite(s)] = -1
            s_out[lo:lo + _CHUNK], prim_out[lo:lo + _CHUNK] = s, prim
        return s_out, prim_out

    def segment_blocked(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """True where the open segment origin -> end hits a triangle (N,) bool."""
        out = np.empty(len(origins), bool)
        for lo in range(0, len(origins), _CHUNK):
            o = origins[lo:lo + _CHUNK]
            rays = self._rays(o, ends[lo:lo + _CHUNK] - o)  # |d| = segment length: tfar = 1 is the end
            out[lo:lo + _CHUNK] = self.scene.test_occlusions(rays, tnear=0.0, tfar=1.0).numpy()
        return out

    def blocked_towards(self, origins: np.ndarray, point: np.ndarray) -> np.ndarray:
        """True where the open segment from each origin (N, 3) to the one ``point`` (3,) hits a triangle."""
        out = np.empty(len(origins), bool)
        for lo in range(0, len(origins), _CHUNK):
            o = origins[lo:lo + _CHUNK]
            rays = np.empty((len(o), 6), np.float32)
            rays[:, :3] = o
            rays[:, 3:] = np.asarray(point, np.float32) - rays[:, :3]  # |d| = segment length: tfar = 1 is the end
            out[lo:lo + _CHUNK] = self.scene.test_occlusions(o3c.Tensor(rays), tnear=0.0, tfar=1.0).numpy()
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) in metres from points to the nearest triangle."""
        pts = o3c.Tensor(np.asarray(points, np.float32))
        return self.scene.compute_distance(pts).numpy().astype(np.float64)


def pixel_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
               supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and directions (H*s, W*s, 3) through the (sub-)pixel centres; direction z_cam = 1.

    Sub-pixel (i, j) of pixel (col, row) samples x = col + (j + 0.5) / s, y = row + (i + 0.5) / s, so
    s = 1 gives the COLMAP pixel centres (col + 0.5, row + 0.5).
    """
    s = int(supersample)
    x = (np.arange(width * s) + 0.5) / s
    y = (np.arange(height * s) + 0.5) / s
    xx, yy = np.meshgrid(x, y)
    pix = np.stack([xx, yy, np.ones_like(xx)], axis=-1)
    d_cam = pix @ np.linalg.inv(K).T
    d_world = d_cam @ np.asarray(R)  # R^T d for row vectors
    origin = np.broadcast_to(camera_center(R, t), d_world.shape)
    return origin, d_world


class Renderer:
    """Renders images and true depth maps of a :class:`World` with a :class:`TextureAtlas`."""

    def __init__(self, world: World, atlas: TextureAtlas, raycaster: Raycaster, supersample: int = 1,
                 sensor_noise: float = 0.0, vignetting: float = 0.0, camera: SyntheticSceneConfig | None = None):
        """``camera``: a config whose camera difficulties (auto_exposure, sensor_photons, read_noise_electrons,
        motion_blur_px, defocus_px) apply; None, or a config with them off, renders as before they existed."""
        self.camera = camera
        self.world = world
        self.atlas = atlas
        self.raycaster = raycaster
        self.supersample = int(supersample)
        self.sensor_noise = float(sensor_noise)
        self.vignetting = float(vignetting)
        # float32, (3, T) copies of the per-triangle texture maps and normals for the shading arithmetic
        self._origin_T, self._u_T, self._v_T, self._normal_T = (
            np.ascontiguousarray(np.asarray(a, np.float32).T)
            for a in (world.tri_origin, world.tri_u, world.tri_v, world.tri_normal))
        self._uv0 = np.asarray(world.tri_uv0, np.float32)
        self._emissive = np.array([s.role == "window" for s in world.surfaces], bool)[world.tri_surface]

    def radiance(self, origins: np.ndarray, directions: np.ndarray,
                 lighting: SessionLighting) -> tuple[np.ndarray, np.ndarray]:
        """Linear radiance (N, 3) float32 along rays (N, 3) and the hit distance (N,) in units of the direction
        length (inf, and black, where a ray escapes the world)."""
        s, prim = self.raycaster.cast(origins, directions)
        out = np.zeros((len(origins), 3), np.float32)
        hit = np.flatnonzero(prim >= 0)
        if len(hit) == 0:
            return out, s
        prim = prim[hit]
        # Shading in float32 (1e-6 relative precision is micrometres here, far below a texel) and in
        # structure-of-arrays layout (3, N): every NumPy operation then runs over contiguous rows.
        d = np.ascontiguousarray(directions[hit].T, dtype=np.float32)
        p = np.ascontiguousarray(origins[hit].T, dtype=np.float32) + s[hit].astype(np.float32) * d
        n = self._normal_T.take(prim, axis=1)  # take (not [:, prim]) keeps the result C-contiguous
        n *= -np.sign((n * d).sum(axis=0))  # face the camera (both sides of a surface are lit alike)
        rel = p - self._origin_T.take(prim, axis=1)  # surface (u, v) as in the world module docstring
        uv = np.stack([(rel * self._u_T.take(prim, axis=1)).sum(axis=0),
                       (rel * self._v_T.take(prim, axis=1)).sum(axis=0)], axis=1)
        albedo = self.atlas.sample(self.world.tri_surface[prim], uv + self._uv0[prim])
        E = np.empty((3, len(hit)), np.float32)
        E[:] = (np.asarray(lighting.ambient_colour, np.float32) * np.float32(lighting.ambient))[:, None]
        start = p + np.float32(SHADOW_OFFSET_M) * n  # in the free space on the camera's side of the surface
        start_room = self.world.room_of(start[:2].T)
        for light in lighting.lights_on():
            L = np.asarray(light.position, np.float32)
            to_light = L[:, None] - start
            dist2 = (to_light * to_light).sum(axis=0)
            cos_dist = (to_light * n).sum(axis=0)  # cos * distance
            lit = cos_dist > 0
            self._cull_through_walls(lit, start, start_room, L)
            lit = np.flatnonzero(lit)
            if len(lit) == 0:
                continue
            lit = lit[~self.raycaster.blocked_towards(start[:, lit].T, L)]
            gain = (np.float32(light.intensity) * cos_dist[lit] / np.sqrt(dist2[lit])
                    / (dist2[lit] + np.float32(LIGHT_SOFTENING_M2)))
            E[:, lit] += np.asarray(light.colour, np.float32)[:, None] * gain
        if lighting.sun_intensity > 0 and self.world.windows:
            self._add_sunlight(E, start, n, lighting)
        emissive = self._emissive[prim]
        if np.any(emissive):  # window panes shine with the sky's radiance, whatever falls on them
            E[:, emissive] = np.asarray(lighting.window_radiance, np.float32)[:, None]
        out[hit] = albedo * E.T
        return out, s

    def _add_sunlight(self, E: np.ndarray, start: np.ndarray, n: np.ndarray, lighting: SessionLighting) -> None:
        """In place: the sun's irradiance (3, N) on the points ``start`` (3, N) with normals ``n`` (3, N) whose
        ray towards the sun leaves the room through a window pane unblocked (hard shadows, sun patches)."""
        d = np.asarray(lighting.sun_direction, np.float32)
        cos = d @ n
        gain = np.float32(lighting.sun_intensity) * np.asarray(lighting.sun_colour, np.float32)
        for w in self.world.windows:
            c, wn, wu = (np.asarray(a, np.float32) for a in (w.centre, w.normal, w.u_axis))
            towards = float(d @ wn)
            if towards >= -1e-6:  # the sun is on the room's side of this wall: no light through it
                continue
            depth = (start - c[:, None]).T @ wn  # distance in front of the wall
            cand = np.flatnonzero((cos > 0) & (depth > 0))
            if len(cand) == 0:
                continue
            q = start[:, cand] + (depth[cand] / -towards)[None] * d[:, None]  # where the ray meets the wall
            rel = q - c[:, None]
            inside = (np.abs(wu @ rel) < w.half_size[0]) & (np.abs(rel[2]) < w.half_size[1])
            cand, q = cand[inside], q[:, inside]
            if len(cand) == 0:
                continue
            end = q + np.float32(3e-3) * wn[:, None]  # stop in front of the pane (2 mm in front of the wall)
            free = ~self.raycaster.segment_blocked(start[:, cand].T.astype(np.float64), end.T.astype(np.float64))
            lit = cand[free]
            E[:, lit] += gain[:, None] * cos[lit][None]

    def _cull_through_walls(self, lit: np.ndarray, start: np.ndarray, start_room: np.ndarray, L: np.ndarray) -> None:
        """In place: clear ``lit`` where the segment start -> light must go through a wall.

        The free space is the rooms plus the door tunnels, and rooms are joined in a tree, so a segment from
        a point in room B to a light in room A is free only if it crosses the mid-plane of every door on the
        path B -> A inside that door's opening. Exact (walls are solid), and it spares most shadow rays.
        """
        light_room = int(self.world.room_of(L[None, :2].astype(np.float64))[0])
        if light_room < 0:
            return
        for room in range(len(self.world.rooms)):
            if room == light_room:
                continue
            idx = np.flatnonzero(lit & (start_room == room))
            if len(idx) == 0:
                continue
            ok = np.ones(len(idx), bool)
            for door in self.world.door_path(room, light_room):
                a, o = door.axis, 1 - door.axis
                pa = start[a, idx]
                denom = L[a] - pa
                with np.errstate(divide="ignore", invalid="ignore"):
                    frac = (np.float32(0.5 * (door.plane_a + door.plane_b)) - pa) / denom
                q_o = start[o, idx] + frac * (L[o] - start[o, idx])
                q_z = start[2, idx] + frac * (L[2] - start[2, idx])
                ok &= (frac > 0) & (frac < 1) & (q_o > door.lo) & (q_o < door.hi) & (q_z > 0) & (q_z < door.height)
            lit[idx[~ok]] = False

    def depth(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> np.ndarray:
        """True z-depth (H, W) float32 in metres at the pixel centres (inf where a ray escapes)."""
        origins, dirs = pixel_rays(K, R, t, width, height, 1)
        s, _ = self.raycaster.cast(origins.reshape(-1, 3), dirs.reshape(-1, 3))
        return s.reshape(height, width).astype(np.float32)

    def render(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
               lighting: SessionLighting, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """RGB image (H, W, 3) uint8 and true z-depth (H, W) float32 (metres) of camera (K, R, t)."""
        ss = self.supersample
        origins, dirs = pixel_rays(K, R, t, width, height, ss)
        L, s = self.radiance(origins.reshape(-1, 3), dirs.reshape(-1, 3), lighting)
        L = L.reshape(height * ss, width * ss, 3)
        if ss > 1:
            L = L.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
            depth = self.depth(K, R, t, width, height)  # sub-pixel hits are not at the pixel centre
        else:
            depth = s.reshape(height, width).astype(np.float32)
        cam = self.camera
        if cam is None or not (cam.auto_exposure or cam.sensor_photons > 0 or cam.motion_blur_px > 0
                               or cam.defocus_px > 0):
            return self.expose(L, lighting.exposure, K, rng), depth
        return self.camera_response(L, lighting.exposure, K, rng), depth

    def camera_response(self, radiance_HW3: np.ndarray, exposure: float, K: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
        """:meth:`expose` with the camera difficulties of ``self.camera``, in the order a camera applies them:
        optics (defocus disk, motion-blur line, on the linear radiance), metering (auto exposure), vignetting,
        Poisson-Gaussian sensor noise (photon count ~ scene radiance, so dim sessions are noisier once their
        exposure is raised), gamma, 8 bit."""
        cam = self.camera
        L = np.ascontiguousarray(radiance_HW3, dtype=np.float32)
        if cam.defocus_px > 0:
            r = cam.defocus_px * rng.uniform(0.0, 1.0)
            if r >= 0.5:
                size = 2 * int(np.ceil(r)) + 1
                yy, xx = np.mgrid[:size, :size] - size // 2
                disk = (xx**2 + yy**2 <= r * r).astype(np.float32)
                L = cv2.filter2D(L, -1, disk / disk.sum(), borderType=cv2.BORDER_REFLECT)
        if cam.motion_blur_px > 0:
            length = cam.motion_blur_px * rng.uniform(0.25, 1.0)
            angle = rng.uniform(0.0, np.pi)
            size = 2 * int(np.ceil(length / 2)) + 1
            line = np.zeros((size, size), np.float32)
            half = length / 2
            p0 = (size // 2 - half * np.cos(angle), size // 2 - half * np.sin(angle))
            p1 = (size // 2 + half * np.cos(angle), size // 2 + half * np.sin(angle))
            cv2.line(line, (int(round(p0[0] * 16)), int(round(p0[1] * 16))),
                     (int(round(p1[0] * 16)), int(round(p1[1] * 16))), 1.0, 1, cv2.LINE_AA, shift=4)
            L = cv2.filter2D(L, -1, line / line.sum(), borderType=cv2.BORDER_REFLECT)
        if cam.auto_exposure:
            metered = float(np.mean(L @ np.array([0.2126, 0.7152, 0.0722], np.float32))) * exposure
            exposure *= float(np.clip(METERING_TARGET / max(metered, 1e-9), *AUTO_GAIN_RANGE))
        H, W = L.shape[:2]
        x = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
        y = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
        r2 = x[None, :] ** 2 + y[:, None] ** 2
        corner = ((W / 2 / K[0, 0]) ** 2 + (H / 2 / K[1, 1]) ** 2)
        vignette = (1.0 - self.vignetting * (r2 / corner)).astype(np.float32)
        if cam.sensor_photons > 0:
            # electrons per unit of scene radiance: sensor_photons at linear value 1 under typical exposure
            per_radiance = cam.sensor_photons * TYPICAL_EXPOSURE
            electrons = rng.poisson(np.clip(L * vignette[..., None], 0, None) * per_radiance).astype(np.float32)
            electrons += np.float32(cam.read_noise_electrons) * rng.standard_normal(L.shape, dtype=np.float32)
            v = electrons * np.float32(exposure / per_radiance)
        else:
            v = L * (exposure * vignette)[..., None]
            if self.sensor_noise > 0:
                sigma = self.sensor_noise * np.sqrt(np.clip(v, 0, None) / 0.18 + 0.05)
                v = v + sigma * rng.standard_normal(v.shape, dtype=np.float32)
        srgb = np.clip(v, 0.0, 1.0) ** (1.0 / 2.2)
        return (srgb * 255.0 + 0.5).astype(np.uint8)

    def expose(self, radiance_HW3: np.ndarray, exposure: float, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Camera response: exposure, vignetting (cos^4-like falloff), noise, gamma 1/2.2, 8-bit."""
        H, W = radiance_HW3.shape[:2]
        x = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
        y = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
        r2 = x[None, :] ** 2 + y[:, None] ** 2
        corner = ((W / 2 / K[0, 0]) ** 2 + (H / 2 / K[1, 1]) ** 2)
        vignette = 1.0 - self.vignetting * (r2 / corner)
        v = radiance_HW3 * (exposure * vignette)[..., None]
        if self.sensor_noise > 0:  # shot-like noise growing with brightness plus a floor of read noise
            sigma = self.sensor_noise * np.sqrt(np.clip(v, 0, None) / 0.18 + 0.05)
            v = v + sigma * rng.standard_normal(v.shape, dtype=np.float32)
        srgb = np.clip(v, 0.0, 1.0) ** (1.0 / 2.2)
        return (srgb * 255.0 + 0.5).astype(np.uint8)


def visible_points(raycaster: Raycaster, points: np.ndarray, normals: np.ndarray | None, K: np.ndarray,
                   R: np.ndarray, t: np.ndarray, width: int, height: int, tolerance_m: float = 0.01,
                   max_incidence_deg: float = 85.0, min_depth_m: float = 0.1) -> np.ndarray:
    """Exact visibility (N,) bool of world points in one camera: in front, inside the image, facing the
    camera (if ``normals`` are given) and not occluded: the segment camera -> point is free of triangles
    up to ``tolerance_m`` before the point. Used for oracle SfM tracks (ground truth, from the true mesh)."""
    uv, z = project(points, R, t, K)
    ok = (z > min_depth_m) & inside_image(uv, width, height)
    C = camera_center(R, t)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return ok
    to_cam = C - points[idx]
    dist = np.linalg.norm(to_cam, axis=1)
    if normals is not None:
        facing = np.einsum("ij,ij->i", normals[idx], to_cam) / dist > np.cos(np.radians(max_incidence_deg))
        idx, to_cam, dist = idx[facing], to_cam[facing], dist[facing]
    end = points[idx] + to_cam * (tolerance_m / dist)[:, None]  # stop just short of the point
    blocked = raycaster.segment_blocked(np.broadcast_to(C, end.shape).copy(), end)
    out = np.zeros(len(points), bool)
    out[idx[~blocked]] = True
    return out
