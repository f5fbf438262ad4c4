"""Evaluation: localization and detection metrics (see :mod:`sldstar.evaluation.metrics` for METRIC_KEYS)."""

from sldstar.evaluation.metrics import (
    DETECTION_METRIC_KEYS,
    LOCALIZATION_METRIC_KEYS,
    METRIC_KEYS,
    MetricsInputError,
    detection_errors,
    detection_metrics,
    localization_metrics,
    pose_errors,
)

__all__ = [
    "DETECTION_METRIC_KEYS",
    "LOCALIZATION_METRIC_KEYS",
    "METRIC_KEYS",
    "MetricsInputError",
    "detection_errors",
    "detection_metrics",
    "localization_metrics",
    "pose_errors",
]
