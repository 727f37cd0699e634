"""Where the ray-cast renderer's time goes: each stage timed alone on the same batched worlds.

  python benchmarks/render_stages.py --worlds 4096 --size 64
  python benchmarks/render_stages.py --worlds 8 --size 32 --frames 2   # CPU-sized check

Stages (each a lax.scan of `--frames` frames, compile and run time apart, like
render_throughput.py): `depth` (nearest distance only), `cast` (nearest hit per pixel: depth
and segmentation), `cast+normals` (the cast and the hit geom's surface normal, no shading),
`render` (cast + normals + shading: RGB, depth, segmentation), `render+flow`
(two renders and the flow); and `cast+normals-carried` / `render-carried`, the same with the
normal carried through the cast and the colours looked up by selects
(`RenderConfig.carry_surface`), against the per-pixel gathers after the cast.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
from render_throughput import CAMERAS, _nudged, batched_data
from timing import Results, compile_timed, header, timed

from envs.primitives import primitives_xml
from mvt_jax.render import RenderConfig, Renderer, raycast
from mvt_jax.render.renderer import scene_poses


def stages(renderer: Renderer, carried: Renderer):
    scene = renderer.scene

    def cast(poses):
        dirs = raycast.rotate(poses.cam_xmat[scene.camera_id], renderer.rays)
        t, g = raycast.cast(
            scene.groups, poses.cam_xpos[scene.camera_id], dirs, poses.geom_xpos, poses.geom_xmat
        )
        return jnp.sum(jnp.where(g >= 0, t, 0.0)) + jnp.sum(g).astype(jnp.float32)

    def depth_only(poses):  # nearest distance alone: what the geom-id bookkeeping costs
        dirs = raycast.rotate(poses.cam_xmat[scene.camera_id], renderer.rays)
        t, _ = raycast.cast(
            scene.groups, poses.cam_xpos[scene.camera_id], dirs, poses.geom_xpos, poses.geom_xmat
        )
        return jnp.sum(jnp.where(jnp.isinf(t), 0.0, t))

    def normals(poses):  # cast + the winning geom's surface normal, no shading
        cam_pos = poses.cam_xpos[scene.camera_id]
        dirs = raycast.rotate(poses.cam_xmat[scene.camera_id], renderer.rays)
        t, g = raycast.cast(scene.groups, cam_pos, dirs, poses.geom_xpos, poses.geom_xmat)
        t = jnp.where(g >= 0, t, 0.0)
        point = cam_pos + t[:, None] * dirs
        n = raycast.surface_normal(scene, g, point, poses.geom_xpos, poses.geom_xmat)
        return jnp.sum(n) + jnp.sum(t) + jnp.sum(g).astype(jnp.float32)

    def normals_carried(poses):
        cam_pos = poses.cam_xpos[scene.camera_id]
        dirs = raycast.rotate(poses.cam_xmat[scene.camera_id], renderer.rays)
        t, g, n = raycast.cast(
            scene.groups, cam_pos, dirs, poses.geom_xpos, poses.geom_xmat, normals=True
        )
        return jnp.sum(n) + jnp.sum(jnp.where(g >= 0, t, 0.0)) + jnp.sum(g).astype(jnp.float32)

    def render_with(r: Renderer):
        def render(poses):
            f = r.render(poses)
            return jnp.sum(f.rgb) + jnp.sum(f.depth) + jnp.sum(f.segmentation).astype(jnp.float32)

        return render

    def render_flow(poses):
        moved = poses._replace(geom_xpos=poses.geom_xpos + 1e-3)
        f0, f1 = renderer.render(poses), renderer.render(moved)
        flow, mask = renderer.optical_flow(poses, moved, f0, f1)
        return jnp.sum(flow) + jnp.sum(mask).astype(jnp.float32) + jnp.sum(f0.rgb)

    return {
        "depth": depth_only,
        "cast": cast,
        "cast+normals": normals,
        "cast+normals-carried": normals_carried,
        "render": render_with(renderer),
        "render-carried": render_with(carried),
        "render+flow": render_flow,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=4096)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--stages", nargs="+", help="a subset of the stages (default: all)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    model = mujoco.MjModel.from_xml_string(primitives_xml(numslices=28))
    cfg = RenderConfig(camera=CAMERAS["primitives"], height=args.size, width=args.size)
    renderer = Renderer(model, cfg)
    carried = Renderer(model, dataclasses.replace(cfg, carry_surface=True))
    named = stages(renderer, carried)
    unknown = sorted(set(args.stages or ()) - set(named))
    if unknown:  # before anything is compiled
        parser.error(f"unknown stages {unknown}; choose from {list(named)}")
    data = batched_data(model, args.worlds)
    head = header("render_stages", worlds=args.worlds, size=args.size, frames=args.frames)
    results = Results(args.json, head)
    for name, fn in named.items():
        if args.stages and name not in args.stages:
            continue

        def loop(data, fn=fn):
            def body(total, i):
                return total + jnp.sum(jax.vmap(fn)(scene_poses(_nudged(data, i)))), None

            return jax.lax.scan(body, jnp.zeros(()), jnp.arange(args.frames, dtype=jnp.float32))[0]

        compiled, compile_s = compile_timed(loop, data)
        run_s = timed(compiled, data, reps=args.reps)
        row = {
            "stage": name,
            "compile_s": compile_s,
            "run_s": run_s,
            "images_per_s": args.worlds * args.frames / run_s,
        }
        results.add(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
