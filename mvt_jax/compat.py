"""Compatibility with the libraries' versions we support, in one place.

brax 0.14.2's PPO, SAC and APG replicate their training state with `jax.device_put_replicated`,
which jax 0.10 removed (google/brax issue 671). `patch_brax()` puts back an equivalent built on a
NamedSharding, and only when the jax in use lacks the function; mvt_jax.policy calls it on import,
so every use of brax's trainers in this project goes through it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def device_put_replicated(tree, devices):
    """What jax < 0.10 did: each leaf stacked on a new leading axis, one slice per device, as the
    input that `jax.pmap` over `devices` expects."""
    devices = list(devices)
    sharding = NamedSharding(Mesh(np.array(devices), ("devices",)), PartitionSpec("devices"))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf, (len(devices), *leaf.shape)), sharding)

    return jax.tree.map(put, tree)


def patch_brax() -> bool:
    """Installs device_put_replicated on jax if it is missing; True when it did."""
    if hasattr(jax, "device_put_replicated"):
        return False
    jax.device_put_replicated = device_put_replicated
    return True
