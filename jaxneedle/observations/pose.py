"""Reconstructed-pose observation (the paper's `Pose` baseline, Ferro et al., Sen et al.).

Once per frame the pose is reconstructed from the fitted ellipse and the tail point
(circle pose, roll from the tail, side from the tip, the candidate most consistent across
cameras); each particle is then weighted by a Gaussian on
``[b - b_obs, log(R R_obs^T)]``.  Frames without a reconstruction contribute nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import circle_pose, so3
from jaxneedle.observations.densities import LOG_2PI
from jaxneedle.observations.params import ObsParams
from jaxneedle.types import Frame, Scene


class PoseFeatures(NamedTuple):
    position: Array  # (3,) reconstructed centre (m)
    rotation: Array  # (3, 3) reconstructed R_ref_needle
    ok: Array  # () bool


def prepare_pose(frame: Frame, scene: Scene) -> PoseFeatures:
    pose, ok = circle_pose.best_pose_from_frame(
        scene.intrinsics,
        scene.extrinsics,
        scene.radius_m,
        scene.arc_rad,
        frame.tail_px,
        frame.tail_valid,
        frame.tip_px,
        frame.tip_valid,
        frame.body_px,
        frame.body_valid,
    )
    pose = jnp.where(ok, pose, jnp.zeros_like(pose))
    return PoseFeatures(position=pose[:3], rotation=so3.exp(pose[3:]), ok=ok)


def pose_log_likelihood(
    position: Array, rotation: Array, feats: PoseFeatures, params: ObsParams
) -> Array:
    res = jnp.concatenate([position - feats.position, so3.log_relative(rotation, feats.rotation)])
    ll = -0.5 * jnp.sum((res / params.pose_std) ** 2) - jnp.sum(
        jnp.log(params.pose_std) + 0.5 * LOG_2PI
    )
    return jnp.where(feats.ok, ll, 0.0)
