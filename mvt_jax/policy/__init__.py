"""Policy optimisation: brax PPO on what the policy is allowed to see (mvt_jax.policy.observation)
with checkpoints and resumable runs (mvt_jax.policy.ppo). Importing it installs the one brax
compatibility shim (mvt_jax.compat)."""

from mvt_jax import compat

compat.patch_brax()
