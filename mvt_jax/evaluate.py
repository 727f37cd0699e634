"""Closed-loop evaluation for every task: every policy rolled out on the same batched worlds in
one compiled program, recording what the task scores (reward, success) at every step; and the
cumulative-reward tables of Ma's report (cumulative reward over 1,000 steps, 5 runs, the median
reported, beside a reference policy measured in the same call)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from tqdm import tqdm

from mvt_jax.config import require

# A policy maps (observation dict of one world, rng) -> action [action_size].
Policy = Callable[[Mapping[str, jax.Array], jax.Array], jax.Array]
# An action function on one world's whole State (scripted experts read more than obs):
# (State, rng) -> action; what every policy is scored as.
StateAct = Callable[[object, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    runs: int = 5  # the report's 5 runs, median reported
    steps: int = 1000

    def validate(self) -> None:
        require(self.runs >= 1, f"eval.runs must be >= 1, got {self.runs}")
        require(self.steps >= 1, f"eval.steps must be >= 1, got {self.steps}")


CPU_CHUNK = 64  # runs per call of policy_rollouts' program on a CPU (see there)


def policy_rollouts(
    env: Env,
    acts: Sequence[StateAct],
    rng: jax.Array,
    runs: int,
    steps: int,
    record: Callable[[object], jax.Array],
    chunk: int | None = None,
) -> np.ndarray:
    """record(state) after every step of `runs` runs of every policy -> [policies, runs, steps].

    Every policy meets the same worlds (the same reset and policy keys); only its actions
    differ. One compiled program for all of them: a loop over policies (lax.map) whose body
    rolls out the vmapped runs and picks the policy with lax.switch on the loop index, so the
    env step is compiled once rather than once per policy, and, the index being the same for
    every world, each step runs only the chosen policy (a switch on a per-world index would
    run every policy's encoder for every world).

    The runs go through that program `chunk` at a time (each run keeps its own key, so the
    chunking does not change which worlds are met; float rounding may differ with the batch
    size, and contact amplifies it: 1,024 peg episodes in chunks of 64 scored within 0.3
    points of one call), with a progress bar when there are several chunks. By default all
    at once on an accelerator, where parallel worlds cost little, and CPU_CHUNK at a time on
    a CPU, where the cost grows with the runs: those 1,024 peg episodes of 8 policies took
    40 min on 2 cores as one silent call.
    """
    if runs < 1 or steps < 1:
        raise ValueError(f"runs and steps must be >= 1, got runs={runs}, steps={steps}")
    if chunk is None:
        chunk = CPU_CHUNK if jax.default_backend() == "cpu" else runs
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    chunks = -(-runs // min(chunk, runs))
    size = -(-runs // chunks)  # equal chunks (one compile), the last padded by < chunks runs
    branches = list(acts)

    def run(index, key):
        k_reset, k_act = jax.random.split(key)

        def body(state, key):
            state = env.step(state, jax.lax.switch(index, branches, state, key))
            return state, record(state)

        return jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_act, steps))[1]

    # Not cached: acts are fresh closures (often over a checkpoint's params), so a cache would
    # never hit and would keep them alive; the persistent compilation cache still applies.
    @jax.jit
    def every(keys):
        return jax.lax.map(lambda i: jax.vmap(run, (None, 0))(i, keys), jnp.arange(len(branches)))

    keys = jax.random.split(rng, runs)
    keys = jnp.concatenate([keys, keys[: chunks * size - runs]])
    done = []
    with tqdm(total=runs, desc="rollouts", unit="run", leave=False, disable=chunks == 1) as bar:
        for start in range(0, chunks * size, size):
            done.append(np.asarray(every(keys[start : start + size])))
            bar.update(min(size, runs - start))
    return np.concatenate(done, axis=1)[:, :runs]


def cumulative_rewards(
    env: Env, act: StateAct, rng: jax.Array, runs: int, steps: int
) -> np.ndarray:
    """Cumulative reward of each of `runs` independent runs of `steps` steps -> [runs]."""
    return policy_rollouts(env, [act], rng, runs, steps, _reward)[0].sum(-1)


def _reward(state) -> jax.Array:
    return state.reward


def rollout_frames(env: Env, act: Callable, rng: jax.Array, steps: int) -> np.ndarray:
    """The env's own rendered frames [steps + 1, H, W, 3] of one run (for a GIF).

    act(state, rng) -> action reads the whole State (a Policy on observations:
    `lambda state, rng: policy(state.obs, rng)`), so scripted experts that read the env's
    info (the peg heuristic) roll out too.
    """
    k_reset, k_policy = jax.random.split(rng)

    def body(state, key):
        state = env.step(state, act(state, key))
        return state, state.obs["pixels/rgb"]

    @jax.jit
    def run(k_reset, k_policy):
        state = env.reset(k_reset)
        frames = jax.lax.scan(body, state, jax.random.split(k_policy, steps))[1]
        return jnp.concatenate([state.obs["pixels/rgb"][None], frames])

    return np.asarray(run(k_reset, k_policy))


def step_rewards(
    env: Env, acts: Mapping[str, StateAct], cfg: EvalConfig, seed: int
) -> dict[str, np.ndarray]:
    """Reward [runs, steps] of each policy at every step, all on the same worlds and
    conversations (same reset keys), in one compiled program (policy_rollouts)."""
    rewards = policy_rollouts(
        env, list(acts.values()), jax.random.PRNGKey(seed), cfg.runs, cfg.steps, _reward
    )
    return dict(zip(acts, rewards, strict=True))


def score_policies(
    env: Env, acts: Mapping[str, StateAct], cfg: EvalConfig, seed: int
) -> dict[str, np.ndarray]:
    """Cumulative rewards [runs] of each policy (step_rewards summed over each run)."""
    return {name: r.sum(-1) for name, r in step_rewards(env, acts, cfg, seed).items()}


def mean_cumulative_reward(rewards: np.ndarray) -> list[float]:
    """The runs' mean cumulative reward after each step, from step_rewards' [runs, steps]."""
    return [round(float(v), 3) for v in np.cumsum(rewards, -1).mean(0)]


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


def markdown_table(rows: list[dict], reference: str = "perfect") -> str:
    """score_table rows as a markdown table (report.md)."""
    key = f"ratio_to_{reference}"
    lines = ["| policy | median | ratio to perfect | runs |", "|---|---:|---:|---|"]
    for r in rows:
        ratio = "-" if r[key] is None else f"{r[key]:.2f}"
        runs = ", ".join(f"{v:.1f}" for v in r["runs"])
        lines.append(f"| {r['policy']} | {r['median']:.1f} | {ratio} | {runs} |")
    return "\n".join(lines)
