"""One command for the whole pipeline: `python train.py [--preset NAME] [--config.KEY=VALUE ...]`.

Examples:
  python train.py                                  # the `quick` preset, group task
  python train.py --preset cpu-smoke               # everything in seconds
  python train.py --config.env.num_people=6 --config.data.num_runs=200
"""

from __future__ import annotations

import sys

from mvt_jax import cli, pipeline


def main(argv: list[str] | None = None) -> int:
    args = cli.parse(argv, description=__doc__, presets=list(pipeline.PRESETS))
    try:
        cfg = pipeline.make_config(args.preset, args.overrides)
        folder = pipeline.open_run(cfg)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    pipeline.train(cfg, folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
