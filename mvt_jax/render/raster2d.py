"""Anti-aliased 2-D rasterisation of signed-distance shapes in pure JAX.

A shape is a signed distance field (metres, negative inside) evaluated at every pixel centre; its
coverage of a pixel is approximated by clip(0.5 - sd / pixel_size, 0, 1), which gives a one-pixel
linear ramp across edges (cheap analytic anti-aliasing, no supersampling). Layers are composited
back to front with the "over" operator. Every function works on arrays of any leading shape, has
no Python control flow on traced values, and vmaps over worlds.

Image convention: row 0 is the top of the image (+y), column 0 the left (-x); the view is a square
of side 2 * half_extent metres centred on the world origin.

Per-pixel math is written on the x and y components (no reductions over the 2-vector or
polygon-edge axes), so each shape is purely elementwise for XLA to fuse. A scene is best given as
layers (`composite`): shapes of one kind evaluated together along a layer axis, then composited by
one of three equivalent programs. A chain of per-layer code fused into one kernel compiled for
about a minute on an H100 (RESULTS.md, 2026-12-14).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def pixel_size(size: int, half_extent: float) -> float:
    """Side of one pixel in metres."""
    return 2.0 * half_extent / size


def pixel_centers(size: int, half_extent: float) -> jax.Array:
    """World xy (m) of every pixel centre -> [size, size, 2]."""
    ticks = (jnp.arange(size, dtype=jnp.float32) + 0.5) * pixel_size(size, half_extent)
    x = ticks - half_extent
    y = half_extent - ticks
    gx, gy = jnp.meshgrid(x, y, indexing="xy")
    return jnp.stack([gx, gy], axis=-1)


def world_to_pixel(xy: jax.Array, size: int, half_extent: float) -> jax.Array:
    """Continuous (column, row) pixel coordinates of world points xy [..., 2]."""
    scale = 1.0 / pixel_size(size, half_extent)
    col = (xy[..., 0] + half_extent) * scale - 0.5
    row = (half_extent - xy[..., 1]) * scale - 0.5
    return jnp.stack([col, row], axis=-1)


def unit(angle: jax.Array) -> jax.Array:
    """Unit vector [..., 2] of a yaw angle (rad)."""
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


def length(v: jax.Array) -> jax.Array:
    """Euclidean length of 2-vectors [..., 2] -> [...], elementwise (no reduction op)."""
    return jnp.sqrt(jnp.square(v[..., 0]) + jnp.square(v[..., 1]))


def sd_disc(p: jax.Array, center: jax.Array, radius: jax.Array | float) -> jax.Array:
    """Signed distance from points p [..., 2] to a disc."""
    return length(p - center) - radius


def sd_box(p: jax.Array, center: jax.Array, half_size: jax.Array, angle: jax.Array) -> jax.Array:
    """Signed distance to a rectangle of half sizes [2] rotated by yaw `angle` (exact)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    rel = p - center
    local = jnp.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    q = jnp.abs(local) - half_size
    outside = length(jnp.maximum(q, 0.0))
    inside = jnp.minimum(jnp.maximum(q[..., 0], q[..., 1]), 0.0)
    return outside + inside


def sd_convex_polygon(p: jax.Array, vertices: jax.Array) -> jax.Array:
    """Signed distance (exact inside and along edges) to a convex polygon [V, 2], any winding.

    The maximum over edges of the distance to each edge's line; beyond a vertex it underestimates
    the true distance, which only rounds the corner within the anti-aliasing ramp.
    """
    nxt = jnp.roll(vertices, -1, axis=0)
    edge = nxt - vertices
    # Outward normals for counter-clockwise winding; flip them if the polygon is clockwise.
    area2 = jnp.sum(vertices[:, 0] * nxt[:, 1] - nxt[:, 0] * vertices[:, 1])
    normal = jnp.stack([edge[:, 1], -edge[:, 0]], axis=-1) * jnp.sign(area2)
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    # One elementwise term per edge (the vertex count is static), combined with maximum.
    dist = [
        (p[..., 0] - vertices[v, 0]) * normal[v, 0] + (p[..., 1] - vertices[v, 1]) * normal[v, 1]
        for v in range(vertices.shape[0])
    ]
    return functools.reduce(jnp.maximum, dist)


def sd_arc(
    p: jax.Array,
    center: jax.Array,
    radius: jax.Array | float,
    half_width: float,
    direction: jax.Array,
    half_angle: float,
) -> jax.Array:
    """Signed distance to a ring segment: radius, thickness 2*half_width, +-half_angle about yaw
    `direction`. Past the ends the distance is measured along the ring (arc length)."""
    rel = p - center
    dist = length(rel)
    ring = jnp.abs(dist - radius) - half_width
    phi = jnp.arctan2(rel[..., 1], rel[..., 0]) - direction
    phi = jnp.arctan2(jnp.sin(phi), jnp.cos(phi))
    beyond_end = radius * (jnp.abs(phi) - half_angle)
    return jnp.maximum(ring, beyond_end)


def coverage(sd: jax.Array, pixel: float) -> jax.Array:
    """Fraction of each pixel a shape covers, from its signed distance (one-pixel ramp)."""
    return jnp.clip(0.5 - sd / pixel, 0.0, 1.0)


def over(canvas: jax.Array, color: jax.Array, alpha: jax.Array) -> jax.Array:
    """Composites a flat colour [3] with per-pixel alpha [...] over canvas [..., 3]."""
    alpha = alpha[..., None]
    return canvas * (1.0 - alpha) + jnp.asarray(color, canvas.dtype) * alpha


COMPOSITE_METHODS = ("unrolled", "scan", "product")


def composite(
    background: jax.Array, colors: jax.Array, alphas: jax.Array, method: str = "unrolled"
) -> jax.Array:
    """Layers colors [L, 3] with per-pixel alphas [L, H, W] composited back to front (layer 0
    first) with `over` onto a flat background [3] -> [H, W, 3].

    method (static) only changes what XLA is given to compile, never the image:
      "unrolled": one `over` per layer in Python (XLA fuses the whole chain into one kernel);
      "scan": a lax.scan over layers (one small loop body, whatever L is);
      "product": the closed form sum_l c_l a_l prod_{k>l} (1 - a_k), vectorised over layers.
    """
    if method not in COMPOSITE_METHODS:
        raise ValueError(f"method must be one of {COMPOSITE_METHODS}, got {method!r}")
    canvas = jnp.broadcast_to(jnp.asarray(background, alphas.dtype), (*alphas.shape[1:], 3))
    colors = jnp.asarray(colors, alphas.dtype)
    if method == "unrolled":
        for layer in range(alphas.shape[0]):
            canvas = over(canvas, colors[layer], alphas[layer])
        return canvas
    if method == "scan":

        def body(canvas, layer):
            color, alpha = layer
            return over(canvas, color, alpha), None

        return jax.lax.scan(body, canvas, (colors, alphas))[0]
    # What shows through above each layer: the product of (1 - alpha) of every later layer.
    clear = 1.0 - alphas
    above = jnp.cumprod(clear[::-1], axis=0)[::-1]  # above[l] = prod_{k>=l} (1 - a_k)
    through = jnp.concatenate([above[1:], jnp.ones_like(above[:1])], axis=0)
    weights = alphas * through  # [L, H, W]
    shown = jnp.sum(weights[..., None] * colors[:, None, None, :], axis=0)  # no TF32 matmul
    return canvas * above[0][..., None] + shown
