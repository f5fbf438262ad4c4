"""Synthetic scene generator: the project's embedded default data set, written in the exact Indoor-6 layout.

Several connected rooms with occluding furniture and a unique procedural texture on every surface, captured
in several hand-held sessions under different lighting (the test session's lighting differs from every
training session's), rendered by ray casting (open3d), with simulated monocular depth maps, a sparse SfM model
of the train images made by real feature matching (COLMAP), and the exact mesh kept apart as ground truth.

    from sldstar.scene.synthetic import SyntheticSceneConfig, generate_scene
    scene = generate_scene(SyntheticSceneConfig(), "data", "synthetic")   # cached by the config hash

Command line: ``python -m sldstar.scene.synthetic --root data --name synthetic``.
"""

from sldstar.scene.synthetic.config import SyntheticConfigError, SyntheticSceneConfig
from sldstar.scene.synthetic.generate import (
    CONFIG_FILE,
    GENERATOR_VERSION,
    generate_scene,
    ground_truth_dir,
    ground_truth_mesh_path,
    is_generated,
    load_generation_report,
    load_lighting,
    scene_config_hash,
)
from sldstar.scene.synthetic.lighting import PointLight, SessionLighting
from sldstar.scene.synthetic.world import WorldGenerationError

__all__ = [
    "CONFIG_FILE",
    "GENERATOR_VERSION",
    "PointLight",
    "SessionLighting",
    "SyntheticConfigError",
    "SyntheticSceneConfig",
    "WorldGenerationError",
    "generate_scene",
    "ground_truth_dir",
    "ground_truth_mesh_path",
    "is_generated",
    "load_generation_report",
    "load_lighting",
    "scene_config_hash",
]
