"""Landmark detector networks: timm backbones with stride surgery, heads, SLD* and the SLD baseline."""

from sldstar.models.backbones import (
    STRIDE_MODES,
    FeatureBackbone,
    ModelConfigError,
    PretrainedWeightsUnavailableError,
    UnknownBackboneError,
    build_backbone,
)
from sldstar.models.detectors import (
    DETECTORS,
    NORMALIZE_MODES,
    SLD,
    InputNormalization,
    SLDPublic,
    SLDStar,
    SLDStarShared,
    build_detector,
    convert_official_state_dict,
    count_parameters,
    to_official_state_dict,
)
from sldstar.models.heads import DilatedHead, HeatmapOutput, UpsamplingHead

__all__ = [
    "DETECTORS",
    "NORMALIZE_MODES",
    "SLD",
    "STRIDE_MODES",
    "DilatedHead",
    "FeatureBackbone",
    "HeatmapOutput",
    "InputNormalization",
    "ModelConfigError",
    "PretrainedWeightsUnavailableError",
    "SLDPublic",
    "SLDStar",
    "SLDStarShared",
    "UnknownBackboneError",
    "UpsamplingHead",
    "build_backbone",
    "build_detector",
    "convert_official_state_dict",
    "count_parameters",
    "to_official_state_dict",
]
