"""Where does the group env's compile time go? Lowering and XLA compile timed apart, per piece.

  python benchmarks/group_compile_probe.py [--worlds 1024] [--image-size 64] [--json PATH]

Pieces, each jitted over vmapped worlds, after a trivial matmul that absorbs the process's
one-time start-up (on an H200 the first compile of a process took 53-88 s, later ones 5-8 s):
`mjx.step` alone, the conversation's advance, the top-down render (as the env draws it, and
composited by each raster2d.composite method), one whole env step, and a 100-step lax.scan of env
steps (what collection and the throughput benchmark compile). Run it with different XLA_FLAGS to
compare. Written after the whole-scan compile exceeded 150 s on an H100 (7 s on a 2-core CPU;
RESULTS.md, 2026-12-14); the render was the slow piece (59 s, RESULTS.md, 2026-12-14).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import mvt_jax  # noqa: F401  (imports mujoco.mjx without its Warp notice)

# isort: split
import jax
import jax.numpy as jnp
from mujoco import mjx
from timing import Results, header

from envs import conversation as conv
from envs.group_orientation import GroupConfig, GroupOrientation
from mvt_jax.render import raster2d


def lower_and_compile(fn, *args) -> dict:
    """Lowering and compile time, HLO size, and the run time of one warm call."""
    start = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    lowered_at = time.perf_counter()
    compiled = lowered.compile()
    done = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    run_start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    return {
        "lower_s": lowered_at - start,
        "compile_s": done - lowered_at,
        "run_s": time.perf_counter() - run_start,
        "hlo_chars": len(lowered.as_text()),
    }


def env_with(cfg: GroupConfig, composite: str) -> GroupOrientation:
    """The env whose render composites by `composite` (the same image, another program)."""
    return GroupOrientation(dataclasses.replace(cfg, render_composite=composite))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=1024)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--scan-steps", type=int, default=100)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    cfg = GroupConfig(image_size=args.image_size)
    env = GroupOrientation(cfg)
    # A trivial program first: what the process pays once (backend start-up, the first kernel
    # compiles) lands here instead of in the env's reset or the first real piece.
    first = {
        "piece": "trivial_matmul_first",
        **lower_and_compile(lambda x: jnp.sum(x @ x), jnp.ones((128, 128))),
    }
    start = time.perf_counter()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.worlds))
    jax.block_until_ready(state)
    reset = {"piece": "reset (compile and run)", "compile_s": time.perf_counter() - start}
    world = state.pipeline_state
    actions = jnp.zeros((args.worlds, 1))
    keys = jax.random.split(jax.random.PRNGKey(1), args.worlds)

    def advance(keys, world):
        people = world.data.mocap_pos[:, :, :2]
        return jax.vmap(
            lambda k, c, p: conv.advance(k, cfg.conversation, c, p, jnp.zeros(2), cfg.ospace_radius)
        )(keys, world.conversation, people)

    def rollout(state):
        def body(state, _):
            state = jax.vmap(env.step)(state, actions)
            return state, jnp.sum(state.obs["pixels/rgb"])

        return jax.lax.scan(body, state, None, length=args.scan_steps)[1]

    pieces = {
        "mjx_step": (jax.vmap(lambda d: mjx.step(env.mjx_model, d)), world.data),
        "conversation_advance": (advance, keys, world),
        "render": (jax.vmap(env.render), world),
        **{
            f"render_{method}": (jax.vmap(env_with(cfg, method).render), world)
            for method in raster2d.COMPOSITE_METHODS
        },
        "env_step": (jax.vmap(env.step), state, actions),
        f"scan_{args.scan_steps}_env_steps": (rollout, state),
    }
    head = header("group_compile_probe", worlds=args.worlds, image_size=args.image_size)
    results = Results(args.json, head)
    results.add(first)
    results.add(reset)
    for name, (fn, *fn_args) in pieces.items():
        row = {"piece": name, **lower_and_compile(fn, *fn_args)}
        results.add(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
