"""Errors of the model layer: each says what was asked for and what would work instead."""


class ModelConfigError(ValueError):
    """A detector or backbone was asked for something it cannot be built with."""


class UnknownBackboneError(ModelConfigError):
    """The backbone name is not a timm model."""


class PretrainedWeightsUnavailableError(ModelConfigError):
    """Pretrained weights were asked for but could not be found locally nor fetched."""
