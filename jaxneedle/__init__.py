"""jaxneedle: 6D pose tracking of a circular suture needle with a JAX particle filter.

The method of Chiu et al., "Markerless Suture Needle 6D Pose Tracking with Robust
Uncertainty Estimation for Autonomous Minimally Invasive Robotic Surgery".

Quick use::

    import jaxneedle

    sim = jaxneedle.simulate(scene="paper", motion="moving", num_frames=60, seed=0)
    result = jaxneedle.track(sim.sequence, model="2pt+em", num_particles=5000)
"""

from jaxneedle.api import (
    Estimate,
    Tracker,
    frame_at,
    frame_log_likelihood,
    frames_from_sequence,
    scene_from_sequence,
    track,
    track_batch,
)
from jaxneedle.contract import (
    ContractError,
    Sequence,
    TrackResult,
    frame_detections,
    load_result,
    load_sequence,
    save_result,
    save_sequence,
    validate_sequence,
)
from jaxneedle.observations import PAPER_MODELS, PRESETS, ObservationModel, ObsParams

__version__ = "0.1.0"

_SHELL = {
    "simulate": ("jaxneedle.simulator", "simulate"),
    "Faults": ("jaxneedle.simulator", "Faults"),
    "scene_config": ("jaxneedle.simulator", "scene_config"),
    "crlb": ("jaxneedle.crlb", None),
}


def __getattr__(name):  # shell modules load on first use (the core never imports them)
    if name in _SHELL:
        import importlib

        module, attr = _SHELL[name]
        mod = importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'jaxneedle' has no attribute {name!r}")


def __dir__():  # the lazily loaded names too, for tab completion
    return sorted(set(globals()) | set(_SHELL))


__all__ = [
    "PAPER_MODELS",
    "PRESETS",
    "ContractError",
    "Estimate",
    "Faults",
    "ObsParams",
    "ObservationModel",
    "Sequence",
    "TrackResult",
    "Tracker",
    "crlb",
    "frame_at",
    "frame_detections",
    "frame_log_likelihood",
    "frames_from_sequence",
    "load_result",
    "load_sequence",
    "save_result",
    "save_sequence",
    "scene_config",
    "scene_from_sequence",
    "simulate",
    "track",
    "track_batch",
    "validate_sequence",
]
