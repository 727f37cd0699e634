"""Score policies by cumulative reward in closed loop, as Ma's report does.

  python eval.py runs/RUN                          # every trained policy of a run, and a GIF
  python eval.py runs/peg-RUN --runs 256           # a peg run: insertion success per policy
  python eval.py --task group --policy perfect --runs 5 --steps 1000
  python eval.py --task group --policy random --json random.json
  python eval.py --task group --policy runs/RUN/checkpoints/vae1 --policy runs/RUN/checkpoints/cnn

Each policy runs `--runs` independent episodes of `--steps` steps; the table shows every run's
cumulative reward, the median and the ratio to the perfect policy, which is measured in the same
call. A policy that is not `perfect` or `random` is a checkpoint folder written by train.py.
For a peg run (`train.py --config.task=peg`), every PPO policy of the run is scored by insertion
success over --runs episodes of --steps control steps (default: the run's eval settings) beside
the scripted heuristic and random actions, on the same worlds.
Environment settings take --config.env.KEY=VALUE overrides (same keys as train.py); evaluate a
checkpoint with the preset (or image size) it was trained with.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax

from envs.group_orientation import GroupOrientation
from mvt_jax import cli, evaluate, files, group_study, peg_pipeline, pipeline, run_folder, viz

BUILTIN_POLICIES = {"perfect": evaluate.perfect_policy, "random": evaluate.uniform_random_policy}


def _arguments(parser) -> None:
    parser.add_argument("run_dir", nargs="?", type=Path, help="a run folder written by train.py")
    parser.add_argument("--gif-steps", type=int, default=200, help="length of the run's GIF")
    parser.add_argument("--task", default="group", choices=pipeline.TASKS)
    parser.add_argument(
        "--policy", action="append", help="perfect, random or a checkpoint folder (repeatable)"
    )
    parser.add_argument("--runs", type=int, default=None, help="runs (peg: episodes); group: 5")
    parser.add_argument("--steps", type=int, default=None, help="steps per run; group: 1000")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the table as JSON here")


def main(argv: list[str] | None = None) -> int:
    args = cli.parse(argv, __doc__, list(pipeline.PRESETS), add_arguments=_arguments)
    opts = args.rest
    if opts.run_dir is not None:
        return evaluate_run(opts)
    opts.runs = 5 if opts.runs is None else opts.runs
    opts.steps = 1000 if opts.steps is None else opts.steps
    names = opts.policy or ["perfect", "random"]
    try:
        cfg = pipeline.make_config(args.preset, args.overrides)
        if opts.runs < 1 or opts.steps < 1:
            raise ValueError(f"--runs and --steps must be >= 1, got {opts.runs} and {opts.steps}")
        policies = {}
        for name in ["perfect", *[n for n in names if n != "perfect"]]:
            if name in BUILTIN_POLICIES:
                policies[name] = BUILTIN_POLICIES[name](cfg.env)
            elif Path(name, "model.json").exists():
                trained_on = json.loads(Path(name, "model.json").read_text())["image_shape"]
                size = cfg.env.image_size
                if list(trained_on) != [size, size]:
                    raise ValueError(
                        f"{name} was trained on {trained_on[0]}x{trained_on[1]} images but the env "
                        f"renders {size}x{size}: pass the preset it was trained with or "
                        f"--config.env.image_size={trained_on[0]}"
                    )
                policies[Path(name).name] = group_study.checkpoint_policy(name)[1]
            else:
                raise ValueError(
                    f"unknown policy {name!r}: give perfect, random or a checkpoint folder "
                    "(one with a model.json)"
                )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    env = GroupOrientation(cfg.env)
    start = time.perf_counter()
    eval_cfg = evaluate.EvalConfig(runs=opts.runs, steps=opts.steps)
    # The perfect policy is always the reference, measured in the same call on the same worlds.
    returns = evaluate.score_policies(env, policies, eval_cfg, opts.seed)
    print(
        f"[eval] {len(policies)} policies x {opts.runs} runs x {opts.steps} steps in "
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
        files.write_json(opts.json, payload)
    return 0


def evaluate_run(opts) -> int:
    """The results table of a run folder, baselines measured in the same call, and a GIF of its
    best trained policy made from the environment's own frames."""
    try:
        if opts.policy:
            raise ValueError("give a run folder or --policy, not both")
        cfg, checkpoints, policies = pipeline.load_run(opts.run_dir)
        if isinstance(cfg, peg_pipeline.PegTrainConfig):
            opts.runs = cfg.eval.episodes if opts.runs is None else opts.runs
            opts.steps = cfg.eval.steps if opts.steps is None else opts.steps
        opts.runs = 5 if opts.runs is None else opts.runs
        opts.steps = 1000 if opts.steps is None else opts.steps
        if opts.runs < 1 or opts.steps < 1 or opts.gif_steps < 1:
            raise ValueError("--runs, --steps and --gif-steps must be >= 1")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if isinstance(cfg, peg_pipeline.PegTrainConfig):
        return evaluate_peg_run(opts, cfg, checkpoints, policies)
    if not checkpoints and not policies:
        print(f"[eval] {opts.run_dir} has no trained policy yet; scoring the baselines only")
    eval_cfg = evaluate.EvalConfig(runs=opts.runs, steps=opts.steps)
    env = GroupOrientation(cfg.env)
    scored = pipeline.run_policies(cfg, env, checkpoints, policies)
    rows = pipeline.score_run(cfg, checkpoints, policies, eval_cfg, env, scored)
    print(evaluate.format_table(rows, opts.steps))
    trained = [r for r in rows if r["policy"] not in BUILTIN_POLICIES]
    best = max(trained, key=lambda r: r["median"])["policy"] if trained else "perfect"
    key = jax.random.PRNGKey(opts.seed)
    policy = scored[best]
    frames = evaluate.rollout_frames(env, lambda s, k: policy(s.obs, k), key, opts.gif_steps)
    return _save_run_outputs(opts, best, frames, rows)


def evaluate_peg_run(opts, cfg, representations: dict[str, Path], policies: dict[str, Path]) -> int:
    """Insertion success of a peg run's PPO policies beside the heuristic and random actions,
    and a GIF of the most successful one from the env's own rendered frames."""
    eval_cfg = peg_pipeline.PegEvalConfig(episodes=opts.runs, steps=opts.steps)
    rows = peg_pipeline.stage_evaluate(Path(opts.run_dir), cfg, policies, eval_cfg)
    print(
        peg_pipeline.markdown_tables(
            peg_pipeline.representation_rows(representations), rows, eval_cfg
        )
    )
    best = max(rows, key=lambda r: (r["policy"] in policies, r["success_at_end"]))["policy"]
    env = peg_pipeline.acting_env(cfg, eval_cfg.steps)
    scored = peg_pipeline.run_policies(cfg, env, Path(opts.run_dir), policies)
    frames = evaluate.rollout_frames(
        env, scored[best], jax.random.PRNGKey(opts.seed), min(opts.gif_steps, opts.steps)
    )
    return _save_run_outputs(opts, best, frames, rows)


def _save_run_outputs(opts, best: str, frames, rows: list[dict]) -> int:
    """The GIF of policy `best` into the run's figures/ and report.md, and the rows to --json
    if given."""
    gif = viz.save_gif(frames, Path(opts.run_dir) / "figures" / f"rollout-{best}.gif")
    report = run_folder.show_rollouts_in_report(opts.run_dir)
    print(f"[eval] wrote {gif}" + (f" and showed it in {report}" if report else ""))
    if opts.json:
        opts.json.parent.mkdir(parents=True, exist_ok=True)
        files.write_json(opts.json, {"run": str(opts.run_dir), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
