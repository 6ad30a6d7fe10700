"""Observation models as compositions of terms, and the named presets (Table I rows).

An ``ObservationModel`` is static configuration (hashable; jit specialises on it).
``prepare(model, frame, scene, params)`` computes the per-frame features once (ellipse
fits, reconstructed pose, blurred detection image, normalised body points);
``log_likelihood(model, position, rotation, frame, features, scene, params)`` is the
per-particle log-likelihood (vmap it over particles).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import camera
from jaxneedle.observations import em, em_arc, ep, fps, nccs, point, pose
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import needle_view
from jaxneedle.types import Frame, Scene

BODY_TERMS = ("em", "em-arc", "fps", None)


@dataclasses.dataclass(frozen=True)
class ObservationModel:
    """Which terms make up ``probObsModel``.

    Attributes:
      name: preset name (for results and logs).
      tail, tip: use the tail / tip point observation.
      body: how body points enter: "em" (Sampson), "em-arc" (arc-aware), "fps"
        (predefined registration) or None.
      tip_as_body: treat the tip detection as one more body point (the 1pt variants).
      ellipse: the ellipse-parameter term (EP).
      pose: the reconstructed-pose term.
      nccs: the normalised cross-correlation term (needs detection images).
      robust: mix a uniform outlier component into every point term.
    """

    name: str
    tail: bool = False
    tip: bool = False
    body: str | None = None
    tip_as_body: bool = False
    ellipse: bool = False
    pose: bool = False
    nccs: bool = False
    robust: bool = False

    def __post_init__(self):
        if self.body not in BODY_TERMS:
            raise ValueError(f"body: expected one of {BODY_TERMS}, got {self.body!r}")

    @property
    def needs_images(self) -> bool:
        return self.nccs


PRESETS: dict[str, ObservationModel] = {
    "pose": ObservationModel("pose", pose=True),
    "fps": ObservationModel("fps", tail=True, tip=True, body="fps"),
    "nccs": ObservationModel("nccs", nccs=True),
    "1pt+ep": ObservationModel("1pt+ep", tail=True, ellipse=True),
    "2pt+ep": ObservationModel("2pt+ep", tail=True, tip=True, ellipse=True),
    "1pt+em": ObservationModel("1pt+em", tail=True, body="em", tip_as_body=True),
    "2pt+em": ObservationModel("2pt+em", tail=True, tip=True, body="em"),
    "2pt+em-arc": ObservationModel("2pt+em-arc", tail=True, tip=True, body="em-arc"),
    "robust": ObservationModel("robust", tail=True, tip=True, body="em-arc", robust=True),
}

#: The seven rows of the paper's Table I, in its order.
PAPER_MODELS = ("pose", "fps", "nccs", "1pt+ep", "2pt+ep", "1pt+em", "2pt+em")


def get_model(model: str | ObservationModel) -> ObservationModel:
    """Look up a preset by name (or pass a model through)."""
    if isinstance(model, ObservationModel):
        return model
    if model not in PRESETS:
        raise ValueError(f"model: expected one of {sorted(PRESETS)}, got {model!r}")
    return PRESETS[model]


class Features(NamedTuple):
    """Per-frame quantities shared by all particles (None where a term is unused)."""

    body_px: Array  # (C, K, 2) the points that enter the body term
    body_valid: Array  # (C, K)
    body_normalized: Array  # (C, K, 2) the same in normalised image coordinates
    ellipse: ep.EllipseFeatures | None
    pose: pose.PoseFeatures | None
    nccs: nccs.NccFeatures | None


def zero_invalid(frame: Frame) -> Frame:
    """The frame with every pixel whose ``*_valid`` is False set to 0.

    The terms mask invalid points with ``jnp.where``, which keeps the value finite but
    not the gradient: ``d where(False, f(NaN), 0)`` is ``0 * f'(NaN) = NaN``.  A NaN left
    in an invalid slot (a detector's "not found") would make ``jax.grad`` of the
    log-likelihood NaN with respect to every parameter.  The host-side contract already
    writes 0.0 there; this covers device-side frames built by hand.  Cheap: the frame is
    not batched over particles, so it runs once per frame, not per particle.
    """

    def keep(px, valid):
        return jnp.where(valid[..., None], px, jnp.zeros((), px.dtype))

    return frame._replace(
        tail_px=keep(frame.tail_px, frame.tail_valid),
        tip_px=keep(frame.tip_px, frame.tip_valid),
        body_px=keep(frame.body_px, frame.body_valid),
    )


def prepare(model: ObservationModel, frame: Frame, scene: Scene, params: ObsParams) -> Features:
    frame = zero_invalid(frame)
    body_px, body_valid = frame.body_px, frame.body_valid
    if model.tip_as_body:
        body_px = jnp.concatenate([body_px, frame.tip_px[:, None]], axis=1)
        body_valid = jnp.concatenate([body_valid, frame.tip_valid[:, None]], axis=1)
    if model.body == "fps":
        body_px, body_valid = fps.order_along_arc(
            body_px, body_valid, frame.tail_px, frame.tail_valid
        )
    body_n = jax.vmap(camera.normalized_from_pixel)(body_px, scene.intrinsics)
    return Features(
        body_px=body_px,
        body_valid=body_valid,
        body_normalized=body_n,
        ellipse=ep.prepare_ep(frame, params) if model.ellipse else None,
        pose=pose.prepare_pose(frame, scene) if model.pose else None,
        nccs=nccs.prepare_nccs(frame, params) if model.nccs else None,
    )


def num_observations(model: ObservationModel, frame: Frame, feats: Features) -> Array:
    """How many detections this model uses in this frame (0: prediction only)."""
    n = jnp.zeros((), jnp.int32)
    if model.tail:
        n += jnp.sum(frame.tail_valid)
    if model.tip:
        n += jnp.sum(frame.tip_valid)
    if model.body is not None:
        n += jnp.sum(feats.body_valid)
    if model.ellipse:
        n += jnp.sum(feats.ellipse.ok)
    if model.pose:
        n += feats.pose.ok.astype(jnp.int32)
    if model.nccs:
        n += jnp.sum(feats.nccs.sum_d2 > 0)
    return n


def log_likelihood(
    model: ObservationModel,
    position: Array,
    rotation: Array,
    frame: Frame,
    feats: Features,
    scene: Scene,
    params: ObsParams,
) -> Array:
    """log p(o_t | pose) for ONE particle (position (3,), rotation matrix (3, 3))."""
    frame = zero_invalid(frame)
    view = needle_view(position, rotation, scene)
    ll = jnp.zeros((), position.dtype)
    if model.tail:
        ll += point.point_log_likelihood(
            view.tail_px, frame.tail_px, frame.tail_valid, scene, params, model.robust
        )
    if model.tip:
        ll += point.point_log_likelihood(
            view.tip_px, frame.tip_px, frame.tip_valid, scene, params, model.robust
        )
    if model.body == "em":
        ll += em.em_log_likelihood(
            view, feats.body_normalized, feats.body_valid, scene, params, model.robust
        )
    elif model.body == "em-arc":
        ll += em_arc.em_arc_log_likelihood(
            view, feats.body_px, feats.body_valid, scene, params, model.robust
        )
    elif model.body == "fps":
        ll += fps.fps_body_log_likelihood(view, feats.body_px, feats.body_valid, scene, params)
    if model.ellipse:
        ll += ep.ep_log_likelihood(view, feats.ellipse, scene, params)
    if model.pose:
        ll += pose.pose_log_likelihood(position, rotation, feats.pose, params)
    if model.nccs:
        ll += nccs.nccs_log_likelihood(view, feats.nccs, scene, params)
    # A needle behind a camera that saw something is impossible.
    saw = frame.tail_valid | frame.tip_valid | jnp.any(frame.body_valid, axis=1)
    impossible = jnp.any(saw & ~view.in_front)
    ll = jnp.where(impossible | jnp.isnan(ll), -jnp.inf, ll)
    return ll
