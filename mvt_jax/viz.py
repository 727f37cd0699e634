"""Figures people would rather look at than read (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402  (matplotlib's own dependency)

from mvt_jax import files  # noqa: E402


def save_figure(fig, path: Path, dpi: int = 80) -> Path:
    """Lays out, writes and closes a matplotlib figure: atomically (a crash leaves the old
    figure or none, never a torn PNG), into a folder made if need be."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    plt.close(fig)
    return path


def loss_curves(history: list[dict], path: Path, title: str = "") -> Path:
    """Train and validation curves of every loss term, one panel per term, phases in sequence."""
    terms = sorted({k.split("/", 1)[1] for r in history for k in r if k.startswith("val/loss/")})
    fig, axes = plt.subplots(1, len(terms), figsize=(3.2 * len(terms), 3), squeeze=False)
    x = np.arange(1, len(history) + 1)
    for ax, term in zip(axes[0], terms, strict=True):
        for split, style in (("train", "-"), ("val", "--")):
            ax.plot(x, [r.get(f"{split}/{term}", np.nan) for r in history], style, label=split)
        for i in range(1, len(history)):
            if history[i]["phase"] != history[i - 1]["phase"]:
                ax.axvline(i + 0.5, color="grey", lw=0.8)
        ax.set_title(term, fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
    axes[0][0].legend()
    fig.suptitle(title)
    save_figure(fig, path)
    return path


def metric_panels(
    history: list[dict], panels: dict[str, list[str]], path: Path, title: str = ""
) -> Path:
    """One panel per entry of `panels` (panel title -> the history keys drawn in it, per epoch);
    keys missing from the history are skipped, as are panels left empty."""
    panels = {t: [k for k in keys if any(k in r for r in history)] for t, keys in panels.items()}
    panels = {t: keys for t, keys in panels.items() if keys}
    fig, axes = plt.subplots(
        1, max(len(panels), 1), figsize=(3.2 * max(len(panels), 1), 3), squeeze=False
    )
    x = np.arange(1, len(history) + 1)
    for ax, (name, keys) in zip(axes[0], panels.items(), strict=False):
        for key in keys:
            ax.plot(x, [r.get(key, np.nan) for r in history], label=key.split("/", 1)[-1])
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("epoch")
        ax.legend(fontsize=6)
    fig.suptitle(title)
    save_figure(fig, path)
    return path


def step_curves(
    rows: list[dict], key: str, ylabel: str, path: Path, title: str = "", share: bool = False
) -> Path | None:
    """row[key] (one value per step of an evaluation) against the step, one line per policy
    (row["policy"]): the peg task's share inserted, the group task's cumulative reward. Rows
    without `key` (an eval.json from before it) are skipped; None if none has it. `share`: the
    y axis is [0, 1]."""
    rows = [r for r in rows if r.get(key)]
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for r in rows:
        ax.plot(np.arange(1, len(r[key]) + 1), r[key], label=r["policy"])
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    if share:
        ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)
    return path


def figure_link(folder: Path, name: str, alt: str) -> str:
    """A report.md paragraph (image, blank line) showing folder/figures/name, or "" when that
    figure was not drawn (e.g. an evaluation reused from an eval.json older than the figure)."""
    drawn = (Path(folder) / "figures" / name).exists()
    return f"![{alt}](figures/{name})\n\n" if drawn else ""


def figure_section(
    folder: Path, title: str, shown: tuple[str, ...] = (), pattern: str = "*.png"
) -> str:
    """A report.md section showing every figure in folder/figures/ matching `pattern` but those
    already `shown` elsewhere in the report (loss curves, reconstructions, PPO reward ...), each
    under its name, or "" when there is none."""
    found = (Path(folder) / "figures").glob(pattern)
    names = sorted(p.name for p in found if p.name not in shown)
    links = "".join(figure_link(folder, name, name.rsplit(".", 1)[0]) for name in names)
    return f"## {title}\n\n{links}" if links else ""


# The rollout GIFs eval.py draws come after train.py's report, so their section is the report's
# last: eval.py replaces it in place and a later train.py call keeps it.
ROLLOUTS = "Rollouts (eval.py)"


def rollout_section(folder: Path) -> str:
    """report.md's last section: the rollout GIFs eval.py wrote into folder/figures/."""
    return figure_section(folder, ROLLOUTS, pattern="rollout-*.gif")


def save_gif(frames: np.ndarray, path: Path, fps: int = 10, scale: int = 4) -> Path:
    """Float frames [T, H, W, 3] in [0, 1] -> an animated GIF, each pixel a scale x scale block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.round(np.clip(frames, 0.0, 1.0) * 255).astype(np.uint8)
    pixels = pixels.repeat(scale, axis=1).repeat(scale, axis=2)
    images = [Image.fromarray(f) for f in pixels]
    files.atomic_write(
        path,
        lambda f: images[0].save(
            f, format="GIF", save_all=True, append_images=images[1:], duration=1000 // fps, loop=0
        ),
    )
    return path


def _points(records: list[dict], key: str) -> list[tuple[int, float]]:
    """(step, record[key]) of the progress records holding `key`, in step order."""
    return sorted((r["step"], r[key]) for r in records if key in r)


def ppo_curve(progress: Path, path: Path, series: dict[str, str]) -> Path | None:
    """PPO's reward against env steps, one line per {label: progress.jsonl key} of `series`
    (mvt_jax.policy.ppo.REWARD_CURVES) that the run recorded."""
    if not Path(progress).exists():
        return None
    records = files.read_jsonl(progress)
    curves = {}
    for label, key in series.items():
        points = _points(records, key)
        if points:
            curves[label] = points
    if not curves:
        return None
    return _reward_figure(curves, path, "episode reward", path.stem, (4.5, 3))


def _reward_figure(curves: dict, path: Path, ylabel: str, title: str, size) -> Path:
    """{label: [(env step, reward), ...]} as one line each."""
    fig, ax = plt.subplots(figsize=size)
    for label, points in curves.items():
        ax.plot(*zip(*points, strict=True), "o-", label=label, markersize=3)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)
    return path


def policy_curve_points(
    progress: dict[str, Path], series: dict[str, str]
) -> tuple[str, dict[str, list[tuple[int, float]]]]:
    """(label, {policy: [(step, value), ...]}) for the first {label: progress.jsonl key} of
    `series` that at least two of the policies' progress files recorded (brax's evaluations
    before its training episodes, as ppo.REWARD_CURVES orders them); ("", {}) when none did."""
    records = {name: files.read_jsonl(path) for name, path in progress.items() if path.exists()}
    for label, key in series.items():
        curves = {name: _points(rows, key) for name, rows in records.items()}
        curves = {name: points for name, points in curves.items() if points}
        if len(curves) >= 2:
            return label, curves
    return "", {}


def policy_curves(progress: dict[str, Path], path: Path, series: dict[str, str]) -> Path | None:
    """Every policy's PPO reward against env steps in one plot (a run's policies side by side,
    the peg ablations' above all), from their progress.jsonl files, finished or not; None when
    fewer than two policies recorded a curve (their own figures say it all)."""
    label, curves = policy_curve_points(progress, series)
    if not curves:
        return None
    return _reward_figure(curves, path, f"episode reward ({label})", "PPO policies", (5, 3.2))
