"""Score policies by cumulative reward in closed loop, as Ma's report does.

  python eval.py --task group --policy perfect --runs 5 --steps 1000
  python eval.py --task group --policy random --json random.json

Each policy runs `--runs` independent episodes of `--steps` steps; the table shows every run's
cumulative reward, the median and the ratio to the perfect policy, which is measured in the same
call. Environment settings take --config.env.KEY=VALUE overrides (same keys as train.py).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax

from envs.group_orientation import GroupOrientation
from mvt_jax import cli, evaluate, pipeline

BUILTIN_POLICIES = {"perfect": evaluate.perfect_policy, "random": evaluate.uniform_random_policy}


def _arguments(parser) -> None:
    parser.add_argument("--task", default="group", choices=pipeline.TASKS)
    parser.add_argument(
        "--policy", action="append", help="perfect, random (repeatable); default: both"
    )
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the table as JSON here")


def main(argv: list[str] | None = None) -> int:
    args = cli.parse(argv, __doc__, list(pipeline.PRESETS), add_arguments=_arguments)
    opts = args.rest
    names = opts.policy or ["perfect", "random"]
    try:
        cfg = pipeline.make_config(args.preset, args.overrides)
        unknown = [n for n in names if n not in BUILTIN_POLICIES]
        if unknown:
            raise ValueError(
                f"unknown policy {unknown[0]!r}: choose from {list(BUILTIN_POLICIES)} "
                "(checkpoints of trained models are not supported yet)"
            )
        if opts.runs < 1 or opts.steps < 1:
            raise ValueError(f"--runs and --steps must be >= 1, got {opts.runs} and {opts.steps}")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    env = GroupOrientation(cfg.env)
    if "perfect" not in names:
        names = ["perfect", *names]  # the reference is always measured in the same run
    returns = {}
    for i, name in enumerate(names):
        start = time.perf_counter()
        policy = BUILTIN_POLICIES[name](cfg.env)
        key = jax.random.fold_in(jax.random.PRNGKey(opts.seed), i)
        returns[name] = evaluate.cumulative_rewards(env, policy, key, opts.runs, opts.steps)
        print(
            f"[eval] {name}: {opts.runs} runs x {opts.steps} steps in "
            f"{time.perf_counter() - start:.1f} s (compile included)",
            file=sys.stderr,
        )
    rows = evaluate.score_table(returns)
    print(evaluate.format_table(rows, opts.steps))
    if opts.json:
        payload = {
            "task": opts.task,
            "runs": opts.runs,
            "steps": opts.steps,
            "seed": opts.seed,
            "env": cfg.env.__class__.__name__,
            "rows": rows,
        }
        opts.json.parent.mkdir(parents=True, exist_ok=True)
        opts.json.write_text(json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
