"""Pure-JAX renderers: 2-D anti-aliased rasteriser (raster2d) for top-down views."""
