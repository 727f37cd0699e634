"""Lambert plus ambient shading from the model's lights and MuJoCo's headlight.

Colour = rgb * (ambient + sum over lights of diffuse * max(0, n . l) * spot * attenuation
* visibility) + emission * rgb, clipped to [0, 1]. Spot lights use their cutoff cone and exponent,
point and spot lights their attenuation; directional lights shine along their direction. Specular
highlights, textures, fog and reflections are not modelled: the images match MuJoCo's in geometry
(depth, segmentation) and roughly in colour.
"""

from __future__ import annotations

import jax.numpy as jnp

from mvt_jax.render import raycast
from mvt_jax.render import scene as sc

_SHADOW_OFFSET = 1e-4  # m along the normal, so a shadow ray does not hit its own surface


def light_poses(lights: sc.Lights, xpos, xmat):
    """World positions and directions [L, 3] of the lights, from the poses of their bodies."""
    body = jnp.asarray(lights.body)
    pos = xpos[body] + raycast.rotate(xmat[body], jnp.asarray(lights.local_pos))
    xdir = raycast.rotate(xmat[body], jnp.asarray(lights.local_dir))
    return pos, xdir


def light_directions(lights: sc.Lights, point, pos, xdir):
    """Unit vectors from surface points [..., 3] towards each light and distances: [..., L, *]."""
    to_light = pos - point[..., None, :]  # [..., L, 3]
    dist = jnp.linalg.norm(to_light, axis=-1)
    towards = to_light / jnp.maximum(dist, 1e-9)[..., None]
    directional = jnp.asarray(lights.directional)[:, None]
    towards = jnp.where(directional, -xdir / jnp.linalg.norm(xdir, axis=-1, keepdims=True), towards)
    dist = jnp.where(jnp.asarray(lights.directional), jnp.inf, dist)
    return towards, dist


def shade(
    scene: sc.Scene,
    rgb,
    emission,
    point,
    normal,
    cam_mat,
    body_xpos,
    body_xmat,
    xpos,
    xmat,
    shadows: bool,
):
    """RGB [..., 3] of hits of colour `rgb` [..., 3] and emission [...] at world `point`s with
    unit `normal`s (misses: unused)."""
    lights = scene.lights
    emission = emission[..., None]
    # The headlight shines from the camera along its view axis (-z), so l = +z of the camera.
    head_l = cam_mat[:, 2]
    light = (
        jnp.asarray(lights.headlight_ambient)
        + jnp.asarray(lights.headlight_diffuse)
        * (jnp.maximum(jnp.sum(normal * head_l, -1), 0.0)[..., None])
    )
    if lights.ids.size:
        pos, xdir = light_poses(lights, body_xpos, body_xmat)
        towards, dist = light_directions(lights, point, pos, xdir)
        lambert = jnp.maximum(jnp.sum(normal[..., None, :] * towards, -1), 0.0)
        # Spot cone: angle between the light's axis and the direction to the point.
        axis = xdir / jnp.linalg.norm(xdir, axis=-1, keepdims=True)
        cos_angle = jnp.sum(-towards * axis, -1)
        spot = jnp.where(
            cos_angle >= jnp.asarray(lights.cutoff_cos),
            jnp.maximum(cos_angle, 0.0) ** jnp.asarray(lights.exponent),
            0.0,
        )
        spot = jnp.where(jnp.asarray(lights.cutoff_cos) > -1.0, spot, 1.0)
        att = jnp.asarray(lights.attenuation)
        finite = jnp.where(jnp.isinf(dist), 0.0, dist)
        attenuation = 1.0 / jnp.maximum(
            att[:, 0] + att[:, 1] * finite + att[:, 2] * finite**2, 1e-6
        )
        attenuation = jnp.where(jnp.asarray(lights.directional), 1.0, attenuation)
        visible = jnp.ones_like(lambert)
        if shadows and lights.castshadow.any():
            origin = point[..., None, :] + _SHADOW_OFFSET * normal[..., None, :]
            t, _ = raycast.cast(scene.groups, origin, towards, xpos, xmat)
            lit = t >= dist
            visible = jnp.where(jnp.asarray(lights.castshadow), lit.astype(lambert.dtype), 1.0)
        diffuse = (lambert * spot * attenuation * visible)[..., None] * jnp.asarray(lights.diffuse)
        light = light + jnp.asarray(lights.ambient).sum(0) + diffuse.sum(-2)
    return jnp.clip(rgb * light + emission * rgb, 0.0, 1.0)
