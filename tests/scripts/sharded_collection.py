"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2 (tests/test_sharding.py does):
group-task data collection split over 2 host devices equals one device, the rollout really runs
a slice per device, and a run count that does not split fails clearly before compiling."""

from __future__ import annotations

import json

import jax
import numpy as np

from envs.conversation import ConversationConfig
from envs.group_orientation import GroupConfig
from mvt_jax import sharding
from mvt_jax.data import group

ENV = GroupConfig(image_size=16, conversation=ConversationConfig(saliency_grid=8))
DATA = group.GroupDataConfig(num_runs=4, steps_per_run=6, heading_reset_probs=(0.5,))


def main() -> None:
    assert jax.device_count() == 2, jax.devices()
    mesh = sharding.data_mesh()
    split, _ = group.collect(ENV, DATA, seed=1, mesh=mesh)
    single, _ = group.collect(ENV, DATA, seed=1, mesh=None)
    # The rollout's output is laid out over both devices when its keys are.
    keys = sharding.shard_rows(jax.random.split(jax.random.PRNGKey(0), DATA.num_runs), mesh)
    records = group._rollout_fn(ENV, DATA.steps_per_run)(keys, np.float32(0.5))
    devices = {d.id for d in records["action"].sharding.device_set}
    try:
        group.collect(ENV, group.GroupDataConfig(num_runs=3, steps_per_run=2), seed=0, mesh=mesh)
        bad = ""
    except ValueError as error:
        bad = str(error)
    print(
        json.dumps(
            {
                "output_devices": sorted(devices),
                "same_keys": sorted(split) == sorted(single),
                "max_image_diff": int(
                    np.abs(split["image"].astype(int) - single["image"].astype(int)).max()
                ),
                "max_action_diff": float(np.abs(split["action"] - single["action"]).max()),
                "same_runs": bool(np.array_equal(split["run"], single["run"])),
                "bad_split": bad,
            }
        )
    )


if __name__ == "__main__":
    main()
