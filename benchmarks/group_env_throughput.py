"""Group-orientation environment throughput: env steps/s including 64x64 rendering.

  python benchmarks/group_env_throughput.py                          # GPU sizes
  python benchmarks/group_env_throughput.py --worlds 16 64 --steps 10  # CPU-sized check

For each number of worlds, one jitted program runs `--steps` env steps (random commands,
physics through mjx.step, conversation, rendering) in a lax.scan over vmapped worlds. Compile
time (lower + compile) and run time are reported apart; the run time is the median of `--reps`
calls, each ended by block_until_ready. The renderer alone (vmapped over the same worlds) is
timed the same way (a scan of `--steps` frames), so the cost of drawing is visible next to the
whole step.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from timing import Results, compile_timed, header, peak_memory_bytes, timed

from envs.group_orientation import GroupConfig, GroupOrientation


def measure(env: GroupOrientation, worlds: int, steps: int, reps: int) -> dict:
    cfg = env.config
    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    state = jax.jit(jax.vmap(env.reset))(keys)

    def rollout(state, key):
        # Every step's image is summed, as a policy would read it, so no frame can be skipped.
        def body(carry, key):
            state, total = carry
            action = jax.random.uniform(
                key, (worlds, 1), minval=-cfg.max_angular_speed, maxval=cfg.max_angular_speed
            )
            state = jax.vmap(env.step)(state, action)
            return (state, total + jnp.sum(state.obs["pixels/rgb"])), None

        carry = (state, jnp.zeros(()))
        return jax.lax.scan(body, carry, jax.random.split(key, steps))[0]

    compiled, compile_s = compile_timed(rollout, state, jax.random.PRNGKey(1))
    run_s = timed(compiled, state, jax.random.PRNGKey(1), reps=reps)

    # The renderer alone, amortised over the same number of frames: each frame turns every robot
    # a little so that nothing is loop-invariant; the sum over all pixels keeps every pixel live.
    world = state.pipeline_state

    def render_loop(world):
        def body(total, i):
            turned = world.replace(data=world.data.replace(qpos=world.data.qpos.at[:, 2].add(i)))
            return total + jnp.sum(jax.vmap(env.render)(turned)), None

        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(steps, dtype=jnp.float32) * 0.01)[0]

    render, render_compile_s = compile_timed(render_loop, world)
    render_s = timed(render, world, reps=reps)
    return {
        "worlds": worlds,
        "steps": steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": worlds * steps / run_s,
        "render_compile_s": render_compile_s,
        "render_images_per_s": worlds * steps / render_s,
        "peak_memory_bytes": peak_memory_bytes(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1024, 4096, 16384])
    parser.add_argument("--steps", type=int, default=100, help="env steps per timed call")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--num-people", type=int, default=4)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    cfg = dataclasses.replace(GroupConfig(), image_size=args.image_size, num_people=args.num_people)
    env = GroupOrientation(cfg)
    head = header("group_env_throughput", image_size=args.image_size, num_people=args.num_people)
    results = Results(args.json, head)
    for worlds in args.worlds:
        row = measure(env, worlds, args.steps, args.reps)
        results.add(row)
        print(
            f"worlds {worlds:>6}: {row['env_steps_per_s']:>12,.0f} env steps/s "
            f"(run {row['run_s'] * 1e3:.1f} ms / {args.steps} steps, "
            f"compile {row['compile_s']:.1f} s)"
            f" | render alone {row['render_images_per_s']:>12,.0f} images/s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
