"""Landmark selection from SfM points, SfM-track visibility, and partitions for the ensemble."""

from sldstar.landmarks.partition import PARTITION_CRITERIA, PartitionError, part_sizes, partition_landmarks
from sldstar.landmarks.selection import (
    LandmarkSelectionError,
    NotEnoughLandmarkCandidatesError,
    PointStatistics,
    SelectionConfig,
    candidate_mask,
    order_by_coverage,
    point_statistics,
    saliency_score,
    select_from_model,
    select_landmarks,
    sfm_visibility,
)

__all__ = [
    "PARTITION_CRITERIA",
    "LandmarkSelectionError",
    "NotEnoughLandmarkCandidatesError",
    "PartitionError",
    "PointStatistics",
    "SelectionConfig",
    "candidate_mask",
    "order_by_coverage",
    "part_sizes",
    "partition_landmarks",
    "point_statistics",
    "saliency_score",
    "select_from_model",
    "select_landmarks",
    "sfm_visibility",
]
