"""One of two processes (tests/test_sharding.py starts both): jax.distributed from the
environment, then a value gathered across processes."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
from jax.experimental import multihost_utils

from mvt_jax.distributed import initialize_from_env


def main() -> None:
    assert initialize_from_env()
    gathered = multihost_utils.process_allgather(jnp.asarray([jax.process_index() + 1.0]))
    print(
        json.dumps(
            {
                "process_index": jax.process_index(),
                "process_count": jax.process_count(),
                "global_devices": jax.device_count(),
                "gathered": [float(x) for x in gathered.reshape(-1)],
            }
        )
    )


if __name__ == "__main__":
    main()
