"""Mid-training checkpoints: a model's training killed between epochs resumes at its last save.

A save holds everything the next epoch depends on: the train state (params, optimizer moments,
step count, random key), what the loop tracks (best params so far, its epoch and phase), the
NumPy generator that shuffles the batches, and the history. Training is deterministic given
those, so a resumed training ends on the same params as one never interrupted, and when the
saves happen changes nothing; `every_s` only bounds how much work a crash loses.

One file per training (flax's msgpack of the arrays, with the JSON of the rest), written
atomically: a crash mid-save leaves the previous save. The caller deletes it (`clear`) once the
finished model is written.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from mvt_jax import files

EVERY_S = 60.0  # a crash loses at most about this much training (plus the epoch under way)
NAME = "partial.msgpack"  # in the folder of the model whose training it resumes


class EpochCheckpoint:
    """The resumable progress of one training, kept in `path` (None: never saved)."""

    def __init__(self, path: str | Path | None, every_s: float = EVERY_S):
        self.path = None if path is None else Path(path)
        self.every_s = every_s
        self.earlier_seconds = 0.0  # training time the loaded save had already spent
        self._started = self._saved = time.perf_counter()

    @classmethod
    def of_model(cls, folder: str | Path, every_s: float = EVERY_S) -> EpochCheckpoint:
        """The save of the training that writes its finished model into `folder`."""
        return cls(Path(folder) / NAME, every_s)

    def load(self, rng: np.random.Generator) -> tuple[dict, Callable[[Any], Any]] | None:
        """(the saved state, a function giving the saved arrays as NumPy in the structure of the
        tree it is passed), or None without a save; `rng` (the batch shuffler) is put back in its
        saved state. Starts the training clock: call it when the training starts."""
        self._started = self._saved = time.perf_counter()
        if self.path is None or not self.path.exists():
            return None
        saved = serialization.msgpack_restore(self.path.read_bytes())
        state = json.loads(saved["state"])
        self.earlier_seconds = state.pop("elapsed_seconds")
        rng.bit_generator.state = state.pop("rng")
        return state, lambda like: serialization.from_state_dict(like, saved["arrays"])

    def elapsed(self) -> float:
        """Seconds of training so far, those before a resume included."""
        return self.earlier_seconds + time.perf_counter() - self._started

    def maybe_save(self, arrays: Any, state: dict, rng: np.random.Generator) -> bool:
        """Saves when `every_s` has passed since the last save (or the start); True if it did.
        `state` must be JSON-serialisable; `rng` is the batch shuffler, saved in its state now."""
        if self.path is None or time.perf_counter() - self._saved < self.every_s:
            return False
        payload = {
            "arrays": serialization.to_state_dict(jax.device_get(arrays)),
            "state": json.dumps(
                {**state, "rng": rng.bit_generator.state, "elapsed_seconds": self.elapsed()}
            ),
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        files.atomic_write(self.path, lambda f: f.write(serialization.msgpack_serialize(payload)))
        self._saved = time.perf_counter()
        return True

    def clear(self) -> None:
        """Deletes the save (the training it resumes has finished and been written)."""
        if self.path is not None:
            self.path.unlink(missing_ok=True)
