"""mvt_jax: batched MJX environments that render their own observations, and jitted
representation learning and policy optimisation on them."""

__version__ = "0.1.0"
