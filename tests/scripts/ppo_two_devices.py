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
from target_env import TargetEnv  # noqa: E402

from mvt_jax.policy import ppo  # noqa: E402


def main() -> None:
    assert jax.local_device_count() == 2, jax.devices()
    cfg = ppo.PPOConfig(
        observation="privileged",
        num_timesteps=40_000,
        num_envs=16,
        episode_length=20,
        unroll_length=5,
        batch_size=32,
        num_minibatches=4,
        num_updates_per_batch=4,
        learning_rate=3e-3,
        num_evals=3,
        num_eval_envs=16,
        policy_layers=(16, 16),
        value_layers=(16, 16),
    )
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
