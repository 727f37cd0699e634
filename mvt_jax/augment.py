"""Label-exact image augmentation for the group task's top-down view.

The view is centred on the o-space, and the label (the heading error towards the speaker) is the
difference of two angles of the same scene. A quarter turn of the whole image turns both angles
alike and leaves the label unchanged; a mirror image reverses every angle and negates it. So the
eight symmetries of the square (D4) give eight exact samples per rendered one, with no
interpolation (the pixel grid is symmetric about the view's centre).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

AUGMENTATIONS = ("none", "dihedral")


def dihedral(images: jax.Array, angles: jax.Array, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A random element of D4 per sample: images [B, S, S, C] (square), angles [B] (rad).

    k quarter turns (k uniform in 0..3), then a left-right mirror with probability 1/2, which
    negates the angle.
    """
    b, h, w = images.shape[:3]
    if h != w:
        raise ValueError(f"dihedral augmentation needs square images, got {h}x{w}")
    k_turn, k_flip = jax.random.split(rng)
    turns = jax.random.randint(k_turn, (b,), 0, 4)
    flip = jax.random.bernoulli(k_flip, 0.5, (b,))
    turned = jnp.stack([jnp.rot90(images, k, axes=(1, 2)) for k in range(4)])  # [4, B, S, S, C]
    images = turned[turns, jnp.arange(b)]
    images = jnp.where(flip[:, None, None, None], images[:, :, ::-1], images)
    return images, jnp.where(flip, -angles, angles)
