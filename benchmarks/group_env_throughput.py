"""Group-orientation environment throughput: env steps/s, physics only, with 64x64 rendering,
and with the frozen encoder.

  python benchmarks/group_env_throughput.py                          # GPU sizes
  python benchmarks/group_env_throughput.py --worlds 16 64 --steps 10  # CPU-sized check

For each number of worlds, one jitted program runs `--steps` steps (random commands) in a
lax.scan over vmapped worlds, for three things: MuJoCo's physics alone (`mjx.step`), the env step
(physics, conversation, rendering: what data collection steps) and the env as latent PPO steps it
(the env step, then the frozen encoder of the `gpu` preset's VAE on the image; fresh parameters,
the same compute as trained ones; `--no-encoder` skips it). The env step is timed a second way,
each image summed but not carried in the scan's state (`uncarried_*`), to show what holding every
world's image in the loop's state costs at large worlds. What each step produces is summed
inside the scan, so nothing can be skipped. Compile time (lower + compile) and run time are
reported apart; the run time is the median of `--reps` calls, each ended by block_until_ready.
The renderer alone (vmapped over the same worlds) is timed the same way (a scan of `--steps`
frames), so the cost of drawing is visible next to the whole step.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx
from timing import (
    Results,
    compile_timed,
    header,
    peak_memory_bytes,
    program_memory_bytes,
    timed,
)

from envs.group_orientation import GroupConfig, GroupOrientation
from mvt_jax.policy.observation import PolicyObservation
from mvt_jax.tasks import group, group_study


def scan_rate(step, observe, state, worlds: int, max_speed: float, steps: int, reps: int):
    """(compile s, run s, program memory bytes) of `steps` calls of step(state, commands
    [worlds, 1]) in one jitted lax.scan, observe(state) -> scalar summed each step."""

    def rollout(state, key):
        def body(carry, key):
            state, total = carry
            action = jax.random.uniform(key, (worlds, 1), minval=-max_speed, maxval=max_speed)
            state = step(state, action)
            return (state, total + observe(state)), None

        carry = (state, jnp.zeros(()))
        return jax.lax.scan(body, carry, jax.random.split(key, steps))[0]

    compiled, compile_s = compile_timed(rollout, state, jax.random.PRNGKey(1))
    memory = program_memory_bytes(compiled)
    return compile_s, timed(compiled, state, jax.random.PRNGKey(1), reps=reps), memory


def latent_env(env: GroupOrientation, action_scale: float = 1.0, seed: int = 0):
    """The env as latent PPO steps it: obs['state'] = the mean of q(z | image) of the `gpu`
    preset's VAE (fresh parameters); ppo_throughput.py trains on it too."""
    shape = (env.config.image_size, env.config.image_size)
    model = group_study.build_model("vae1", group.PRESETS["gpu"]().study, shape)
    encode = group_study.vae_encoder(model, group_study.init_params(model, shape, seed))
    return PolicyObservation(env, "latent", encode, action_scale=action_scale)


def measure(env: GroupOrientation, worlds: int, steps: int, reps: int, encoder: bool) -> dict:
    cfg = env.config
    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    state = jax.jit(jax.vmap(env.reset))(keys)
    rate = dict(worlds=worlds, max_speed=cfg.max_angular_speed, steps=steps, reps=reps)

    # Physics alone: the env's command as a velocity actuator's control, mjx.step, nothing else.
    def physics(data, action):
        return mjx.step(env.mjx_model, data.replace(ctrl=action / cfg.control_dt))

    physics_compile_s, physics_s, physics_memory = scan_rate(
        jax.vmap(physics), lambda d: jnp.sum(d.qpos), state.pipeline_state.data, **rate
    )
    # Every step's image is summed, as a policy would read it, so no frame can be skipped.
    compile_s, run_s, memory = scan_rate(
        jax.vmap(env.step), lambda s: jnp.sum(s.obs["pixels/rgb"]), state, **rate
    )

    # The same step with every image summed but not carried in the scan's state: a test of why
    # the rendered scan slows at 65,536 worlds, since its state holds the images. On an H200
    # (RESULTS.md, 2026-12-24) it recovers only 0.92M -> 1.23M of the encoder variant's 2.69M.
    def uncarried_step(state, action):
        state = jax.vmap(env.step)(state, action)
        rgb = state.obs["pixels/rgb"]
        return state.replace(obs={"rgb_sum": jnp.sum(rgb.reshape(worlds, -1), axis=1)})

    uncarried_compile_s, uncarried_s, uncarried_memory = scan_rate(
        uncarried_step,
        lambda s: jnp.sum(s.obs["rgb_sum"]),
        state.replace(obs={"rgb_sum": jnp.zeros(worlds)}),
        **rate,
    )
    row = {
        "worlds": worlds,
        "steps": steps,
        "physics_compile_s": physics_compile_s,
        "physics_steps_per_s": worlds * steps / physics_s,
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": worlds * steps / run_s,
        # each scan's own memory: the rendered env's state carries every world's image
        "physics_program_memory_bytes": physics_memory,
        "program_memory_bytes": memory,
        "uncarried_compile_s": uncarried_compile_s,
        "uncarried_env_steps_per_s": worlds * steps / uncarried_s,
        "uncarried_program_memory_bytes": uncarried_memory,
    }
    if encoder:
        wrapped = latent_env(env)
        latent_state = jax.jit(jax.vmap(wrapped.reset))(keys)
        latent_compile_s, latent_s, latent_memory = scan_rate(
            jax.vmap(wrapped.step), lambda s: jnp.sum(s.obs["state"]), latent_state, **rate
        )
        row.update(
            latent_compile_s=latent_compile_s,
            latent_env_steps_per_s=worlds * steps / latent_s,
            latent_program_memory_bytes=latent_memory,
        )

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
    row.update(
        render_compile_s=render_compile_s,
        render_images_per_s=worlds * steps / render_s,
        peak_memory_bytes=peak_memory_bytes(),
    )
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1024, 4096, 16384])
    parser.add_argument("--steps", type=int, default=100, help="env steps per timed call")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--num-people", type=int, default=4)
    parser.add_argument(
        "--no-encoder",
        dest="encoder",
        action="store_false",
        help="skip the env + frozen encoder rows (what latent PPO steps)",
    )
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    cfg = dataclasses.replace(GroupConfig(), image_size=args.image_size, num_people=args.num_people)
    env = GroupOrientation(cfg)
    head = header("group_env_throughput", image_size=args.image_size, num_people=args.num_people)
    results = Results(args.json, head)
    for worlds in args.worlds:
        row = measure(env, worlds, args.steps, args.reps, args.encoder)
        results.add(row)
        latent = row.get("latent_env_steps_per_s")
        print(
            f"worlds {worlds:>6}: physics {row['physics_steps_per_s']:>12,.0f} steps/s"
            f" | env {row['env_steps_per_s']:>12,.0f} env steps/s "
            f"(run {row['run_s'] * 1e3:.1f} ms / {args.steps} steps, "
            f"compile {row['compile_s']:.1f} s)"
            f" | images not carried {row['uncarried_env_steps_per_s']:>12,.0f}"
            + (f" | + encoder {latent:>12,.0f}" if latent else "")
            + f" | render alone {row['render_images_per_s']:>12,.0f} images/s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
