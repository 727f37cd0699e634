"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2 (tests/test_sharding.py does):
brax PPO's multi-device path (num_envs split over local devices) through the compat shim."""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the trivial task
from target_env import TINY, TargetEnv  # noqa: E402

from mvt_jax.policy import ppo  # noqa: E402


def main() -> None:
    assert jax.local_device_count() == 2, jax.devices()
    cfg = TINY
    records = []
    with tempfile.TemporaryDirectory() as folder:
        ppo.train(TargetEnv(), cfg, Path(folder), seed=0, log=records.append)
    try:
        dataclasses.replace(cfg, num_envs=15).validate()
        bad_split = "no error"
    except ValueError as exc:
        bad_split = str(exc)
    rewards = [r["eval/episode_reward"] for r in records]
    print(json.dumps({"rewards": rewards, "bad_split": bad_split}))


if __name__ == "__main__":
    main()
