"""Environments of mvt_jax: one class per task, each written for ONE world (batch with vmap)."""
