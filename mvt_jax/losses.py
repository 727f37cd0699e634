"""Loss terms as pure functions of arrays (batch-averaged scalars)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def kl_to_standard_normal(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, I)), summed over latent dims [B, Z], batch mean."""
    per_dim = -0.5 * (1.0 + log_var - jnp.square(mean) - jnp.exp(log_var))
    return jnp.mean(jnp.sum(per_dim, axis=-1))


def mse(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Mean squared error over every element (Keras' 'mse' for images and actions)."""
    return jnp.mean(jnp.square(prediction - target))


def l2_penalty(params, module_substring: str = "conv") -> jax.Array:
    """Sum of squared kernels of the modules whose name contains `module_substring`
    (Keras' kernel_regularizer=L2, which the report puts on its convolutions only)."""
    total = jnp.zeros(())
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        names = [getattr(k, "key", str(k)) for k in path]
        if names[-1] == "kernel" and any(module_substring in n for n in names[:-1]):
            total = total + jnp.sum(jnp.square(leaf))
    return total
