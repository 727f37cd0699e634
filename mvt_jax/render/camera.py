"""Pinhole cameras with MuJoCo's conventions: rays through pixel centres, and back (projection).

A MuJoCo camera looks down its local -z axis with +y up and +x to the right; `fovy` is the vertical
field of view and the horizontal one follows from the image's aspect ratio, as in MuJoCo's OpenGL
renderer. Image convention: row 0 is the top, column 0 the left; a pixel's centre is at
(column + 0.5, row + 0.5).

Rays are kept unnormalised with a camera-frame z component of exactly -1, so the ray parameter t
of a hit *is* its depth along the camera axis (what a depth camera reports); the Euclidean distance
is t * |ray|.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def pixel_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Camera-frame ray directions through every pixel centre -> [height * width, 3] (z = -1).

    float64 numpy so that references (C `mj_ray`) can use the very same directions.
    """
    tan_half = math.tan(math.radians(fovy_deg) / 2.0)
    aspect = width / height
    cols = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_half * aspect
    rows = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_half
    x, y = np.meshgrid(cols, rows, indexing="xy")
    return np.stack([x.ravel(), y.ravel(), -np.ones(height * width)], axis=-1)


def project(
    points: jax.Array,
    cam_pos: jax.Array,
    cam_mat: jax.Array,
    fovy_deg: float,
    height: int,
    width: int,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """World points [..., 3] -> continuous (column, row) pixel coordinates and depth [...].

    The inverse of `pixel_rays`: the centre of pixel (r, c) projects to exactly (c, r).
    Points behind the camera get depth <= 0 (callers mask them out).
    """
    tan_half = math.tan(math.radians(fovy_deg) / 2.0)
    aspect = width / height
    # R^T (x - p), written elementwise (under vmap a matmul here becomes many tiny ones).
    rel = points - cam_pos
    local = jnp.sum(cam_mat * rel[..., :, None], axis=-2)
    depth = -local[..., 2]
    safe = jnp.where(jnp.abs(depth) < 1e-9, 1e-9, depth)
    x = local[..., 0] / safe / (tan_half * aspect)
    y = local[..., 1] / safe / tan_half
    col = (x + 1.0) * width / 2.0 - 0.5
    row = (1.0 - y) * height / 2.0 - 0.5
    return col, row, depth
