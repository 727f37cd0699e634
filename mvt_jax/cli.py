"""Command-line parsing shared by train.py and eval.py: --preset and --config.KEY=VALUE."""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

import jax

from mvt_jax import distributed


def enable_compilation_cache(path: str | None = None) -> str:
    """Persists compiled programs (MJX compiles slowly on CPU) so later runs start faster.

    The folder is $MVT_JAX_CACHE, else ~/.cache/mvt_jax/jax; returns the folder used.
    """
    folder = path or os.environ.get("MVT_JAX_CACHE") or str(Path.home() / ".cache/mvt_jax/jax")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder


@dataclasses.dataclass
class Args:
    preset: str
    overrides: list[str]
    rest: argparse.Namespace


def parse(
    argv: list[str] | None,
    description: str,
    presets: list[str] | None = None,
    default_preset: str | None = None,
    add_arguments=None,
) -> Args:
    """Parses --preset and any number of --config.a.b=value (or --config.a.b value) overrides,
    starts jax.distributed when the environment names several processes (mvt_jax.distributed),
    and turns on the persistent compilation cache."""
    distributed.initialize_from_env()
    enable_compilation_cache()
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # Without `presets` the task checks the name (each task has its own presets; default: its
    # default preset).
    parser.add_argument("--preset", default=default_preset, choices=presets)
    if add_arguments:
        add_arguments(parser)
    known, unknown = parser.parse_known_args(argv)
    overrides, i = [], 0
    while i < len(unknown):
        item = unknown[i]
        if not item.startswith("--config."):
            parser.error(f"unrecognised argument {item!r} (overrides look like --config.KEY=VALUE)")
        item = item[len("--config.") :]
        if "=" not in item:
            if i + 1 >= len(unknown):
                parser.error(f"--config.{item} needs a value")
            item, i = f"{item}={unknown[i + 1]}", i + 1
        overrides.append(item)
        i += 1
    return Args(preset=known.preset, overrides=overrides, rest=known)
