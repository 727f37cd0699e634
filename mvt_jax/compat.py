"""Compatibility with the libraries' versions we support, in one place.

brax 0.14.2's PPO, SAC and APG replicate their training state with `jax.device_put_replicated`,
which jax 0.10 removed (google/brax issue 671). `patch_brax()` puts back an equivalent built on a
NamedSharding, and only when the jax in use lacks the function; mvt_jax.policy calls it on import,
so every use of brax's trainers in this project goes through it.

Under jax >= 0.10 brax's evaluator also compiled its whole evaluation rollout twice per training
run (~20 s each for the `quick` preset on a 2-core CPU): its first call gets a donated env state
fresh from an uncommitted reset and a weak-typed `std_eps` in the normaliser, every later call
its own output, committed where the (pmap-replicated) policy parameters live, and strongly typed.
`patch_brax()` therefore also strips weak types in the replica (as brax's training epoch does to
its outputs) and places the evaluator's first env state where its parameters are, so all calls
share one program.

mujoco-mjx prints "Failed to import warp: ..." to stdout on import when the optional Warp backend
is absent (it always is here: this project runs MJX's JAX implementation). `import_mjx_quietly()`
moves those lines to the debug log; `import mvt_jax` runs it (and `envs` imports mvt_jax), so the
project's commands and tests never show them; a process that imports mjx itself first still does.
"""

from __future__ import annotations

import contextlib
import functools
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
        # Strongly typed, as brax's training epoch returns it: a weak-typed leaf (the normaliser's
        # std_eps) would give its first evaluation a program of its own.
        leaf = jnp.asarray(leaf)
        leaf = jnp.astype(leaf, leaf.dtype)
        return jax.device_put(jnp.broadcast_to(leaf, (len(devices), *leaf.shape)), sharding)

    return jax.tree.map(put, tree)


def _first_state_placed_like_params(run_evaluation):
    """brax's Evaluator.run_evaluation, its donated env state put where the policy parameters
    live: later calls get the previous call's output, committed there (so the put is then the
    array itself), and the first call would otherwise compile the evaluation rollout for a
    state laid out elsewhere."""

    @functools.wraps(run_evaluation)
    def run(self, policy_params, *args, **kwargs):
        where = jax.tree.leaves(policy_params)[0].sharding
        self._eval_state_to_donate = jax.device_put(self._eval_state_to_donate, where)
        return run_evaluation(self, policy_params, *args, **kwargs)

    return run


def patch_brax() -> bool:
    """Installs device_put_replicated on jax if it is missing, and with it the evaluator's state
    placement (see the module docstring); True when it installed them, False if already there."""
    if hasattr(jax, "device_put_replicated"):
        return False
    jax.device_put_replicated = device_put_replicated
    # Imported here: `import mvt_jax` imports this module before mjx (see import_mjx_quietly).
    from brax.training import acting

    acting.Evaluator.run_evaluation = _first_state_placed_like_params(
        acting.Evaluator.run_evaluation
    )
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
