"""Per-session lighting: ambient light plus point lights under the ceiling of every room, and an exposure.

Indoor-6 is hard mostly because its sessions were captured at different times of day: the same wall looks
different from one session to the next. Here every training session draws its own light positions,
colour temperatures, intensities and ambient level; a test session additionally gets light colours off the
colour-temperature curve (tinted bulbs), positions at least ``min_test_light_offset`` away from every training
light, and one light switched off, so the test lighting differs from every training session's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.textures import hsv
from sldstar.scene.synthetic.world import World

#: Irradiance falloff 1 / (d^2 + LIGHT_SOFTENING_M2): a bulb has a size, so no singularity near it.
LIGHT_SOFTENING_M2 = 0.05
#: Target of the automatic exposure: median linear radiance of a mid-grey surface, before jitter.
EXPOSURE_TARGET = 0.25


@dataclass
class PointLight:
    position: list[float]  # world, metres
    colour: list[float]  # linear RGB, max component 1
    intensity: float  # irradiance at 1 m facing the light, in units of the session's exposure scale
    on: bool = True


@dataclass
class SessionLighting:
    """Everything that sets the brightness of a session's images."""

    session_id: int
    split: str  # "train", "val" or "test"
    ambient: float
    ambient_colour: list[float]
    lights: list[PointLight] = field(default_factory=list)
    exposure: float = 1.0  # radiance multiplier applied before the camera response
    # Daylight (config windows_per_room > 0): the sun's direction (unit, towards the sun), colour and
    # irradiance through the windows, each window's sky light, and the radiance of the window panes.
    sun_direction: list[float] | None = None
    sun_colour: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    sun_intensity: float = 0.0
    sky_lights: list[PointLight] = field(default_factory=list)
    window_radiance: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.sun_direction is None and not self.sky_lights:  # no daylight: the record it had before daylight
            for key in ("sun_direction", "sun_colour", "sun_intensity", "sky_lights", "window_radiance"):
                d.pop(key)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SessionLighting:
        return cls(**{**d, "lights": [PointLight(**light) for light in d["lights"]],
                      "sky_lights": [PointLight(**light) for light in d.get("sky_lights", [])]})

    def lights_on(self) -> list[PointLight]:
        """Every point light that is on: the lamps and the windows' sky lights."""
        return [light for light in self.lights + self.sky_lights if light.on and light.intensity > 0]

    def positions(self) -> np.ndarray:
        return np.array([light.position for light in self.lights]).reshape(-1, 3)


def colour_temperature_rgb(kelvin: float) -> np.ndarray:
    """Approximate linear RGB (max 1) of a black body at ``kelvin`` (1000-12000 K; Tanner Helland's fit)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = (np.clip([r, g, b], 0, 255) / 255.0) ** 2.2  # the fit is in sRGB; lights are linear
    return rgb / rgb.max()


def unshadowed_irradiance(lighting: SessionLighting, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Lambertian irradiance (N, 3) from ambient + every light that is on, ignoring shadows."""
    E = np.tile(np.asarray(lighting.ambient_colour) * lighting.ambient, (len(points), 1))
    for light in lighting.lights_on():
        d = np.asarray(light.position) - points
        dist2 = np.einsum("ij,ij->i", d, d)
        cos = np.clip(np.einsum("ij,ij->i", d, normals) / np.sqrt(dist2), 0.0, None)
        E += (light.intensity * cos / (dist2 + LIGHT_SOFTENING_M2))[:, None] * np.asarray(light.colour)[None]
    return E


def _sample_position(room, cfg: SyntheticSceneConfig, rng, avoid: np.ndarray, min_dist: float) -> np.ndarray:
    """A light position under the ceiling of ``room``, at least ``min_dist`` from every point in ``avoid``."""
    margin = 0.4
    best, best_d = None, -1.0
    for _ in range(200):
        p = np.array([rng.uniform(room.x0 + margin, room.x1 - margin), rng.uniform(room.y0 + margin, room.y1 - margin),
                      cfg.room_height - rng.uniform(0.12, 0.32)])
        d = np.min(np.linalg.norm(avoid - p, axis=1)) if len(avoid) else np.inf
        if d >= min_dist:
            return p
        if d > best_d:
            best, best_d = p, d
    return best  # the room is too small to honour min_dist everywhere; take the farthest candidate


#: Colour temperature of sunlight and of the sky seen through a window.
SUN_KELVIN, SKY_KELVIN = 5200.0, 9000.0
SUN_ELEVATION_DEG = (12.0, 55.0)


def _apply_difficulties(lighting: SessionLighting, world: World, cfg: SyntheticSceneConfig,
                        rng: np.random.Generator) -> None:
    """In place, before the exposure is metered: the light difficulties of the config (all off by default).

    Daylight (windows): a sun at a random azimuth and elevation (so its patches move from session to session)
    and each window's sky light. Lamps off (training / validation sessions, ``lamps_off_probability``). The
    test session, with ``test_light_scale`` < 1, is an evening session: no daylight, lamps and ambient dimmed.
    ``rng`` is a stream of its own, so these choices never change the rest of the lighting.
    """
    test_lit = cfg.lit_like_test(lighting.split)
    evening = test_lit and cfg.test_light_scale < 1.0
    if world.windows and not evening:
        az, el = rng.uniform(0.0, 2 * np.pi), np.radians(rng.uniform(*SUN_ELEVATION_DEG))
        lighting.sun_direction = [float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))]
        lighting.sun_colour = [float(c) for c in colour_temperature_rgb(SUN_KELVIN)]
        # clouds: the sun's strength varies between sessions; the sky light with it, less so
        strength = float(rng.uniform(0.5, 1.0))
        lighting.sun_intensity = cfg.sun_intensity * strength
        sky = colour_temperature_rgb(SKY_KELVIN)
        level = cfg.sky_intensity * (0.5 + 0.5 * strength)
        for w in world.windows:
            p = np.asarray(w.centre) + 0.3 * np.asarray(w.normal)  # just inside the room, in front of the pane
            lighting.sky_lights.append(PointLight([float(x) for x in p], [float(c) for c in sky],
                                                  float(level * w.area)))
        lighting.window_radiance = [float(c) for c in sky * level * 4.0]  # panes are far brighter than walls
    if not test_lit and cfg.lamps_off_probability > 0 and rng.random() < cfg.lamps_off_probability:
        for light in lighting.lights:
            light.on = False
    if evening:
        for light in lighting.lights:
            light.intensity *= cfg.test_light_scale
        lighting.ambient *= cfg.test_light_scale


def sample_session_lighting(world: World, cfg: SyntheticSceneConfig, rng: np.random.Generator, session_id: int,
                            split: str, training: list[SessionLighting],
                            difficulty_rng: np.random.Generator | None = None) -> SessionLighting:
    """Random lighting of one session. ``training`` (the training sessions' lighting) is used for a test
    session only (and a val session with ``val_light=test``): its lights keep away from every training light, are
    tinted, and one of them is off. ``difficulty_rng`` draws the light difficulties of the config (see
    :func:`_apply_difficulties`)."""
    test_lit = cfg.lit_like_test(split)
    lights: list[PointLight] = []
    avoid = np.concatenate([s.positions() for s in training]) if (test_lit and training) else np.zeros((0, 3))
    min_dist = cfg.min_test_light_offset if test_lit else 0.8
    for room in world.rooms:
        n = int(rng.integers(cfg.lights_per_room[0], cfg.lights_per_room[1] + 1))
        for _ in range(n):
            placed = np.array([light.position for light in lights]).reshape(-1, 3)
            p = _sample_position(room, cfg, rng, np.concatenate([avoid, placed]), min_dist)
            if test_lit:  # tinted bulbs: saturated hues, off the black-body curve of the training sessions
                colour = hsv(rng.random(), rng.uniform(0.35, 0.6), 1.0) / 255.0
                colour = colour**2.2 / np.max(colour**2.2)
            else:
                colour = colour_temperature_rgb(rng.uniform(2700.0, 6500.0))
            lights.append(PointLight([float(x) for x in p], [float(c) for c in colour],
                                     float(rng.uniform(0.6, 1.4))))
    if test_lit and len(lights) > 1:
        lights[int(rng.integers(0, len(lights)))].on = False
    ambient_colour = (colour_temperature_rgb(rng.uniform(6500.0, 9000.0)) if test_lit
                      else colour_temperature_rgb(rng.uniform(4000.0, 7000.0)))
    mean_intensity = float(np.mean([light.intensity for light in lights]))
    ambient = float(rng.uniform(*cfg.ambient_range)) * mean_intensity
    lighting = SessionLighting(session_id, split, ambient, [float(c) for c in ambient_colour], lights)
    if difficulty_rng is not None:
        _apply_difficulties(lighting, world, cfg, difficulty_rng)
    # Automatic exposure: median irradiance over wall and furniture points -> EXPOSURE_TARGET, then jitter
    # (cameras under- and over-expose from session to session).
    probe = np.random.default_rng(rng.integers(1 << 62))
    pts, normals, _ = world.sample_surface_points(4000, probe, roles=("wall", "furniture", "floor"))
    E = unshadowed_irradiance(lighting, pts, normals).mean(axis=1)
    lighting.exposure = float(EXPOSURE_TARGET / np.median(E) * np.exp(rng.uniform(-1, 1) * cfg.exposure_jitter))
    return lighting
