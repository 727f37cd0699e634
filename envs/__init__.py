"""Environments of mvt_jax: one class per task, each written for ONE world (batch with vmap)."""

from mvt_jax import compat as _compat  # imports mujoco.mjx without its Warp-absent notices

_compat.import_mjx_quietly()
