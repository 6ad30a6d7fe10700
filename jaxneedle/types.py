"""Device-side NamedTuples shared by the compiled core.

``Scene`` is fixed for a sequence; ``Frame`` holds one frame's detections.  Shapes:
C cameras, M body-point slots; H, W the detection-image size (1 x 1 when unused).
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array


class Scene(NamedTuple):
    intrinsics: Array  # (C, 3, 3)
    extrinsics: Array  # (C, 4, 4) x_cam = R x_ref + t
    image_size: Array  # (C, 2) (width, height) px, float
    radius_m: Array  # ()
    arc_rad: Array  # ()


class Frame(NamedTuple):
    tail_px: Array  # (C, 2)
    tail_valid: Array  # (C,) bool
    tip_px: Array  # (C, 2)
    tip_valid: Array  # (C,) bool
    body_px: Array  # (C, M, 2)
    body_valid: Array  # (C, M) bool
    action: Array  # (6,) [db (m), dq (rad)]
    image: Array  # (C, H, W) float32 detection image in [0, 1] (1 x 1 when unused)
