"""Batched camera renderer for MJX scenes: RGB, depth, segmentation and exact optical flow.

    renderer = Renderer(mj_model, RenderConfig(camera="front", height=64, width=64))
    frame = jax.vmap(renderer.render)(mjx_data)          # thousands of worlds at once
    flow, mask = jax.vmap(renderer.optical_flow)(data_t, data_t1, frame_t, frame_t1)

Static things (geom types, sizes, colours, mesh planes, intrinsics, lights) are read from the
compiled `mujoco.MjModel` when the renderer is built, so bad input fails before tracing; poses come
from the (batched) `mjx.Data`. Every function is pure, vmappable and free of Python control flow on
traced values; the memory per world is its images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from mvt_jax.render import camera, flow, raycast, shading
from mvt_jax.render import scene as sc


@dataclass(frozen=True)
class RenderConfig:
    camera: str | int = 0
    height: int = 64
    width: int = 64
    geom_groups: tuple[int, ...] = (0, 1, 2)  # MuJoCo's renderer shows groups 0-2 by default
    shadows: bool = False  # hard shadows from lights with castshadow (one more cast per light)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flow_depth_tolerance: float = 0.01  # relative depth mismatch still "the same surface"
    # The cast carries the nearest hit's surface normal (computed beside every geom's hit test)
    # and the colour is looked up by selects, instead of both recomputed after the cast from
    # per-pixel gathers: all elementwise, for GPU fusion. The same images either way; which is
    # faster on a GPU is benchmarks/render_stages.py's `render` against `render-carried`.
    carry_surface: bool = False


class Frame(NamedTuple):
    rgb: jax.Array  # [H, W, 3] float32 in [0, 1]
    depth: jax.Array  # [H, W] float32, metres along the camera axis; background: scene.far
    segmentation: jax.Array  # [H, W] int32 geom id, -1 for background


class ScenePoses(NamedTuple):
    """The pose fields the renderer reads; `mjx.Data` has them all, this is the minimal pytree."""

    geom_xpos: jax.Array  # [ngeom, 3]
    geom_xmat: jax.Array  # [ngeom, 3, 3]
    cam_xpos: jax.Array  # [ncam, 3]
    cam_xmat: jax.Array  # [ncam, 3, 3]
    xpos: jax.Array  # [nbody, 3] body poses: lights are fixed to bodies
    xmat: jax.Array  # [nbody, 3, 3]


def scene_poses(data) -> ScenePoses:
    """ScenePoses of an `mjx.Data` (batched or not) or a C `mujoco.MjData` (flat 9-value mats)."""

    def as_mat(x):
        x = jnp.asarray(x, jnp.float32)
        return x.reshape(x.shape[:-1] + (3, 3)) if x.shape[-1] == 9 else x

    def as_vec(x):
        return jnp.asarray(x, jnp.float32)

    return ScenePoses(
        as_vec(data.geom_xpos),
        as_mat(data.geom_xmat),
        as_vec(data.cam_xpos),
        as_mat(data.cam_xmat),
        as_vec(data.xpos),
        as_mat(data.xmat),
    )


class Renderer:
    def __init__(self, model: mujoco.MjModel, config: RenderConfig = RenderConfig()):
        if len(config.background) != 3:
            raise ValueError(f"background must be an RGB triple, got {config.background!r}")
        if not config.flow_depth_tolerance > 0:
            raise ValueError("flow_depth_tolerance must be > 0")
        self.config = config
        self.scene = sc.build_scene(
            model, config.camera, config.height, config.width, tuple(config.geom_groups)
        )
        self.rays = jnp.asarray(
            camera.pixel_rays(self.scene.fovy, config.height, config.width), jnp.float32
        )

    def pose(self, data) -> flow.Pose:
        cam = self.scene.camera_id
        return flow.Pose(data.cam_xpos[cam], data.cam_xmat[cam], data.geom_xpos, data.geom_xmat)

    def render(self, data) -> Frame:
        """One world's images from its `mjx.Data` (anything with the pose fields)."""
        scene, cfg = self.scene, self.config
        pose = self.pose(data)
        dirs = raycast.rotate(pose.cam_mat, self.rays)
        t, geom, normal = self._cast(scene.groups, pose, dirs)
        rgb = self._colour(data, pose, geom, pose.cam_pos + t[:, None] * dirs, dirs, normal)
        if scene.has_translucent:
            # One layer of alpha blending: the nearest opaque surface shows through.
            alpha = self._lookup(scene.rgba[:, 3], geom)
            t_back, g_back, n_back = self._cast(scene.opaque_groups(), pose, dirs)
            point = pose.cam_pos + t_back[:, None] * dirs
            behind = self._colour(data, pose, g_back, point, dirs, n_back)
            rgb = jnp.where(
                (alpha < 1.0)[:, None], alpha[:, None] * rgb + (1 - alpha[:, None]) * behind, rgb
            )
        hit = geom >= 0

        h, w = cfg.height, cfg.width
        return Frame(
            rgb=rgb.reshape(h, w, 3),
            depth=jnp.where(hit, t, scene.far).reshape(h, w),
            segmentation=geom.reshape(h, w).astype(jnp.int32),
        )

    def _cast(self, groups, pose: flow.Pose, dirs):
        """(depth, geom id, normal or None) of the nearest visible hit per ray; a miss (or a hit
        beyond the far plane) has id -1 and depth 0."""
        scene = self.scene
        out = raycast.cast(
            groups,
            pose.cam_pos,
            dirs,
            pose.geom_xpos,
            pose.geom_xmat,
            t_min=scene.near,
            normals=self.config.carry_surface,
        )
        t, geom = out[:2]
        hit = t <= scene.far
        normal = out[2] if self.config.carry_surface else None
        return jnp.where(hit, t, 0.0), jnp.where(hit, geom, -1), normal

    def _lookup(self, table, geom):
        if self.config.carry_surface:
            return raycast.lookup(table, geom)
        return jnp.asarray(table)[jnp.maximum(geom, 0)]

    def _colour(self, data, pose: flow.Pose, geom, point, dirs, normal=None):
        scene = self.scene
        if normal is None:
            normal = raycast.surface_normal(scene, geom, point, pose.geom_xpos, pose.geom_xmat)
        # Face the viewer (the inside of a solid, seen from inside, is lit like its outside).
        normal = jnp.where((raycast.dot3(normal, dirs) > 0)[..., None], -normal, normal)
        rgb = shading.shade(
            scene,
            self._lookup(scene.rgba[:, :3], geom),
            self._lookup(scene.emission, geom),
            point,
            normal,
            pose.cam_mat,
            data.xpos,
            data.xmat,
            pose.geom_xpos,
            pose.geom_xmat,
            self.config.shadows,
        )
        return jnp.where((geom >= 0)[:, None], rgb, jnp.asarray(self.config.background, rgb.dtype))

    def optical_flow(self, data0, data1, frame0: Frame, frame1: Frame):
        """Exact flow [H, W, 2] (pixels, x right, y down) and visibility mask [H, W], t to t+1.

        Reads only the frames' depth and segmentation (their rgb may be None)."""
        cfg = self.config
        return flow.exact_flow(
            self.rays,
            self.scene.fovy,
            cfg.height,
            cfg.width,
            frame0.depth,
            frame0.segmentation,
            frame1.depth,
            self.pose(data0),
            self.pose(data1),
            cfg.flow_depth_tolerance,
        )
