"""brax PPO (`brax.training.agents.ppo.train` itself) on a PolicyObservation, resumable, with the
policy saved and reloaded through orbax.

A run of `train` writes into its folder:
  checkpoints/<step>/   brax's own per-evaluation checkpoints (normaliser, policy, value params)
  policy/               the final parameters and policy.json (what load_policy rebuilds)
  finished.json         written last, once policy/ is saved (files.mark_finished)
  progress.jsonl        one record per evaluation (step, eval reward, losses, steps/s) and
                        per stretch of brax's training episodes (`episode/sum_reward` ...)
An interrupted run restarts from its newest checkpoint for the remaining steps (the optimiser's
moments start again; brax does not save them).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers import training as brax_training
from brax.training.agents.ppo import checkpoint as ppo_checkpoint
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import networks_vision
from brax.training.agents.ppo import optimizer as ppo_optimizer
from brax.training.agents.ppo import train as ppo_train
from tqdm import tqdm

from mvt_jax import compat, files
from mvt_jax import config as config_lib
from mvt_jax.config import require
from mvt_jax.policy import ppo_loop
from mvt_jax.policy.observation import OBSERVATIONS

compat.patch_brax()

LR_SCHEDULES = {
    "none": ppo_optimizer.LRSchedule.NONE,
    "adaptive_kl": ppo_optimizer.LRSchedule.ADAPTIVE_KL,
}


SELECTIONS = ("last", "best_eval")
TRAINERS = ("brax", "jax")
# progress.jsonl's reward keys: brax's evaluations (deterministic policy, one episode per eval
# env) and its training episodes (stochastic policy, the mean of the last 100 finished).
EVAL_REWARD = "eval/episode_reward"
TRAINING_REWARD = "episode/sum_reward"
REWARD_CURVES = {"eval episodes": EVAL_REWARD, "training episodes": TRAINING_REWARD}


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """brax PPO for either task. The policy is a small MLP on z (two layers, as in the papers)."""

    observation: str = "latent"  # latent | privileged | pixels
    # "brax": brax.training.agents.ppo.train itself (its host loop); "jax": the same PPO as one
    # jitted program of brax's parts (mvt_jax.policy.ppo_loop), resumable bit for bit, vmappable
    # over seeds; it has no brax evaluations, adaptive-KL rate, best_eval or staggered episodes.
    trainer: str = "brax"
    num_timesteps: int = 300_000
    num_envs: int = 64
    episode_length: int = 200  # the task never ends: episodes are cut, brax bootstraps the cut
    unroll_length: int = 10
    batch_size: int = 64
    num_minibatches: int = 8
    num_updates_per_batch: int = 4
    learning_rate: float = 1e-3
    # "adaptive_kl" lets brax scale the learning rate (by 1.5, within [1e-5, 1e-2]) to keep the
    # policy's KL per update near desired_kl; "none" keeps learning_rate fixed.
    learning_rate_schedule: str = "none"
    desired_kl: float = 0.01
    max_grad_norm: float = 0.0  # > 0 clips the gradient's global norm; 0 does not clip
    # A two-phase schedule: > 0 trains the steps from late_from x num_timesteps on at this rate,
    # as a second brax run resumed from the first one's checkpoint (Adam's moments restart; one
    # more compile). On the peg task a fixed 1e-3 peaked and fell, 3e-4 after 900k held
    # (RESULTS.md, 2026-12-15). 0: one phase at learning_rate.
    late_learning_rate: float = 0.0
    late_from: float = 0.75
    entropy_cost: float = 1e-3
    discounting: float = 0.9
    gae_lambda: float = 0.95  # brax's default: lower leans less on the value at an unroll's end
    normalize_observations: bool = True
    policy_layers: tuple[int, ...] = (64, 64)
    value_layers: tuple[int, ...] = (64, 64)
    num_evals: int = 10
    num_eval_envs: int = 16
    # False skips brax's evaluation rollouts (their compile, and the eval env's reset: see
    # NothingToEvaluate): progress records then carry the training metrics only. The smoke
    # presets use it; the scores come from evaluate.
    run_evals: bool = True
    # Records of brax's training episodes (stochastic policy, the mean of the last 100 finished)
    # per run, as `episode/sum_reward` ... in progress.jsonl: the reward curve without brax's
    # evaluations, for one host callback per training step. 0: none.
    training_curve_points: int = 20
    # Which params become the policy: "last" (the end of training) or "best_eval" (the
    # checkpoint brax's evaluation scored highest: early stopping on brax's eval episodes,
    # which are not the evaluate stage's; needs run_evals). PPO here can peak, then fall.
    select: str = "last"
    # brax starts every training env at step 0 and cuts every episode at the same step, so all
    # envs stay in phase: with one unroll per iteration (batch_size * num_minibatches ==
    # num_envs) each update sees one stretch of the episode only (steps 0-9, then 10-19, ...).
    # True starts each training env's first episode at a random step of it (that episode is
    # cut sooner, and bootstrapped as brax does any cut), so every unroll mixes all stretches.
    # brax's evaluation episodes are not staggered. It did not stop the peg privileged policy's
    # collapse at one unroll per iteration (RESULTS.md, 2026-12-23).
    stagger_episodes: bool = False

    def validate(self) -> None:
        require(
            self.trainer in TRAINERS,
            f"ppo.trainer must be one of {list(TRAINERS)}, got {self.trainer!r}",
        )
        if self.trainer == "jax":
            require(
                self.learning_rate_schedule == "none"
                and self.select == "last"
                and not self.stagger_episodes,
                "ppo.trainer=jax has no adaptive-KL rate, best_eval selection or staggered "
                "episodes: set ppo.learning_rate_schedule=none, ppo.select=last, "
                "ppo.stagger_episodes=false, or ppo.trainer=brax",
            )
        require(
            self.observation in OBSERVATIONS,
            f"ppo.observation must be one of {OBSERVATIONS}, got {self.observation!r}",
        )
        for name in (
            "num_timesteps",
            "num_envs",
            "episode_length",
            "unroll_length",
            "batch_size",
            "num_minibatches",
            "num_updates_per_batch",
            "num_eval_envs",
        ):
            require(getattr(self, name) >= 1, f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        require(self.num_evals >= 1, "ppo.num_evals must be >= 1")
        require(self.training_curve_points >= 0, "ppo.training_curve_points must be >= 0 (0: off)")
        require(self.learning_rate > 0, "ppo.learning_rate must be > 0")
        require(
            self.learning_rate_schedule in LR_SCHEDULES,
            f"ppo.learning_rate_schedule must be one of {list(LR_SCHEDULES)}, "
            f"got {self.learning_rate_schedule!r}",
        )
        require(self.desired_kl > 0, "ppo.desired_kl must be > 0")
        require(self.late_learning_rate >= 0, "ppo.late_learning_rate must be >= 0 (0: off)")
        require(0 < self.late_from < 1, "ppo.late_from must be in (0, 1)")
        require(
            self.select in SELECTIONS,
            f"ppo.select must be one of {list(SELECTIONS)}, got {self.select!r}",
        )
        require(
            self.select != "best_eval" or (self.run_evals and self.num_evals > 1),
            "ppo.select=best_eval needs brax's evaluations (ppo.run_evals=true, ppo.num_evals > 1)",
        )
        require(self.max_grad_norm >= 0, "ppo.max_grad_norm must be >= 0 (0: no clipping)")
        require(0 < self.discounting <= 1, "ppo.discounting must be in (0, 1]")
        require(0 <= self.gae_lambda <= 1, "ppo.gae_lambda must be in [0, 1]")
        devices = jax.local_device_count()
        require(
            self.num_envs % devices == 0,
            f"ppo.num_envs={self.num_envs} must be divisible by the {devices} local devices",
        )
        require(
            (self.batch_size * self.num_minibatches) % self.num_envs == 0,
            f"ppo.batch_size * ppo.num_minibatches ({self.batch_size * self.num_minibatches}) "
            f"must be a multiple of ppo.num_envs ({self.num_envs})",
        )
        require(
            self.batch_size % devices == 0,
            f"ppo.batch_size={self.batch_size} must be divisible by the {devices} local devices",
        )
        require(all(n >= 1 for n in self.policy_layers + self.value_layers), "layer sizes >= 1")


def network_factory(cfg: PPOConfig):
    """brax's network factory for the observation kind (a partial, so brax can record it)."""
    if cfg.observation == "pixels":
        make = networks_vision.make_ppo_networks_vision
    else:
        make = ppo_networks.make_ppo_networks
    return functools.partial(
        make, policy_hidden_layer_sizes=cfg.policy_layers, value_hidden_layer_sizes=cfg.value_layers
    )


def steps_per_iteration(cfg: PPOConfig) -> int:
    """Env steps brax takes per training iteration (its unit of progress)."""
    return cfg.batch_size * cfg.num_minibatches * cfg.unroll_length


def brax_steps(cfg: PPOConfig, steps: int) -> int:
    """Env steps one brax run asked for `steps` takes: brax 0.14.2 runs whole iterations in
    each of its num_evals - 1 (at least 1) evaluation epochs, so it rounds up, by up to an epoch
    of iterations (the peg gpu preset's privileged policy: 2.95M for 2.4M)."""
    epochs = max(cfg.num_evals - 1, 1)
    per_epoch = -(-steps // (epochs * steps_per_iteration(cfg)))
    return epochs * per_epoch * steps_per_iteration(cfg)


def policy_folder(run: Path) -> Path:
    """Where `train` saves the final policy of a PPO run folder."""
    return Path(run) / "policy"


def checkpoint_folder(folder: Path, done_steps: int) -> Path:
    """Where a run that starts after done_steps saves brax's checkpoints (see latest_checkpoint)."""
    root = Path(folder) / "checkpoints"
    return root if done_steps == 0 else root / f"from-{done_steps:012d}"


def checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """(step, absolute path) of every complete brax checkpoint under folder/checkpoints, oldest
    first.

    brax numbers a run's checkpoints from its own step 0, so a run resumed after N steps saves
    into checkpoints/from-<N>/ (its steps count from N); left in checkpoints/, it would overwrite
    the first run's checkpoints under the same numbers.
    """
    root = Path(folder).resolve() / "checkpoints"  # orbax restores from absolute paths only
    roots = [(root, 0)] + [(p, int(p.name.removeprefix("from-"))) for p in root.glob("from-*")]
    found = []
    for base, offset in roots:
        for path in base.glob("[0-9]*"):
            if (path / "ppo_network_config.json").exists():
                found.append((offset + int(path.name), path))
    return sorted(found)


def latest_checkpoint(folder: Path) -> tuple[Path, int] | None:
    """(path, step) of the newest complete brax checkpoint under folder/checkpoints."""
    found = checkpoints(folder)
    if not found:
        return None
    step, path = found[-1]
    return path, step


def eval_rewards(folder: Path) -> dict[int, float]:
    """brax's eval reward per step from folder/progress.jsonl ({} without evaluations).

    brax saves the params, then evaluates those same params, at every step it reports, so the
    reward of a step belongs to the checkpoint of that step; a resumed run evaluates its first
    checkpoint again, and the later record counts.
    """
    progress = Path(folder) / "progress.jsonl"
    rewards = {}
    for record in files.read_jsonl(progress) if progress.exists() else []:
        if EVAL_REWARD in record:
            rewards[record["step"]] = record[EVAL_REWARD]
    return rewards


def best_checkpoint(folder: Path) -> tuple[Path, int, float] | None:
    """(path, step, eval reward) of the checkpoint brax's evaluation scored highest (ties: the
    earlier); None without evaluated checkpoints."""
    rewards = eval_rewards(folder)
    scored = [(rewards[step], step, path) for step, path in checkpoints(folder) if step in rewards]
    if not scored:
        return None
    reward, step, path = max(scored, key=lambda item: (item[0], -item[1]))
    return path, step, reward


def _save_selected(out: Path, folder: Path, cfg: PPOConfig, env, params, extra: dict) -> None:
    """Saves the policy `cfg.select` names: the final params, or the best-evaluated checkpoint."""
    best = best_checkpoint(folder) if cfg.select == "best_eval" else None
    if best is not None:
        path, step, reward = best
        params = tuple(ppo_checkpoint.load(path))
        extra = {**extra, "selected": {"step": step, "eval_reward": reward, "from": str(path)}}
        print(f"[ppo] keeping the checkpoint of step {step} (brax eval reward {reward:.1f})")
    save_policy(out, cfg, env, params, extra)
    files.mark_finished(folder)  # last: the run's policy is saved


def train(env, cfg: PPOConfig, folder: Path, seed: int = 0, log=lambda r: None, desc="ppo"):
    """Trains PPO on `env` (a PolicyObservation) into `folder`; returns the policy folder.

    Reuses a finished policy; resumes from the newest checkpoint of an interrupted run.
    """
    cfg.validate()
    folder = Path(folder).resolve()
    out = policy_folder(folder)
    if files.is_finished(folder):
        print(f"[ppo] reusing {out}")
        return out
    if cfg.trainer == "jax":
        params, seconds = ppo_loop.train_to_folder(
            env, cfg, folder, network_factory(cfg), seed, log, desc
        )
        save_policy(out, cfg, env, params, {"train_seconds": seconds})
        files.mark_finished(folder)  # last: the run's policy is saved
        return out
    done_steps, restore = 0, None
    resume = latest_checkpoint(folder)
    if resume is not None:
        restore, done_steps = resume
        print(f"[ppo] resuming from {restore} ({done_steps} of {cfg.num_timesteps} steps done)")
        if done_steps >= cfg.num_timesteps:  # finished, but stopped before saving the policy
            params = tuple(ppo_checkpoint.load(restore))
            _save_selected(
                out, folder, cfg, env, params, {"train_seconds": None, "from": str(restore)}
            )
            return out
    # A killed run logged past its last checkpoint: training this run redoes, whose records
    # would zigzag the reward curve beside the redone ones; and the resumed run evaluates its
    # checkpoint again. Kept: what the checkpoint holds (no checkpoint: nothing).
    log_path = folder / "progress.jsonl"
    held, dropped = files.keep_jsonl(
        log_path,
        lambda r: (
            r.get("step", 0) < done_steps or (r.get("step") == done_steps and EVAL_REWARD not in r)
        ),
    )
    if dropped:
        print(f"[ppo] dropped {dropped} progress records past the checkpoint of step {done_steps}")
    # The time the checkpoint's steps took: a resumed run's clock (its records' seconds, its
    # train_seconds) goes on from there instead of counting only the steps after the kill.
    start = time.perf_counter() - max((r.get("seconds", 0.0) for r in held), default=0.0)
    bar = tqdm(total=cfg.num_timesteps, initial=done_steps, desc=desc, unit="step")
    clock = {"start": start, "last": done_steps}

    lock = threading.Lock()  # brax reports training episodes from its callback threads

    def progress(step, metrics):
        total = done_steps + int(step)  # the phase's own steps count from done_steps
        with lock:
            record = {
                "step": total,
                "seconds": time.perf_counter() - clock["start"],
                **{k: float(v) for k, v in metrics.items() if np.ndim(v) == 0},
            }
            files.append_jsonl(log_path, record)
            log(record)
            bar.update(max(0, total - clock["last"]))
            clock["last"] = max(total, clock["last"])
            for name, key in (("eval", EVAL_REWARD), ("train", TRAINING_REWARD)):
                if key in record:
                    bar.set_postfix_str(f"{name} reward {record[key]:.1f}")

    folder.mkdir(parents=True, exist_ok=True)
    while done_steps < cfg.num_timesteps:
        target, learning_rate = phase(cfg, done_steps)
        if done_steps:
            print(f"[ppo] from step {done_steps} to {target} at learning rate {learning_rate:g}")
        runs = brax_steps(cfg, target - done_steps)
        if runs > target - done_steps:
            print(
                f"[ppo] brax takes {runs:,} steps for the {target - done_steps:,} asked (whole "
                f"iterations of {steps_per_iteration(cfg):,} in each evaluation epoch)"
            )
            bar.total = max(bar.total, done_steps + runs)  # so the bar ends at 100%, not past it
            bar.refresh()
        params = _brax_train(
            env, cfg, folder, seed, done_steps, target, learning_rate, restore, progress
        )
        restore, done_steps = latest_checkpoint(folder)
    bar.close()
    _save_selected(out, folder, cfg, env, params, {"train_seconds": time.perf_counter() - start})
    return out


def phase(cfg: PPOConfig, done_steps: int) -> tuple[int, float]:
    """(step to train up to, learning rate) of the training phase that starts at done_steps."""
    switch = int(cfg.late_from * cfg.num_timesteps)
    if cfg.late_learning_rate > 0 and done_steps < switch:
        return switch, cfg.learning_rate
    if cfg.late_learning_rate > 0:
        return cfg.num_timesteps, cfg.late_learning_rate
    return cfg.num_timesteps, cfg.learning_rate


class NothingToEvaluate(Env):
    """The eval env handed to brax when ppo.run_evals is off. brax 0.14.2 builds its Evaluator
    either way, and the Evaluator resets its env once when built (acting.Evaluator.__init__),
    which compiles and runs the whole reset (MJX, rendering, the frozen encoder) of
    num_eval_envs worlds for nothing (in a cold peg cpu-smoke run on 2 CPU cores, 25 s of XLA
    compile; RESULTS.md, 2026-12-17). This env's reset is a few zeros; brax never steps it, as
    it runs no evaluation with run_evals off."""

    def __init__(self, action_size: int):
        self._action_size = action_size

    def reset(self, rng: jax.Array) -> State:
        zero = jnp.zeros(())
        return State(pipeline_state=None, obs=jnp.zeros(1), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        raise NotImplementedError("brax evaluates nothing with ppo.run_evals off")

    @property
    def observation_size(self) -> int:
        return 1

    @property
    def action_size(self) -> int:
        return self._action_size

    @property
    def backend(self) -> str:
        return "none"  # no physics behind it


class StaggeredEpisodes(Wrapper):
    """Starts each env's first episode at a random step in [0, episode_length): wraps brax's
    training wrappers (its EpisodeWrapper counts info['steps'] and cuts the episode at
    episode_length; after a cut the count restarts at 0, so the envs stay out of phase)."""

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = episode_length

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        draw = lambda k: jax.random.randint(jax.random.fold_in(k, 1), (), 0, self.episode_length)
        start = jax.vmap(draw)(rng)  # rng: one key per env, as brax's VmapWrapper takes them
        state.info["steps"] = start.astype(state.info["steps"].dtype)
        return state


def _eval_env(env: Env, cfg: PPOConfig) -> Env | None:
    """What brax evaluates on: None (brax: the training env itself), NothingToEvaluate without
    evaluations, or a shallow copy of the env when the training env's episodes are staggered,
    so that training_wrapper can tell the two apart."""
    if not cfg.run_evals:
        return NothingToEvaluate(env.action_size)
    return copy.copy(env) if cfg.stagger_episodes else None


def training_wrapper(train_env: Env):
    """brax's wrap_env_fn: brax's own training wrappers, with StaggeredEpisodes around them for
    `train_env` only (brax wraps its eval env with the same function)."""

    def wrap(env, episode_length, action_repeat, randomization_fn=None):
        wrapped = brax_training.wrap(env, episode_length, action_repeat, randomization_fn)
        return StaggeredEpisodes(wrapped, episode_length) if env is train_env else wrapped

    return wrap


def _brax_train(env, cfg, folder, seed, done_steps, target, learning_rate, restore, progress):
    """One brax PPO run from done_steps (restoring `restore`) to at least `target` steps; its
    checkpoints go to checkpoint_folder(folder, done_steps). Returns the final params."""
    _, params, _ = ppo_train.train(
        environment=env,
        num_timesteps=target - done_steps,
        num_envs=cfg.num_envs,
        episode_length=cfg.episode_length,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        learning_rate=learning_rate,
        learning_rate_schedule=LR_SCHEDULES[cfg.learning_rate_schedule],
        desired_kl=cfg.desired_kl,
        max_grad_norm=cfg.max_grad_norm or None,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discounting,
        gae_lambda=cfg.gae_lambda,
        normalize_observations=cfg.normalize_observations,
        network_factory=network_factory(cfg),
        seed=seed + done_steps,  # a resumed run does not replay the same episodes
        num_evals=cfg.num_evals,
        num_eval_envs=cfg.num_eval_envs,
        run_evals=cfg.run_evals,
        log_training_metrics=cfg.training_curve_points > 0,
        # brax logs every training step when this is 0 or None
        training_metrics_steps=(target - done_steps) // max(cfg.training_curve_points, 1),
        deterministic_eval=True,
        eval_env=_eval_env(env, cfg),
        wrap_env_fn=training_wrapper(env) if cfg.stagger_episodes else None,
        progress_fn=progress,
        save_checkpoint_path=str(checkpoint_folder(folder, done_steps)),
        restore_checkpoint_path=str(restore) if restore else None,
    )
    return params


def save_policy(folder: Path, cfg: PPOConfig, env, params, extra: dict) -> None:
    """The final (normaliser, policy, value) params via orbax, and what rebuilds the network."""
    folder = Path(folder).resolve()
    checkpointer = ocp.PyTreeCheckpointer()
    checkpointer.save(folder / "params", params, force=True)
    meta = {
        "ppo": config_lib.to_dict(cfg),
        "observation_size": {k: list(v) for k, v in env.observation_size.items()},
        "action_size": env.action_size,
        **extra,
    }
    files.write_json(folder / "policy.json", meta)


def load_policy(folder: Path, deterministic: bool = True, checkpoint: Path | None = None):
    """(policy(obs, rng) -> action in [-1, 1], params) rebuilt from a saved policy folder.

    Not brax's load_policy (brax 0.14.2's fails on its own checkpoints: its
    mean_kernel_init_fn is None): the network is rebuilt from our config and the params
    restored as saved. `checkpoint` (one of the run's brax checkpoints, see `checkpoints`) takes
    the params from there instead of the folder's.
    """
    folder = Path(folder).resolve()
    meta = json.loads((folder / "policy.json").read_text())
    source = Path(checkpoint).resolve() if checkpoint else folder / "params"
    meta["ppo"].pop("encoder", None)  # group-task policies saved while PPOConfig named it
    observation_size = {k: tuple(v) for k, v in meta["observation_size"].items()}
    return _policy(
        config_lib.from_dict(PPOConfig, meta["ppo"]),
        observation_size,
        meta["action_size"],
        ppo_checkpoint.load(source),
        deterministic,
    )


def load_checkpoint_policy(checkpoint: Path, cfg: PPOConfig, env, deterministic: bool = True):
    """load_policy for a run stopped before it saved its policy folder: the network from the
    run's PPO config and the env it trained on, the params from one of its checkpoints."""
    observation_size = {k: tuple(v) for k, v in env.observation_size.items()}
    params = ppo_checkpoint.load(Path(checkpoint).resolve())
    return _policy(cfg, observation_size, env.action_size, params, deterministic)


def _policy(cfg: PPOConfig, observation_size, action_size: int, params, deterministic: bool):
    network = ppo_loop.build_network(
        network_factory(cfg), observation_size, action_size, cfg.normalize_observations
    )
    inference = ppo_networks.make_inference_fn(network)(params, deterministic=deterministic)
    return (lambda obs, rng: inference(obs, rng)[0]), params
