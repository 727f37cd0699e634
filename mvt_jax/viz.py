"""Figures people would rather look at than read (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def dataset_figure(
    arrays: dict[str, np.ndarray], probs: list[float], folder: Path, samples: int = 8
) -> Path:
    """Sample images with their expert actions, and the action histogram of each dataset."""
    folder.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(2 * samples, 5.5))
    grid = fig.add_gridspec(2, samples, height_ratios=[1, 1.2])
    rng = np.random.default_rng(0)
    picks = rng.choice(
        arrays["action"].size, size=min(samples, arrays["action"].size), replace=False
    )
    for col, i in enumerate(picks):
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(arrays["image"][i])
        ax.set_title(f"a = {arrays['action'][i]:+.3f}", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    bins = np.linspace(-np.pi, np.pi, 41)
    for index, p in enumerate(probs):
        actions = arrays["action"][arrays["source"] == index]
        ax.hist(
            actions, bins=bins, alpha=0.5, label=f"heading re-randomised w.p. {p} ({actions.size})"
        )
    ax.set_xlabel("expert action (rad per step)")
    ax.set_ylabel("samples")
    ax.legend()
    fig.tight_layout()
    path = folder / "dataset.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
