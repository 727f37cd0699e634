"""Pure-JAX renderers: a ray caster for MJX scenes (RGB, depth, segmentation, exact optical flow)
and a 2-D anti-aliased rasteriser (raster2d) for top-down views."""

from mvt_jax.render.renderer import Frame, RenderConfig, Renderer

__all__ = ["Frame", "RenderConfig", "Renderer"]
