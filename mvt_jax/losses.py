"""Loss terms as pure functions of arrays (batch-averaged scalars)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def kl_per_dim(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, 1)) of each latent dimension, elementwise."""
    return -0.5 * (1.0 + log_var - jnp.square(mean) - jnp.exp(log_var))


def kl_to_standard_normal(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, I)), summed over latent dims [B, Z], batch mean."""
    return jnp.mean(jnp.sum(kl_per_dim(mean, log_var), axis=-1))


def free_bits_kl(mean: jax.Array, log_var: jax.Array, free_nats: float) -> jax.Array:
    """Per-sample KL [B] with each dimension's KL floored at free_nats ("free bits", Kingma et
    al. 2016): below the floor it has no gradient, so the prior cannot pull a dimension the
    decoder does not read yet all the way to zero. free_nats = 0 is the plain KL."""
    return jnp.sum(jnp.maximum(kl_per_dim(mean, log_var), free_nats), axis=-1)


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
