"""Time the group VAE's training step per decoder upsampling and per epoch form.

  python benchmarks/vae_step.py [--sizes 32 64] [--batch 32] [--reps 10] [--slices 16 8]
                                [--quick-vae] [--json PATH]

For the report's stride-2 transposed convolutions and for sub-pixel upsampling
(VAEConfig.upsampling): one jitted gradient of the vae1 loss (compile time, then the median of
`reps` calls), and the time per step of a `reps`-step epoch as pretrain.make_epoch builds it
(of pretrain.make_step, on an image dataset gathered by pretrain.image_batch), as one jitted
lax.scan and as a Python loop over a jitted step (the CPU default), both on the whole batch,
and the loop with the gradient over slices of each of --slices samples
(pretrain.cpu_micro_batch picks the CPU default per image size). --quick-vae: the `quick`
preset's decoder widths instead of the report's.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from timing import Results, header

from mvt_jax import losses, pretrain
from mvt_jax.models.conv_vae import VAEConfig
from mvt_jax.tasks import group_study
from mvt_jax.tasks.group import QUICK_VAE


def study_config(upsampling: str, quick: bool) -> group_study.StudyConfig:
    vae = (
        dataclasses.replace(QUICK_VAE, upsampling=upsampling)
        if quick
        else VAEConfig(upsampling=upsampling)
    )
    return group_study.StudyConfig(vae=vae)


def time_gradient(
    size: int, upsampling: str, batch: int, reps: int, quick: bool
) -> tuple[float, float]:
    """(compile seconds, median seconds per call) of the vae1 loss gradient."""
    cfg = study_config(upsampling, quick)
    model = group_study.build_model("vae1", cfg, (size, size))
    params = group_study.init_params(model, (size, size), 0)
    terms = group_study.terms_fn(model)
    images = jax.random.uniform(jax.random.PRNGKey(0), (batch, size, size, 3))
    actions = jnp.zeros(batch)

    def loss(p):
        per_sample = terms(p, images, actions, jax.random.PRNGKey(1), True)
        return sum(jnp.mean(v) for v in per_sample.values())

    grad = jax.jit(jax.grad(loss))
    start = time.perf_counter()
    jax.block_until_ready(grad(params))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        jax.block_until_ready(grad(params))
        times.append(time.perf_counter() - start)
    return compile_s, sorted(times)[len(times) // 2]


def time_epoch(
    size: int, upsampling: str, batch: int, steps: int, scan: bool, quick: bool, micro_batch: int
) -> float:
    """Seconds per step of a second call of a `steps`-step epoch (the first one compiles)."""
    cfg = study_config(upsampling, quick)
    model = group_study.build_model("vae1", cfg, (size, size))
    params = group_study.init_params(model, (size, size), 0)
    weights = group_study.phases("vae1", cfg)[0].weights
    terms = group_study.terms_fn(model)
    loss = pretrain.make_loss(
        lambda p, b, r, t: terms(p, b["images"], b["targets"], r, t),
        weights,
        cfg.l2,
        losses.l2_penalty,
    )
    optimizer = pretrain.make_optimizer(params, 1e-3, None)
    step = pretrain.make_step(loss, optimizer, micro_batch=micro_batch)
    epoch = pretrain.make_epoch(step, scan=scan)
    count = batch * steps
    rng = np.random.default_rng(0)
    data = {
        "images": jnp.asarray(rng.integers(0, 256, (count, size, size, 3), dtype=np.uint8)),
        "targets": jnp.zeros(count),
    }
    batches = np.arange(count, dtype=np.int32).reshape(steps, batch)
    state = pretrain.TrainState(
        params, optimizer.init(params), jnp.zeros((), jnp.int32), jax.random.PRNGKey(0)
    )
    state, _ = epoch(state, data, batches)
    jax.block_until_ready(state.params)
    start = time.perf_counter()
    state, _ = epoch(state, data, batches)
    jax.block_until_ready(state.params)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--slices", type=int, nargs="+", default=[16, 8])
    parser.add_argument("--quick-vae", action="store_true", help="the quick preset's widths")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = Results(args.json, header("vae_step", batch=args.batch, quick_vae=args.quick_vae))
    for size in args.sizes:
        for upsampling in ("transpose", "subpixel"):
            common = (size, upsampling, args.batch)
            compile_s, median = time_gradient(*common, args.reps, args.quick_vae)
            scanned = time_epoch(*common, args.reps, True, args.quick_vae, 0)
            looped = time_epoch(*common, args.reps, False, args.quick_vae, 0)
            sliced = {
                m: time_epoch(*common, args.reps, False, args.quick_vae, m) for m in args.slices
            }
            print(
                f"{size}x{size} {upsampling:9s} batch {args.batch}: {median * 1e3:7.1f} ms per "
                f"gradient (compile {compile_s:.1f} s); per epoch step {scanned * 1e3:7.1f} ms "
                f"as a scan, {looped * 1e3:7.1f} ms as a loop; as a loop over slices of "
                + ", ".join(f"{m}: {t * 1e3:.1f} ms" for m, t in sliced.items())
                + f" (CPU default {pretrain.cpu_micro_batch(size * size)})"
            )
            row = {"size": size, "upsampling": upsampling, "compile_s": compile_s}
            row.update(gradient_ms=median * 1e3, scan_step_ms=scanned * 1e3)
            row.update(loop_step_ms=looped * 1e3)
            row.update({f"slices_{m}_step_ms": t * 1e3 for m, t in sliced.items()})
            results.add(row)


if __name__ == "__main__":
    main()
