"""Data-parallel pretraining on 2 forced host devices (a subprocess: the device count is fixed
when jax starts)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_sharded_pretraining_matches_one_device():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "scripts" / "sharded_pretrain.py")],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["all_reduce"], "the sharded step did not split the batch"
    assert result["max_param_diff"] < 1e-5, result
    assert abs(result["val_single"] - result["val_split"]) < 1e-5 * max(1.0, result["val_single"])
    assert "does not split over 2 devices" in result["bad_split"]


def test_ppo_runs_and_learns_on_two_devices():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "scripts" / "ppo_two_devices.py")],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=600,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    rewards = result["rewards"]
    assert rewards[0] < -5.0 and rewards[-1] > -2.0, rewards  # as on one device
    assert "divisible by the 2 local devices" in result["bad_split"]
