"""The storage format of every image dataset: uint8, quantised from the renderer's [0, 1]
floats; models read them back as float32 in [0, 1]. A frozen encoder inside a policy quantises
the same way, so it sees the pixels it was trained on."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def to_uint8(image: jax.Array) -> jax.Array:
    """[0, 1] float image -> uint8 (rounded)."""
    return jnp.round(jnp.clip(image, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def to_float_images(images_u8: jax.Array) -> jax.Array:
    """uint8 [..., H, W, C] -> float32 in [0, 1]."""
    return images_u8.astype(jnp.float32) / 255.0
