"""One command for the whole pipeline: `python train.py [--preset NAME] [--config.KEY=VALUE ...]`.

Examples:
  python train.py                                  # the `quick` preset, group task
  python train.py --preset cpu-smoke               # the whole pipeline in about a minute
  python train.py --preset gpu                     # the group task at GPU scale
  python train.py --config.task=peg --preset gpu   # peg insertion with vision and touch
  python train.py --config.run_dir=runs/my-run     # reopen it to resume or reuse its stages
  python train.py --config.env.num_people=6 --config.data.num_runs=200
  python train.py --stop-after collect              # then, sharing one run folder:
  python train.py --models vae1,cnn & python train.py --models vae2 & ...; python train.py

The tasks are those of mvt_jax.tasks.TASKS (`--config.task=NAME`; group by default).
"""

from __future__ import annotations

import shlex
import sys
import time

STARTED = time.perf_counter()  # before the imports: jax, brax and mujoco take seconds to load

from mvt_jax import cli, runner  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    args = cli.parse(argv, description=__doc__, add_arguments=_add_arguments)
    only = tuple(m for m in args.rest.models.split(",") if m) if args.rest.models else None
    try:
        cfg = runner.make_config(args.preset, args.overrides)
        runner.check_only(cfg, only)
        folder = runner.open_run(cfg)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        runner.train(cfg, folder, stop_after=args.rest.stop_after, only=only)
    except KeyboardInterrupt:
        given = sys.argv[1:] if argv is None else list(argv)
        again = given if cfg.run_dir else [*given, f"--config.run_dir={folder}"]
        print(
            f"\n[train] interrupted: finished stages and checkpoints are kept in {folder}; "
            f"resume with\n  python train.py {shlex.join(again)}",
            file=sys.stderr,
        )
        return 130  # the shell's code for a process ended by Ctrl-C
    print(f"[train] {time.perf_counter() - STARTED:.1f} s since the process started")
    return 0


def _add_arguments(parser) -> None:
    parser.add_argument(
        "--stop-after",
        choices=runner.STAGES,
        default="evaluate",
        help="last stage to run (finished stages are reused when the run folder is reopened)",
    )
    parser.add_argument(
        "--models",
        default="",
        help="comma-separated subset of the task's representations (the group study's models, "
        "the peg task's representations) to train in this process, for parallel processes "
        "sharing one --config.run_dir; the later stages need every one of them",
    )


if __name__ == "__main__":
    sys.exit(main())
