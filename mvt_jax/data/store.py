"""Dataset files: arrays in one .npz, metadata (config, seed, checksum) in a .json beside it.

Both are written atomically (mvt_jax.files), so a crash never leaves a half-written
dataset that looks complete; the checksum is verified on load.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mvt_jax import files


def checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of the arrays, in sorted name order."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        value = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{value.dtype.str}|{value.shape}|".encode())
        digest.update(value.tobytes())
    return digest.hexdigest()


def save(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> dict:
    """Writes PATH.npz and PATH.json; returns the metadata written (meta plus checksum)."""
    path = Path(path).with_suffix("")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    meta = dict(meta, checksum=checksum(arrays))
    npz, side = path.with_suffix(".npz"), path.with_suffix(".json")
    files.atomic_write(npz, lambda f: np.savez(f, **arrays))
    files.write_json(side, meta)
    return meta


def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reads a dataset written by `save`; raises ValueError if it does not match its checksum."""
    path = Path(path).with_suffix("")
    with np.load(path.with_suffix(".npz")) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(path.with_suffix(".json").read_text())
    if checksum(arrays) != meta.get("checksum"):
        raise ValueError(f"{path}.npz does not match the checksum in {path}.json")
    return arrays, meta


def exists(path: str | Path) -> bool:
    path = Path(path).with_suffix("")
    return path.with_suffix(".npz").exists() and path.with_suffix(".json").exists()
