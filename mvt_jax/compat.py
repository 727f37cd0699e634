"""Compatibility with the libraries' versions we support, in one place.

brax 0.14.2's PPO, SAC and APG replicate their training state with `jax.device_put_replicated`,
which jax 0.10 removed (google/brax issue 671). `patch_brax()` puts back an equivalent built on a
NamedSharding, and only when the jax in use lacks the function; mvt_jax.policy calls it on import,
so every use of brax's trainers in this project goes through it.

mujoco-mjx prints "Failed to import warp: ..." to stdout on import when the optional Warp backend
is absent (it always is here: this project runs MJX's JAX implementation). `import_mjx_quietly()`
moves those lines to the debug log; `import mvt_jax` runs it (and `envs` imports mvt_jax), so the
project's commands and tests never show them; a process that imports mjx itself first still does.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# The pmap axis name of brax's PPO, SAC and APG. jax's pmap now runs as a jit over a mesh of that
# axis and keys its compile cache on the inputs' mesh: a replica laid out on any other axis name
# compiles brax's training epoch a second time when the epoch is fed its own output.
BRAX_PMAP_AXIS = "i"


def device_put_replicated(tree, devices, axis_name: str = BRAX_PMAP_AXIS):
    """What jax < 0.10 did: each leaf stacked on a new leading axis, one slice per device, as the
    input that `jax.pmap(..., axis_name=axis_name)` over `devices` expects."""
    devices = list(devices)
    sharding = NamedSharding(Mesh(np.array(devices), (axis_name,)), PartitionSpec(axis_name))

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


_WARP_NOTICE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx_quietly() -> None:
    """Imports mujoco.mjx once with its Warp-absent notices sent to the debug log; any other line it
    prints still reaches stdout."""
    if "mujoco.mjx" in sys.modules:
        return
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import mujoco.mjx  # noqa: F401
    log = logging.getLogger(__name__)
    for line in printed.getvalue().splitlines():
        if line.startswith(_WARP_NOTICE):
            log.debug("mujoco.mjx: %s", line)
        else:
            print(line)
