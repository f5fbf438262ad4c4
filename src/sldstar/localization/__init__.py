"""Localization: heatmaps -> detections -> weighted robust pose.

Public API (imported lazily on first use, so importing the package itself stays cheap):

- :mod:`.detections`: ``extract_detections``, ``detection_weights``, ``Detections``.
- :mod:`.solver`: ``solve_pose``, ``refine_pose_weighted``, ``SolverConfig``, ``PoseResult``.
- :mod:`.p3p_official`: the official 3dv24 P3P RANSAC baseline (``official_ransac``, ``official_refine``).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Detections": "detections",
    "DetectionInputError": "detections",
    "extract_detections": "detections",
    "detection_weights": "detections",
    "PoseResult": "solver",
    "SolverConfig": "solver",
    "SolverInputError": "solver",
    "solve_pose": "solver",
    "refine_pose_weighted": "solver",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
