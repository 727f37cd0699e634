"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2 (tests/test_sharding.py does):
data-parallel pretraining over 2 host devices equals one device, and bad splits fail clearly."""

from __future__ import annotations

import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvt_jax import pretrain, sharding


class Tiny(nn.Module):
    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Conv(4, (3, 3), name="conv")(x))
        return nn.Dense(1, name="head")(x.reshape(x.shape[0], -1))[:, 0]


def main() -> None:
    assert jax.device_count() == 2, jax.devices()
    model = Tiny()
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.integers(0, 255, (64, 8, 8, 1), dtype=np.uint8))
    targets = jnp.asarray(rng.normal(size=64).astype(np.float32))
    params = {"params": model.init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 1)))["params"]}

    def terms(p, batch, key, train):
        return {"mse": jnp.square(model.apply(p, batch["images"]) - batch["targets"])}

    phase = pretrain.Phase("all", {"mse": 1.0}, None, epochs=3, select_best=None)
    common = dict(
        data={"images": images, "targets": targets},
        train_index=np.arange(48),
        val_index=np.arange(48, 64),
        learning_rate=1e-2,
        batch_size=8,
        l2=0.0,
        regulariser=lambda p: jnp.zeros(()),
        seed=0,
    )
    single, h1 = pretrain.fit(params, terms, [phase], mesh=None, **common)
    mesh = sharding.data_mesh()
    split, h2 = pretrain.fit(params, terms, [phase], mesh=mesh, **common)
    diff = max(
        float(jnp.max(jnp.abs(a - b)))
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(split), strict=True)
    )

    # The sharded step really splits the batch: XLA inserts a gradient all-reduce.
    loss = pretrain.make_loss(terms, {"mse": 1.0}, 0.0, lambda p: jnp.zeros(()))
    opt = optax.adam(1e-2)
    state = sharding.replicate(
        pretrain.TrainState(
            params, opt.init(params), jnp.zeros((), jnp.int32), jax.random.PRNGKey(0)
        ),
        mesh,
    )
    step = jax.jit(pretrain.make_step(loss, opt, mesh))
    data = {"images": images, "targets": targets}
    hlo = step.lower(state, data, jnp.arange(8)).compile().as_text()

    try:
        pretrain.fit(params, terms, [phase], mesh=mesh, **{**common, "batch_size": 7})
        bad_split = "no error"
    except ValueError as exc:
        bad_split = str(exc)
    print(
        json.dumps(
            {
                "max_param_diff": diff,
                "val_single": h1[-1]["val/loss/mse"],
                "val_split": h2[-1]["val/loss/mse"],
                "all_reduce": "all-reduce" in hlo,
                "bad_split": bad_split,
            }
        )
    )


if __name__ == "__main__":
    main()
