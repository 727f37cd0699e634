"""Signed distances and anti-aliased coverage, against hand-computed values."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from mvt_jax.render import raster2d


def test_pixel_centers_and_world_to_pixel_are_inverse():
    size, half = 8, 2.0
    centers = raster2d.pixel_centers(size, half)
    assert centers.shape == (8, 8, 2)
    np.testing.assert_allclose(centers[0, 0], [-1.75, 1.75])  # top-left pixel: -x, +y
    np.testing.assert_allclose(centers[7, 7], [1.75, -1.75])
    col_row = raster2d.world_to_pixel(centers, size, half)
    cols, rows = np.meshgrid(np.arange(size), np.arange(size), indexing="xy")
    np.testing.assert_allclose(col_row[..., 0], cols, atol=1e-5)
    np.testing.assert_allclose(col_row[..., 1], rows, atol=1e-5)


def test_sd_box_hand_values():
    center, half = jnp.array([1.0, 0.0]), jnp.array([0.5, 0.25])
    points = jnp.array([[1.0, 0.0], [2.0, 0.0], [1.0, 1.0], [2.5, 1.25]])
    expected = [-0.25, 0.5, 0.75, math.hypot(1.0, 1.0)]  # corner: (1.5, 1.25) - half
    np.testing.assert_allclose(raster2d.sd_box(points, center, half, 0.0), expected, atol=1e-6)
    # Rotated by 90 degrees the long side lies along y.
    rotated = raster2d.sd_box(jnp.array([[1.0, 0.5], [1.5, 0.0]]), center, half, math.pi / 2)
    np.testing.assert_allclose(rotated, [0.0, 0.25], atol=1e-6)


@pytest.mark.parametrize("winding", [1, -1])
def test_sd_convex_polygon_either_winding(winding):
    square = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])[::winding]
    points = jnp.array([[0.5, 0.5], [0.5, -0.2], [1.3, 0.5], [0.9, 0.5]])
    np.testing.assert_allclose(
        raster2d.sd_convex_polygon(points, square), [-0.5, 0.2, 0.3, -0.1], atol=1e-6
    )


def test_sd_arc_inside_beside_and_past_the_end():
    center, radius = jnp.zeros(2), 1.0
    points = jnp.array([[1.0, 0.0], [1.2, 0.0], [0.0, 1.0]])
    sd = raster2d.sd_arc(points, center, radius, 0.05, 0.0, 0.5)
    np.testing.assert_allclose(sd[:2], [-0.05, 0.15], atol=1e-6)
    assert float(sd[2]) == pytest.approx(math.pi / 2 - 0.5, abs=1e-5)  # arc length past the end


def test_coverage_ramp_and_disc_area():
    assert float(raster2d.coverage(jnp.float32(0.0), 0.1)) == pytest.approx(0.5)
    assert float(raster2d.coverage(jnp.float32(-0.05), 0.1)) == pytest.approx(1.0)
    assert float(raster2d.coverage(jnp.float32(0.05), 0.1)) == pytest.approx(0.0)
    # Summed coverage of a disc approximates its area in pixels (anti-aliasing is unbiased).
    size, half, radius = 64, 1.0, 0.37
    p = raster2d.pixel_centers(size, half)
    px = raster2d.pixel_size(size, half)
    sd = raster2d.sd_disc(p, jnp.array([0.1, -0.2]), radius)
    area = float(jnp.sum(raster2d.coverage(sd, px)))
    assert area == pytest.approx(math.pi * (radius / px) ** 2, rel=0.01)


def test_over_composites():
    canvas = jnp.ones((3, 3))  # three white pixels
    out = raster2d.over(canvas, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(out, [[1, 1, 1], [1, 0.5, 0.5], [1, 0, 0]], atol=1e-6)


@pytest.mark.parametrize("method", raster2d.COMPOSITE_METHODS)
def test_composite_methods_agree_with_hand_values(method):
    # Two pixels, two layers: red at alpha 0.5 then blue at alpha (1, 0.5), over white.
    colors = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    alphas = jnp.array([[[0.5, 0.5]], [[1.0, 0.5]]])
    out = raster2d.composite(jnp.ones(3), colors, alphas, method)
    # Pixel 1: white*0.5 + red*0.5 = (1, .5, .5), then half blue over it.
    np.testing.assert_allclose(out[0], [[0.0, 0.0, 1.0], [0.5, 0.25, 0.75]], atol=1e-6)


def test_composite_rejects_unknown_method():
    with pytest.raises(ValueError, match="method must be one of"):
        raster2d.composite(jnp.ones(3), jnp.ones((1, 3)), jnp.ones((1, 2, 2)), "painter")
