"""The original Lee et al. recordings: one HDF5 file per episode, read into our peg dataset format.

Fields per file (the released code's layout; T control steps):
  image [T, H, W, 3] uint8, depth_data [T, H, W, 1] metres, optical_flow [T, H, W, 2] (t -> t+1),
  ee_forces_continuous [T, K, 6] (K >= 32 F/T readings within each step, ~50 at 1 kHz),
  contact [T, K] or [T] flags, proprio [T, 8] (EE position, EE velocity, yaw, yaw rate),
  action [T, 4].
Sample t pairs step t's inputs with step t+1's labels (contact at t+1 = any flag in step t+1,
next pose = EE position and yaw at t+1), so an episode of T steps gives T - 1 samples. As in the
released code, the F/T window is the last 32 readings of the step and depth values <= 1e-7 m or
>= 2 m read 0. The recordings have no visibility mask: every pixel counts as visible and the
flow mask target is flow != 0 (`models.multimodal.moving_mask`), as in the released code.
Needs h5py (`pip install -e ".[hdf5]"`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from envs.peg_insertion import PROPRIO_POSE
from mvt_jax.data.peg import PegDataConfig, with_partners_and_split

FIELDS = (
    "image",
    "depth_data",
    "optical_flow",
    "ee_forces_continuous",
    "contact",
    "proprio",
    "action",
)
FT_WINDOW = 32


def _episode(path: Path) -> dict:
    import h5py  # optional dependency

    with h5py.File(path, "r") as f:
        missing = [k for k in FIELDS if k not in f]
        if missing:
            raise ValueError(f"{path}: missing fields {missing} (expected {list(FIELDS)})")
        raw = {k: np.asarray(f[k]) for k in FIELDS}
    steps = len(raw["action"])
    if steps < 2:
        raise ValueError(f"{path}: {steps} steps; an episode needs at least 2")
    if raw["ee_forces_continuous"].shape[1] < FT_WINDOW:
        raise ValueError(f"{path}: fewer than {FT_WINDOW} F/T readings per step")
    depth = raw["depth_data"].astype(np.float32)
    depth = np.where((depth <= 1e-7) | (depth >= 2.0), 0.0, depth)
    contact = raw["contact"].reshape(steps, -1).any(axis=1).astype(np.float32)
    proprio = raw["proprio"].astype(np.float32)
    now, nxt = slice(0, steps - 1), slice(1, steps)
    return {
        "rgb": raw["image"][now].astype(np.uint8),
        "depth": depth[now],
        "ft": raw["ee_forces_continuous"][now, -FT_WINDOW:].astype(np.float32),
        "proprio": proprio[now],
        "action": raw["action"][now].astype(np.float32),
        "flow": raw["optical_flow"][now].astype(np.float32),
        "flow_mask": np.ones(raw["optical_flow"][now].shape[:3], np.uint8),
        "contact_next": contact[nxt],
        "ee_next": proprio[nxt][:, PROPRIO_POSE],
    }


def load_episodes(paths: Sequence[str | Path], cfg: PegDataConfig, seed: int = 0) -> dict:
    """The episodes as one dataset (same keys as mvt_jax.data.peg.collect), split by episode."""
    paths = sorted(Path(p) for p in paths)
    if len(paths) < 2:
        raise ValueError("need at least 2 episode files (train and validation)")
    parts = [_episode(p) for p in paths]
    shapes = {p["rgb"].shape[1:] for p in parts}
    if len(shapes) != 1:
        raise ValueError(f"episodes have different image shapes: {sorted(shapes)}")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    data["episode"] = np.concatenate(
        [np.full(len(p["action"]), i, np.int32) for i, p in enumerate(parts)]
    )
    return with_partners_and_split(data, cfg, seed)
