"""Flax linen models: pure init/apply, parameters as pytrees."""
