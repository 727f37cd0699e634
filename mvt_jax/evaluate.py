"""Closed-loop evaluation: batched rollouts scored by cumulative reward, as Ma's report scores
its policies (cumulative reward over 1,000 steps, 5 runs, the median reported), with the perfect
policy measured in the same call as the reference."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from envs.group_orientation import HEADING_ERROR, GroupConfig, expert_action, random_action

# A policy maps (observation dict of one world, rng) -> action [action_size].
Policy = Callable[[Mapping[str, jax.Array], jax.Array], jax.Array]


def perfect_policy(cfg: GroupConfig) -> Policy:
    """The report's perfect policy: the true wrapped angle to the speaker (0 within 10 deg)."""
    return lambda obs, rng: expert_action(obs["privileged_state"][HEADING_ERROR], cfg)[None]


def uniform_random_policy(cfg: GroupConfig) -> Policy:
    """Commands drawn uniformly in +-max_angular_speed, ignoring the observation."""
    return lambda obs, rng: random_action(rng, cfg)


@functools.lru_cache(maxsize=16)
def _returns_fn(env: Env, policy: Policy, steps: int):
    def run(key):
        k_reset, k_policy = jax.random.split(key)
        state = env.reset(k_reset)

        def body(carry, key):
            state, total = carry
            state = env.step(state, policy(state.obs, key))
            return (state, total + state.reward), None

        keys = jax.random.split(k_policy, steps)
        return jax.lax.scan(body, (state, jnp.zeros(())), keys)[0][1]

    return jax.jit(jax.vmap(run))


def cumulative_rewards(
    env: Env, policy: Policy, rng: jax.Array, runs: int, steps: int
) -> np.ndarray:
    """Cumulative reward of each of `runs` independent runs of `steps` steps -> [runs]."""
    if runs < 1 or steps < 1:
        raise ValueError(f"runs and steps must be >= 1, got runs={runs}, steps={steps}")
    return np.asarray(_returns_fn(env, policy, steps)(jax.random.split(rng, runs)))


def score_table(returns: Mapping[str, np.ndarray], reference: str = "perfect") -> list[dict]:
    """Rows {policy, runs, median, ratio_to_<reference>} from per-run cumulative rewards.

    The median of an odd number of runs is the middle run (the report's "3rd of 5").
    """
    ref = float(np.median(returns[reference])) if reference in returns else None
    rows = []
    for name, values in returns.items():
        median = float(np.median(values))
        rows.append(
            {
                "policy": name,
                "runs": [float(v) for v in values],
                "median": median,
                f"ratio_to_{reference}": (median / ref) if ref else None,
            }
        )
    return rows


def format_table(rows: list[dict], steps: int, reference: str = "perfect") -> str:
    """A plain-text table of score_table rows."""
    key = f"ratio_to_{reference}"
    width = max(len(r["policy"]) for r in rows)
    header = (
        f"{'policy':<{width}}  {'median':>8}  {key:>16}  cumulative reward per run ({steps} steps)"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        ratio = "-" if r[key] is None else f"{r[key]:.2f}"
        runs = " ".join(f"{v:7.1f}" for v in r["runs"])
        lines.append(f"{r['policy']:<{width}}  {r['median']:8.1f}  {ratio:>16}  {runs}")
    return "\n".join(lines)
