"""Success rate of the scripted peg-insertion heuristic (is the task solvable? is the data good?).

  python benchmarks/peg_heuristic_success.py --shapes square hexagon --worlds 64 --steps 60

One jitted lax.scan of `--steps` control steps over `--worlds` vmapped episodes per shape
(images off; exact hole knowledge, optional `--aim-error` in metres). Reports the fraction of
episodes inserted at the last step, ever inserted, and the median first-success step.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from timing import header, write_json

from envs.peg_insertion import PegConfig, PegInsertion, heuristic_action


def success(env: PegInsertion, worlds: int, steps: int, aim_error: float, seed: int) -> dict:
    aim = jnp.array([aim_error, 0.0])

    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, worlds))

        def body(state, _):
            action = jax.vmap(lambda s: heuristic_action(env, s, aim))(state)
            state = jax.vmap(env.step)(state, action)
            return state, state.metrics["success"]

        return jax.lax.scan(body, state, None, length=steps)[1]

    done = np.asarray(jax.jit(run)(jax.random.PRNGKey(seed))) > 0  # [steps, worlds]
    ever = done.any(0)
    first = np.argmax(done, 0)[ever] + 1
    return {
        "success_at_end": float(done[-1].mean()),
        "ever_inserted": float(ever.mean()),
        "median_first_success_step": float(np.median(first)) if ever.any() else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["square"])
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--aim-error", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=123)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    head = header("peg_heuristic_success", worlds=args.worlds, steps=args.steps)
    print(json.dumps(head), flush=True)
    rows = []
    for shape in args.shapes:
        env = PegInsertion(PegConfig(peg_shape=shape, image_size=0))
        row = {"shape": shape, **success(env, args.worlds, args.steps, args.aim_error, args.seed)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    write_json(args.json, head, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
