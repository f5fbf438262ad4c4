"""Every size and knob of the synthetic scene generator, as one plain dataclass (Hydra group ``scene=synthetic``).

All fields are ints, floats, strings or lists of those, so the dataclass maps 1:1 onto a YAML/structured
config and its ``asdict`` is JSON-serialisable (hashed with :func:`sldstar.io_utils.config_hash` for caching).
Ranges are ``[low, high]`` lists; integer ranges are inclusive.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

SFM_MODES = ("colmap", "oracle")
SUPERSAMPLE_FACTORS = (1, 2)


#: The Indoor-6 difficulty options (scene=synthetic_hard), each off at its default (see docs/baseline.md).
DIFFICULTY_FIELDS = ("windows_per_room", "sun_intensity", "sky_intensity", "lamps_off_probability",
                     "test_light_scale", "auto_exposure", "sensor_photons", "read_noise_electrons", "motion_blur_px",
                     "defocus_px", "plain_wall_fraction", "poster_density", "repeated_furniture",
                     "moved_objects_per_session")
#: How the validation sessions are lit (``val_light``): like the training sessions (the default), or drawn the way
#: the test session is, so that settings chosen on val face test-like light.
VAL_LIGHTS = ("training", "test")
#: Where the validation sessions walk (``val_views``): a walk planned as every session's is (the default), or the
#: walk farthest from the training views of several planned ones, so that settings chosen on val face views the
#: training sessions lack, as some test walks do (sldstar.scene.synthetic.generate.farthest_walk).
VAL_VIEWS = ("any", "far")
#: Fields added after scenes were generated, left out of :meth:`SyntheticSceneConfig.identity` at their defaults.
OPTIONAL_FIELDS = (*DIFFICULTY_FIELDS, "val_light", "val_views")


class SyntheticConfigError(ValueError):
    """A :class:`SyntheticSceneConfig` field has an impossible value."""


@dataclass
class SyntheticSceneConfig:
    """Parameters of one generated scene. Lengths in metres, angles in degrees, images in pixels."""

    seed: int = 0

    # --- layout: rooms in a chain, each joined to the previous one by a door opening -----------------
    num_rooms: int = 3
    room_size_range: list[float] = field(default_factory=lambda: [3.6, 4.6])  # width and depth, each drawn
    room_height: float = 2.6
    wall_thickness: float = 0.12
    door_width: float = 1.1
    door_height: float = 2.1
    furniture_per_room: list[int] = field(default_factory=lambda: [4, 6])

    # --- textures ------------------------------------------------------------------------------------
    texels_per_metre: int = 200  # 5 mm texels: about one texel per pixel at 2.5 m with the default camera
    texture_detail: float = 1.0  # scales the number of posters, marks, labels, ... per square metre

    # --- camera and images ---------------------------------------------------------------------------
    width: int = 640
    height: int = 360
    hfov_deg: float = 70.0
    supersample: int = 1  # 1: one ray per pixel centre; 2: 2x2 rays per pixel (anti-aliasing)
    jpeg_quality: int = 95
    sensor_noise: float = 0.012  # std of additive noise in linear intensity at mid grey
    vignetting: float = 0.25  # brightness loss at the image corners (fraction)

    # --- capture sessions ----------------------------------------------------------------------------
    num_train_sessions: int = 4
    num_val_sessions: int = 1
    num_test_sessions: int = 1
    images_per_train_session: int = 60
    images_per_eval_session: int = 40  # val and test sessions
    eye_height_range: list[float] = field(default_factory=lambda: [1.2, 1.8])
    view_distance_range: list[float] = field(default_factory=lambda: [1.0, 4.0])  # preferred distance to what
    # the camera looks at (median over the central part of the view)
    camera_clearance: float = 0.35  # minimum distance from the camera centre to any surface
    goals_per_room: int = 2  # random way points per visited room on a session's walk
    max_pitch_deg: list[float] = field(default_factory=lambda: [-22.0, 6.0])
    jitter_deg: list[float] = field(default_factory=lambda: [2.5, 1.5, 2.0])  # hand-held yaw, pitch, roll std

    # --- lighting (one set per session) --------------------------------------------------------------
    lights_per_room: list[int] = field(default_factory=lambda: [2, 3])
    ambient_range: list[float] = field(default_factory=lambda: [0.05, 0.14])  # relative to the mean light
    exposure_jitter: float = 0.25  # session exposure = auto exposure * exp(U(-j, j))
    min_test_light_offset: float = 0.8  # test lights are at least this far from every training light

    # --- "monocular" depth maps: d_mono = (d_true * noise - b) / a ------------------------------------
    depth_scale_range: list[float] = field(default_factory=lambda: [0.6, 1.6])  # a
    depth_shift_range: list[float] = field(default_factory=lambda: [-0.3, 0.3])  # b, metres
    depth_noise_rel: float = 0.01  # per-pixel multiplicative noise std
    depth_lowfreq_rel: float = 0.02  # std of the smooth multiplicative error field

    # --- sparse SfM of the train images --------------------------------------------------------------
    sfm: str = "colmap"  # "colmap": real SIFT matching + triangulation; "oracle": UNIT TESTS ONLY
    sfm_max_num_features: int = 4096
    sfm_num_neighbors: int = 15
    sfm_min_track_length: int = 2
    oracle_num_points: int = 3000  # oracle mode: points sampled on the true mesh
    oracle_noise_px: float = 0.5  # oracle mode: std of the keypoint noise

    # --- Indoor-6 difficulties (scene=synthetic_hard); each one off by default, so that its effect can be
    # measured alone and the default scene stays exactly what it was (same files, same cache hash) -----------
    # light: sessions under very different light
    windows_per_room: int = 0  # windows on walls without a door: sky light and a sun that moves between sessions
    sun_intensity: float = 6.0  # sun irradiance through a window, in units of a lamp's irradiance at 1 m
    sky_intensity: float = 1.5  # each window's diffuse sky light, in the same units (one point light per m^2)
    lamps_off_probability: float = 0.0  # chance that a training / validation session has every ceiling lamp off
    test_light_scale: float = 1.0  # < 1: the test session is an evening one: no daylight, lamps and ambient dimmed
    val_light: str = "training"  # "test": each val session lit as a test session is drawn (tinted, one lamp off, ...)
    val_views: str = "any"  # "far": each val session the walk farthest from the training views of several planned
    # camera
    auto_exposure: bool = False  # meter every image (clipped gain 1/4..4) instead of one exposure per session
    sensor_photons: float = 0.0  # > 0: Poisson-Gaussian noise; electrons at linear value 1 under typical light
    read_noise_electrons: float = 3.0  # Gaussian read noise of the Poisson-Gaussian model (electrons)
    motion_blur_px: float = 0.0  # hand-held motion blur: a line of U(0.25, 1) x this length, random direction
    defocus_px: float = 0.0  # defocus: a disk of radius U(0, 1) x this
    # texture
    plain_wall_fraction: float = 0.0  # chance that a wall or ceiling is plain paint (no posters, marks, clock)
    poster_density: float = 1.0  # scales the posters and notes on walls
    repeated_furniture: float = 0.0  # chance that a piece is a copy (size and textures) of an earlier one of its kind
    moved_objects_per_session: int = 0  # free-standing pieces moved (turned, shifted) in every session but the first

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`SyntheticConfigError` naming the first impossible field."""

        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise SyntheticConfigError(f"SyntheticSceneConfig.{name} = {getattr(self, name)!r}: "
                                           f"expected {expected}")

        def is_range(name: str, low: float = float("-inf")) -> bool:
            value = getattr(self, name)
            return (isinstance(value, list | tuple) and len(value) == 2 and low <= value[0] <= value[1])

        need(isinstance(self.seed, int) and self.seed >= 0, "seed", "a non-negative integer")
        need(self.num_rooms >= 1, "num_rooms", "at least 1 room")
        need(is_range("room_size_range", 2.0), "room_size_range", "[low, high] with 2 m <= low <= high")
        need(self.door_width + 0.6 <= self.room_size_range[0], "door_width",
             "a door at least 0.6 m narrower than the smallest room")
        need(self.door_height < self.room_height - 0.2, "door_height", "a door lower than the room by > 0.2 m")
        need(self.room_height >= 2.2, "room_height", ">= 2.2 m (eye height plus lights)")
        need(0.02 <= self.wall_thickness <= 0.5, "wall_thickness", "a thickness in [0.02, 0.5] m")
        need(is_range("furniture_per_room", 0), "furniture_per_room", "[low, high] with 0 <= low <= high")
        need(self.texels_per_metre >= 20, "texels_per_metre", ">= 20")
        need(self.texture_detail > 0, "texture_detail", "> 0")
        need(self.width >= 16 and self.height >= 16, "width", "an image of at least 16 x 16 pixels")
        need(10.0 <= self.hfov_deg <= 120.0, "hfov_deg", "a horizontal field of view in [10, 120] degrees")
        need(self.supersample in SUPERSAMPLE_FACTORS, "supersample", f"one of {SUPERSAMPLE_FACTORS}")
        need(1 <= self.jpeg_quality <= 100, "jpeg_quality", "an integer in [1, 100]")
        need(self.num_train_sessions >= 1, "num_train_sessions", "at least 1 training session")
        need(self.num_val_sessions >= 0, "num_val_sessions", ">= 0")
        need(self.num_test_sessions >= 1, "num_test_sessions", "at least 1 test session")
        need(self.images_per_train_session >= 2, "images_per_train_session", ">= 2")
        need(self.images_per_eval_session >= 1, "images_per_eval_session", ">= 1")
        need(is_range("eye_height_range", 0.3) and self.eye_height_range[1] < self.room_height - 0.3,
             "eye_height_range", "[low, high] inside the room, 0.3 m below the ceiling")
        need(is_range("view_distance_range", 0.1), "view_distance_range", "[near, far] with 0.1 <= near <= far")
        need(0.1 <= self.camera_clearance < self.door_width / 2, "camera_clearance",
             "in [0.1, door_width / 2) m so that cameras can pass the doors")
        need(self.goals_per_room >= 1, "goals_per_room", ">= 1")
        need(is_range("max_pitch_deg", -89.0) and self.max_pitch_deg[1] < 89.0, "max_pitch_deg",
             "[min, max] pitch in (-89, 89) degrees")
        need(len(self.jitter_deg) == 3 and min(self.jitter_deg) >= 0, "jitter_deg",
             "three non-negative angles [yaw, pitch, roll]")
        need(is_range("lights_per_room", 1), "lights_per_room", "[low, high] with 1 <= low <= high")
        need(is_range("ambient_range", 0.0), "ambient_range", "[low, high] with 0 <= low <= high")
        need(self.exposure_jitter >= 0, "exposure_jitter", ">= 0")
        need(is_range("depth_scale_range", 1e-3), "depth_scale_range", "[low, high] with 0 < low <= high")
        need(is_range("depth_shift_range"), "depth_shift_range", "[low, high] with low <= high")
        need(self.depth_noise_rel >= 0 and self.depth_lowfreq_rel >= 0, "depth_noise_rel", ">= 0")
        need(self.sfm in SFM_MODES, "sfm", f"one of {SFM_MODES} ('oracle' is for unit tests only)")
        need(self.sfm_max_num_features >= 64, "sfm_max_num_features", ">= 64")
        need(self.oracle_num_points >= 1, "oracle_num_points", ">= 1")
        need(self.windows_per_room >= 0, "windows_per_room", ">= 0")
        need(self.sun_intensity >= 0 and self.sky_intensity >= 0, "sun_intensity", ">= 0 (and sky_intensity too)")
        need(0.0 <= self.lamps_off_probability <= 1.0, "lamps_off_probability", "a probability in [0, 1]")
        need(0.0 < self.test_light_scale <= 1.0, "test_light_scale", "in (0, 1]")
        need(self.val_light in VAL_LIGHTS, "val_light", f"one of {VAL_LIGHTS}")
        need(self.val_views in VAL_VIEWS, "val_views", f"one of {VAL_VIEWS}")
        need(self.sensor_photons >= 0 and self.read_noise_electrons >= 0, "sensor_photons",
             ">= 0 (and read_noise_electrons too)")
        need(self.motion_blur_px >= 0 and self.defocus_px >= 0, "motion_blur_px", ">= 0 (and defocus_px too)")
        need(0.0 <= self.plain_wall_fraction <= 1.0, "plain_wall_fraction", "a probability in [0, 1]")
        need(self.poster_density >= 0, "poster_density", ">= 0")
        need(0.0 <= self.repeated_furniture <= 1.0, "repeated_furniture", "a probability in [0, 1]")
        need(self.moved_objects_per_session >= 0, "moved_objects_per_session", ">= 0")

    # ------------------------------------------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """Single focal length f (fx = fy) in pixels giving the horizontal field of view ``hfov_deg``."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def num_sessions(self) -> int:
        return self.num_train_sessions + self.num_val_sessions + self.num_test_sessions

    def to_dict(self) -> dict:
        return asdict(self)

    def identity(self) -> dict:
        """The fields that make the scene: :meth:`to_dict` without the optional fields left at their defaults
        (hashed for the cache, so a scene generated before those options existed keeps its hash)."""
        defaults = {f.name: f.default for f in fields(self) if f.name in OPTIONAL_FIELDS}
        return {k: v for k, v in self.to_dict().items() if k not in defaults or v != defaults[k]}

    @classmethod
    def from_dict(cls, data: dict) -> SyntheticSceneConfig:
        """Build from a mapping (e.g. a Hydra DictConfig converted to a dict); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SyntheticConfigError(f"unknown SyntheticSceneConfig field(s) {unknown}; known: {sorted(known)}")
        values = {k: list(v) if isinstance(v, tuple | list) else v for k, v in data.items()}
        return cls(**values)

    def lit_like_test(self, split: str) -> bool:
        """Whether a session of ``split`` gets the test session's kind of lighting."""
        return split == "test" or (split == "val" and self.val_light == "test")
