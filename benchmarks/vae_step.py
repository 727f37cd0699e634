"""Time one jitted gradient of the group VAE's loss (KL + image + action) per decoder upsampling.

  python benchmarks/vae_step.py [--sizes 32 64] [--batch 32] [--reps 10]

Reports the compile time and the median of `reps` calls after it, for the report's stride-2
transposed convolutions and for sub-pixel upsampling (VAEConfig.upsampling).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from mvt_jax import group_study
from mvt_jax.models.conv_vae import VAEConfig


def time_gradient(size: int, upsampling: str, batch: int, reps: int) -> tuple[float, float]:
    """(compile seconds, median seconds per call) of the vae1 loss gradient."""
    cfg = group_study.StudyConfig(vae=VAEConfig(upsampling=upsampling))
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--reps", type=int, default=10)
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    for size in args.sizes:
        for upsampling in ("transpose", "subpixel"):
            compile_s, median = time_gradient(size, upsampling, args.batch, args.reps)
            print(
                f"{size}x{size} {upsampling:9s} batch {args.batch}: {median * 1e3:7.1f} ms per "
                f"gradient (compile {compile_s:.1f} s)"
            )


if __name__ == "__main__":
    main()
