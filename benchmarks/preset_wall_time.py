"""End-to-end wall time of `train.py` presets, cold and warm, with each stage's time and the scores.

  python benchmarks/preset_wall_time.py --tasks group peg --preset gpu        # the issues' goals
  python benchmarks/preset_wall_time.py --tasks group --preset cpu-smoke --no-warm   # CPU check

Each (task, preset) runs `python train.py --preset P --config.task=T --config.run_dir=NEW` as its
own process, first with an empty persistent compilation cache (`MVT_JAX_CACHE`, cold: what a
fresh machine pays), then, unless --no-warm, again into another new run folder with the cache
the first run filled (warm: what a second run pays; the stages still run, nothing is reused but
compiled programs). A row per run: the process's wall time (imports included), each stage's
seconds from the run's `metrics.jsonl` timing record (compiles included), and the run's
evaluation from `eval.json` (group: each policy's ratio to perfect; peg: each policy's share
inserted at the end). `--extra` passes more train.py arguments (one string, e.g.
"--config.ppo.num_timesteps=1000000", or "--stop-after pretrain" to time the stages up to one:
such a row has no scores). A run that fails is a row with its exit status and the
tail of its output. `--workdir DIR` keeps the run folders (DIR/<task>-cold, -warm) and caches.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from timing import Results, header

from mvt_jax import files

ROOT = Path(__file__).resolve().parents[1]


def scores(run_dir: Path) -> dict[str, float]:
    """{policy: ratio to perfect (group) or share inserted at the end (peg)} of a finished run;
    {} for a run stopped before its evaluation (`--extra "--stop-after pretrain"`)."""
    if not (run_dir / "eval.json").exists():
        return {}
    rows = json.loads((run_dir / "eval.json").read_text())["rows"]
    key = "ratio_to_perfect" if "ratio_to_perfect" in rows[0] else "success_at_end"
    return {f"score/{r['policy']}": r[key] for r in rows}


def stage_seconds(run_dir: Path) -> dict[str, float]:
    """The run's own per-stage timing record (train.py logs one at the end of every call)."""
    timing = {}
    for record in files.read_jsonl(run_dir / "metrics.jsonl"):
        if record.get("stage") == "timing":
            timing = {k: v for k, v in record.items() if k.startswith("seconds/")}
    return timing


def run_preset(task: str, preset: str, extra: list[str], run_dir: Path, cache: Path, timeout):
    cmd = [sys.executable, "train.py", "--preset", preset, f"--config.task={task}"]
    cmd += [f"--config.run_dir={run_dir}", *extra]
    env = dict(os.environ, MVT_JAX_CACHE=str(cache))
    start = time.perf_counter()
    try:
        done = subprocess.run(
            cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    wall = time.perf_counter() - start
    if done.returncode != 0:
        tail = (done.stdout + done.stderr).strip().splitlines()[-5:]
        return {"wall_s": wall, "error": f"exit {done.returncode}: " + " | ".join(tail)}
    return {"wall_s": wall, "error": None, **stage_seconds(run_dir), **scores(run_dir)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["group", "peg"], choices=["group", "peg"])
    parser.add_argument("--preset", default="gpu")
    parser.add_argument("--extra", default="", help="more train.py arguments, one string")
    parser.add_argument("--no-warm", action="store_true", help="the cold run only")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    parser.add_argument(
        "--workdir", type=Path, help="keep the run folders and caches here (default: a temp dir)"
    )
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    extra = shlex.split(args.extra)
    earlier = [*args.workdir.glob("*-cold"), *args.workdir.glob("cache-*")] if args.workdir else []
    if earlier:  # a cold run must start from nothing
        parser.error(f"{args.workdir} holds earlier runs; give a new --workdir")
    head = header("preset_wall_time", preset=args.preset, extra=args.extra)
    results = Results(args.json, head)
    keep = args.workdir is not None
    with contextlib.nullcontext(args.workdir) if keep else tempfile.TemporaryDirectory() as work:
        for task in args.tasks:
            cache = Path(work) / f"cache-{task}"  # empty: the first run compiles everything
            for cache_state in ("cold",) if args.no_warm else ("cold", "warm"):
                run_dir = Path(work) / f"{task}-{cache_state}"
                result = run_preset(task, args.preset, extra, run_dir, cache, args.timeout)
                row = {"task": task, "preset": args.preset, "cache": cache_state, **result}
                results.add(row)
    return 0 if all(r["error"] is None for r in results.rows) else 1


if __name__ == "__main__":
    sys.exit(main())
