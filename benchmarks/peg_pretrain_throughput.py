"""Pretraining samples/s of Lee et al.'s representation: ours (JAX) beside a PyTorch peer.

  python benchmarks/peg_pretrain_throughput.py [--sizes 64 128] [--batch 64] [--steps 20]
      [--torch-compile] [--json PATH]

Both sides train the same network (the full model: RGB, depth, F/T, proprio, product of
experts, all self-supervised heads; torch_multimodal.py is the peer, parameter counts checked
equal) with the same loss and Adam on the same fixed device-resident batch, so neither side's
input pipeline is timed. Ours: one jitted train step (representation_loss + optax.adam),
compile timed apart, then `--steps` steps dispatched back to back and waited on once. The
peer: eager PyTorch (and `torch.compile` with `--torch-compile`), `--steps` steps after 3
warm-up steps, then one synchronize. samples/s = batch x steps / seconds. The PyTorch peer is
skipped (with a reason in the row) when torch is not installed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from timing import Results, header

from mvt_jax import sharding
from mvt_jax.models.multimodal import (
    LossWeights,
    MultimodalConfig,
    MultimodalModel,
    representation_loss,
)


def random_batch(batch_size: int, size: int) -> dict[str, np.ndarray]:
    """One batch of the dataset's shapes (NHWC images), which both sides train on."""
    rng = np.random.default_rng(0)

    def rand(*shape):
        return rng.random(shape, dtype=np.float32)

    b, s = batch_size, size
    return {
        "rgb": rand(b, s, s, 3),
        "depth": rand(b, s, s, 1),
        "ft": rand(b, 32, 6) - 0.5,
        "proprio": rand(b, 8),
        "action": rand(b, 4) * 2 - 1,
        "flow": rand(b, s, s, 2) - 0.5,
        "flow_mask": (rand(b, s, s) > 0.3).astype(np.float32),
        "contact_next": (rand(b) > 0.5).astype(np.float32),
        "ee_next": rand(b, 4),
        "unpaired_ft": rand(b, 32, 6) - 0.5,
        "unpaired_proprio": rand(b, 8),
    }


def time_jax(size: int, batch_size: int, steps: int, mesh=None) -> dict:
    """Our train step's samples/s. With a `mesh` (mvt_jax.sharding) the batch is split over
    its devices and the parameters replicated, as in training (data parallel)."""
    model = MultimodalModel(MultimodalConfig(image_size=size))
    key = jax.random.PRNGKey(0)
    host_batch = random_batch(batch_size, size)
    params = model.init(key, jax.tree.map(jnp.asarray, host_batch), key)["params"]
    loss_fn = representation_loss(model, LossWeights())
    optimizer = optax.adam(1e-3)

    def step(params, opt_state, batch, key):
        key, sub = jax.random.split(key)
        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, sub)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, key, loss

    params, opt_state = sharding.replicate((params, optimizer.init(params)), mesh)
    batch = sharding.shard_rows(host_batch, mesh) if mesh else jax.device_put(host_batch)
    start = time.perf_counter()
    compiled = jax.jit(step, donate_argnums=(0, 1)).lower(params, opt_state, batch, key).compile()
    compile_s = time.perf_counter() - start
    params, opt_state, key, loss = jax.block_until_ready(compiled(params, opt_state, batch, key))
    start = time.perf_counter()
    for _ in range(steps):
        params, opt_state, key, loss = compiled(params, opt_state, batch, key)
    jax.block_until_ready(loss)
    seconds = time.perf_counter() - start
    return {
        "compile_s": compile_s,
        "samples_per_s": batch_size * steps / seconds,
        "loss": float(loss),
        "parameters": sum(int(np.prod(p.shape)) for p in jax.tree.leaves(params)),
    }


def time_torch(size: int, batch_size: int, steps: int, compile_model: bool) -> dict:
    try:
        import torch
        import torch_multimodal as peer
    except ImportError as exc:
        return {"error": f"PyTorch peer skipped: {exc}"}
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    model = peer.MultimodalTorch(size).to(device)
    parameters = peer.parameter_count(model)
    if compile_model:
        model = torch.compile(model)
    step = peer.make_step(model)
    batch = peer.to_torch(random_batch(batch_size, size), device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    start = time.perf_counter()
    for _ in range(3):  # warm-up: cuDNN autotuning, torch.compile's compile
        loss = step(batch)
    sync()
    warmup_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):
        loss = step(batch)
    sync()
    seconds = time.perf_counter() - start
    return {
        "warmup_s": warmup_s,
        "samples_per_s": batch_size * steps / seconds,
        "loss": float(loss.detach().cpu()),
        "parameters": parameters,
        "torch": torch.__version__,
        "torch_device": str(device),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--torch-compile", action="store_true")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    results = Results(
        args.json, header("peg_pretrain_throughput", batch=args.batch, steps=args.steps)
    )
    peers = [("pytorch_eager", False)] + [("pytorch_compile", True)] * args.torch_compile
    for size in args.sizes:
        ours = time_jax(size, args.batch, args.steps)
        row = {"image_size": size, **{f"ours_{k}": v for k, v in ours.items()}}
        for name, compile_model in peers:
            result = time_torch(size, args.batch, args.steps, compile_model)
            row.update({f"{name}_{k}": v for k, v in result.items()})
            if "error" not in result:
                row[f"{name}_same_parameter_count"] = result["parameters"] == ours["parameters"]
                row[f"ours_speedup_vs_{name}"] = ours["samples_per_s"] / result["samples_per_s"]
        results.add(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
