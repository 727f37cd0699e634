"""The group task's figures: its dataset, and a VAE's reconstructions and latent traversal."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mvt_jax.models.conv_vae import VAE
from mvt_jax.tasks import group_study
from mvt_jax.viz import plt, save_figure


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
    name, model, params, _ = group_study.load_checkpoint(checkpoint)
    # One encoder pass: the shown originals are the first `count` of the traversal's sample.
    total = len(arrays["image"])
    picks = np.random.default_rng(1).choice(total, max(count, min(traversal_samples, total)), False)
    sample = arrays["image"][picks].astype(np.float32) / 255.0
    # Jitted, as the inits: eager, each pass compiled its layers op by op (the `quick` VAE's
    # figures: 9.6-11.1 s eager, 5.6-6.0 s jitted on 2 CPU cores, RESULTS.md, 2026-12-22). One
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
