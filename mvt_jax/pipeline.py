"""The one-command pipeline behind train.py: a run folder and its stages.

Stages so far: `collect` (the task's expert dataset). Later stages (pretraining, PPO, evaluation)
plug in here, each skipped when its output already exists in the run folder, so re-running on the
same folder resumes instead of starting over.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import secrets
import time
from pathlib import Path

import numpy as np

from envs.conversation import ConversationConfig
from envs.group_orientation import GroupConfig
from mvt_jax import config as config_lib
from mvt_jax.config import require
from mvt_jax.data import group as group_data
from mvt_jax.data import store

TASKS = ("group",)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "group"
    preset: str = "quick"
    run_dir: str = ""  # empty: runs/<task>-<date>-<id>
    seed: int = 0
    env: GroupConfig = dataclasses.field(default_factory=GroupConfig)
    data: group_data.GroupDataConfig = dataclasses.field(default_factory=group_data.GroupDataConfig)

    def validate(self) -> None:
        require(self.task in TASKS, f"task must be one of {TASKS}, got {self.task!r}")
        require(
            self.preset in PRESETS, f"preset must be one of {list(PRESETS)}, got {self.preset!r}"
        )
        self.env.validate()
        self.data.validate()


def _preset(name: str, **fields) -> TrainConfig:
    return dataclasses.replace(TrainConfig(preset=name), **fields)


# Named presets. `quick` (the default) and `paper` collect the report's 100 runs x 64 steps per
# heading-randomisation probability; `cpu-smoke` exercises everything in seconds; `gpu` is sized
# for one accelerator.
PRESETS = {
    "cpu-smoke": lambda: _preset(
        "cpu-smoke",
        env=GroupConfig(image_size=32, conversation=ConversationConfig(saliency_grid=16)),
        data=group_data.GroupDataConfig(num_runs=8, steps_per_run=16, zero_action_target=20),
    ),
    "quick": lambda: _preset("quick"),
    "paper": lambda: _preset("paper"),
    "gpu": lambda: _preset(
        "gpu", data=group_data.GroupDataConfig(num_runs=1000, zero_action_target=-1)
    ),
}


def make_config(preset: str = "quick", overrides: tuple[str, ...] | list[str] = ()) -> TrainConfig:
    """The named preset with dotted overrides applied, validated (before anything is jitted)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
    cfg = config_lib.apply_overrides(PRESETS[preset](), overrides)
    cfg.validate()
    return cfg


def run_folder(cfg: TrainConfig) -> Path:
    """The run's folder: cfg.run_dir, or a new runs/<task>-<date>-<id>."""
    if cfg.run_dir:
        return Path(cfg.run_dir)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.task}-{stamp}-{secrets.token_hex(2)}"


def open_run(cfg: TrainConfig) -> Path:
    """Creates (or reopens, to resume) the run folder and writes config.json.

    Reopening a folder made with other settings is an error: its finished stages would not
    belong to this config.
    """
    folder = run_folder(cfg)
    path = folder / "config.json"
    saved = config_lib.to_dict(cfg)
    if path.exists() and json.loads(path.read_text()) != saved:
        raise ValueError(
            f"{path} holds a different config; resume with the same settings or choose another "
            "--config.run_dir"
        )
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(saved, indent=2))
    return folder


def log_metrics(folder: Path, record: dict) -> None:
    with open(folder / "metrics.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def stage_collect(folder: Path, cfg: TrainConfig) -> tuple[dict[str, np.ndarray], dict]:
    """Collects (or reloads) the task's expert dataset into folder/data/."""
    path = folder / "data" / "group_dataset"
    if store.exists(path):
        arrays, meta = store.load(path)
        print(f"[collect] reusing {path}.npz ({arrays['action'].size} samples)")
        return arrays, meta
    start = time.perf_counter()
    arrays, counts = group_data.collect(cfg.env, cfg.data, cfg.seed, progress=True)
    seconds = time.perf_counter() - start
    meta = {
        "task": cfg.task,
        "seed": cfg.seed,
        "env": config_lib.to_dict(cfg.env),
        "data": config_lib.to_dict(cfg.data),
        "counts": counts,
        "collect_seconds": seconds,
    }
    store.save(path, arrays, meta)
    collected = sum(v for k, v in counts.items() if k.endswith("/collected"))
    log_metrics(
        folder,
        {
            "stage": "collect",
            "data/samples": int(arrays["action"].size),
            "data/collected": collected,
            "data/seconds": seconds,
            "data/samples_per_s": collected / seconds,
        },
    )
    return arrays, store.load(path)[1]


def summarise_dataset(arrays: dict[str, np.ndarray], meta: dict) -> str:
    """A few lines about a collected dataset, for the terminal and report.md."""
    probs = meta["data"]["heading_reset_probs"]
    lines = []
    for i, p in enumerate(probs):
        c = meta["counts"]
        actions = arrays["action"][arrays["source"] == i]
        lines.append(
            f"p={p}: {c[f'p{p}/collected']} samples collected, {c[f'p{p}/zero_collected']} zero "
            f"actions -> kept {c[f'p{p}/kept']} ({c[f'p{p}/zero_kept']} zero); "
            f"|action| mean {np.abs(actions).mean():.3f} rad, max {np.abs(actions).max():.3f} rad"
        )
    image = arrays["image"]
    lines.append(
        f"images {image.shape[1]}x{image.shape[2]}x{image.shape[3]} {image.dtype}, "
        f"{arrays['action'].size} samples in all"
    )
    return "\n".join(lines)


def train(cfg: TrainConfig, folder: Path | None = None) -> Path:
    """Runs every available stage into the run folder (see open_run); returns the folder."""
    cfg.validate()
    folder = folder or open_run(cfg)
    print(f"run folder: {folder}")
    arrays, meta = stage_collect(folder, cfg)
    summary = summarise_dataset(arrays, meta)
    print(summary)
    from mvt_jax import viz

    figure = viz.dataset_figure(arrays, meta["data"]["heading_reset_probs"], folder / "figures")
    report = folder / "report.md"
    report.write_text(
        f"# {folder.name}\n\npreset `{cfg.preset}`, seed {cfg.seed}\n\n## Dataset\n\n"
        + "\n".join(f"- {line}" for line in summary.splitlines())
        + f"\n\n![dataset]({figure.relative_to(folder)})\n"
    )
    print(f"wrote {report} and {figure}")
    return folder
