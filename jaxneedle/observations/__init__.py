"""Observation models (one module per model) and the named presets."""

from jaxneedle.observations.params import ObsParams, default_obs_params
from jaxneedle.observations.presets import (
    PAPER_MODELS,
    PRESETS,
    ObservationModel,
    get_model,
)

__all__ = [
    "PAPER_MODELS",
    "PRESETS",
    "ObsParams",
    "ObservationModel",
    "default_obs_params",
    "get_model",
]
