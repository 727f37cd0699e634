"""Environments of mvt_jax: one class per task, each written for ONE world (batch with vmap)."""

# Importing the package first imports mujoco.mjx without its Warp-absent notices (mvt_jax.compat).
import mvt_jax  # noqa: F401
