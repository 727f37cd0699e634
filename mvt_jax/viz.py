"""Figures people would rather look at than read (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

import functools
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


def dataset_figure(
    arrays: dict[str, np.ndarray], probs: list[float], folder: Path, samples: int = 8
) -> Path:
    """Sample images with their expert actions, and the action histogram of each dataset."""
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
    return save_figure(fig, folder / "dataset.png")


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


def traversal_grid(
    latents: np.ndarray, sds: float = 2.0, steps: int = 11
) -> tuple[np.ndarray, np.ndarray]:
    """(grid [D, steps, D], offsets [steps]): row d walks dimension d from -sds to +sds standard
    deviations of `latents` [N, D] around their mean, every other dimension at its mean."""
    mean, sd = latents.mean(0), latents.std(0)
    offsets = np.linspace(-sds, sds, steps)
    dims = latents.shape[-1]
    grid = np.broadcast_to(mean, (dims, steps, dims)).copy()
    for d in range(dims):
        grid[d, :, d] = mean[d] + offsets * sd[d]
    return grid.astype(np.float32), offsets


def vae_figures(
    checkpoint: Path,
    arrays: dict[str, np.ndarray],
    folder: Path,
    count: int = 8,
    traversal_samples: int = 256,
):
    """Originals above reconstructions, and the latent traversal grid: each dimension swept from
    -2 to +2 standard deviations of the data's mean latents around their mean (of
    `traversal_samples` images), the others at the mean, decoded image with its predicted action
    under it. Centred on the data, not on z = 0: with the small KL weight that lets z carry the
    scene, the data's latents sit far from the prior's centre, where the decoder draws nothing."""
    import jax
    import jax.numpy as jnp

    from mvt_jax import group_study
    from mvt_jax.models.conv_vae import VAE

    name, model, params, _ = group_study.load_checkpoint(checkpoint)
    # One encoder pass: the shown originals are the first `count` of the traversal's sample.
    total = len(arrays["image"])
    picks = np.random.default_rng(1).choice(total, max(count, min(traversal_samples, total)), False)
    sample = arrays["image"][picks].astype(np.float32) / 255.0
    # Jitted, as the inits: eager, each pass compiled its layers op by op (the `quick` VAE's
    # figures: 9.6-11.1 s eager, 5.6-6.0 s jitted on 2 CPU cores, RESULTS.md session 42). One
    # decoder pass for the reconstructions and the traversal grid: one compile, not two.
    encode = jax.jit(functools.partial(model.apply, method=VAE.encode))
    decode = jax.jit(functools.partial(model.apply, method=VAE.decode))
    latents = np.asarray(encode(params, jnp.asarray(sample)))
    grid, values = traversal_grid(latents)
    dims = latents.shape[-1]
    decoded, actions = decode(
        params, jnp.asarray(np.concatenate([latents[:count], grid.reshape(-1, dims)]))
    )
    decoded, actions = np.clip(np.asarray(decoded), 0, 1), np.asarray(actions)
    recon, images, actions = decoded[:count], decoded[count:], actions[count:]
    originals = sample[:count]
    fig, axes = plt.subplots(2, count, figsize=(1.6 * count, 3.4))
    for i in range(count):
        axes[0, i].imshow(originals[i])
        axes[1, i].imshow(recon[i])
        axes[0, i].set_title(f"a = {arrays['action'][picks[i]]:+.2f}", fontsize=8)
        for row in (0, 1):
            axes[row, i].axis("off")
    fig.suptitle(f"{name}: originals (top) and reconstructions from the mean latent (bottom)")
    recon_path = save_figure(fig, folder / f"{name}_reconstructions.png")

    images = images.reshape(dims, len(values), *images.shape[1:])
    actions = actions.reshape(dims, len(values))
    fig, axes = plt.subplots(dims, len(values), figsize=(1.2 * len(values), 1.35 * dims))
    axes = np.atleast_2d(axes)
    for d in range(dims):
        for j, v in enumerate(values):
            ax = axes[d, j]
            ax.imshow(images[d, j])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlabel(f"{actions[d, j]:+.2f}", fontsize=7, labelpad=1)
            if d == 0:
                ax.set_title(f"{v:+.1f} sd", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"z{d}", fontsize=8)
    fig.suptitle(
        f"{name}: latent traversal around the data's mean latent "
        "(decoded image, predicted action below)"
    )
    traversal_path = save_figure(fig, folder / f"{name}_traversal.png")
    return recon_path, traversal_path
