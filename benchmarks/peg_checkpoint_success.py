"""Insertion success of every saved PPO checkpoint of a peg run, beside brax's eval reward.

  python benchmarks/peg_checkpoint_success.py RUN_DIR [--policy ppo-latent-full]
      [--min-step 0] [--episodes 32] [--steps 100] [--json PATH]

PPO on the peg task can peak and then fall (RESULTS.md): this scores each checkpoint brax saved
(`ppo.checkpoints`, across resumed runs) as the pipeline's evaluation scores a policy
(mvt_jax.tasks.peg.success_rates: the same worlds for every checkpoint, one compiled program), next
to the eval reward brax logged for it, so one can see where to stop and whether brax's reward
ranks the checkpoints as the success rate does. A run stopped before PPO saved its policy is
scored too (its network rebuilt from the run's config). Nothing is written into the run folder,
except that one written before the task registry is first brought to today's layout, as eval.py
does (mvt_jax.runner.load_run).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from timing import Results, header

from envs.peg_insertion import heuristic_action
from mvt_jax import runner
from mvt_jax.policy import ppo
from mvt_jax.tasks import peg


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--policy", help="the run's PPO policy (default: its first)")
    parser.add_argument("--min-step", type=int, default=0, help="skip earlier checkpoints")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    task, run, representations, _ = runner.load_run(args.run_dir)
    if task is not peg.TASK:
        parser.error(f"{args.run_dir} is a run of the {task.name} task, not the peg task")
    cfg = run.cfg
    names = peg.policy_names(cfg)
    trained = [n for n in names if ppo.checkpoints(run.policy_folder(n))]  # finished or not
    name = args.policy or next(iter(trained), None)
    if name not in trained:
        parser.error(f"{args.run_dir} has no PPO checkpoints of {name!r}; it has {trained}")
    ppo_dir = run.policy_folder(name).resolve()
    found = [(s, p) for s, p in ppo.checkpoints(ppo_dir) if s >= args.min_step]
    if not found:
        parser.error(f"no checkpoints at or after step {args.min_step} in {ppo_dir}")
    rewards = ppo.eval_rewards(ppo_dir)
    env = peg.acting_env(cfg, args.steps)
    wrapped = peg.TASK.policy_env(cfg, name, representations, env)
    results = Results(
        args.json, header("peg_checkpoint_success", run_dir=str(args.run_dir), policy=name)
    )
    scored = {"heuristic": lambda state, key: heuristic_action(env, state)}
    run_cfg = peg.policy_ppo_config(cfg, name)
    for step, path in found:  # the run's policy network with each checkpoint's params
        act = ppo.load_checkpoint_policy(path, run_cfg, wrapped)[0]
        scored[str(step)] = lambda state, key, act=act: act(wrapped.observe(state.obs), key)
    rates = peg.success_rates(env, scored, args.episodes, args.steps, cfg.seed + 1)
    for key, rate in rates.items():
        step = None if key == "heuristic" else int(key)
        row = {"checkpoint_step": step, "brax_eval_reward": rewards.get(step), **rate}
        results.add(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
