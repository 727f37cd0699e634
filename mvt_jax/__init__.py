"""mvt_jax: batched MJX environments that render their own observations, and jitted
representation learning and policy optimisation on them."""

__version__ = "0.1.0"

from mvt_jax import compat as _compat  # imports mujoco.mjx without its Warp-absent notices

_compat.import_mjx_quietly()
