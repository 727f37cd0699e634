"""The one-command pipeline behind train.py: a run folder and its stages.

Stages (group task): `collect` the expert dataset, `pretrain` the study's models, `ppo` on what
each entry of `policies` sees (the frozen latent of the `ppo.encoder` model; the privileged
state or the pixels as baselines), `evaluate` everything in closed loop beside the perfect and
random policies, then write report.md. Each stage is skipped when its output already exists in the
run folder, so re-running on the same folder resumes instead of starting over (a study model
interrupted mid-training continues from its last mid-training save, PPO from its newest
checkpoint).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from envs.conversation import ConversationConfig
from envs.group_orientation import GroupConfig, GroupOrientation
from mvt_jax import config as config_lib
from mvt_jax import evaluate, files, group_study, peg_pipeline, viz
from mvt_jax.config import require
from mvt_jax.data import group as group_data
from mvt_jax.data import store
from mvt_jax.models.conv_vae import VAEConfig
from mvt_jax.policy import ppo
from mvt_jax.policy.observation import OBSERVATIONS, PolicyObservation, frozen_encoder
from mvt_jax.run_folder import StageClock, log_metrics, open_run, train_ppo, write_report

TASKS = ("group", "peg")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "group"
    preset: str = "quick"
    run_dir: str = ""  # empty: runs/<task>-<date>-<id>
    seed: int = 0
    env: GroupConfig = dataclasses.field(default_factory=GroupConfig)
    data: group_data.GroupDataConfig = dataclasses.field(default_factory=group_data.GroupDataConfig)
    study: group_study.StudyConfig = dataclasses.field(default_factory=group_study.StudyConfig)
    # PPO runs, by what the policy sees (mvt_jax.policy.observation.OBSERVATIONS); () skips PPO.
    policies: tuple[str, ...] = ("latent",)
    ppo: ppo.PPOConfig = dataclasses.field(default_factory=ppo.PPOConfig)
    eval: evaluate.EvalConfig = dataclasses.field(default_factory=evaluate.EvalConfig)

    def validate(self) -> None:
        require(self.task == "group", f"TrainConfig is the group task, got task={self.task!r}")
        require(
            self.preset in PRESETS, f"preset must be one of {list(PRESETS)}, got {self.preset!r}"
        )
        self.env.validate()
        self.data.validate()
        devices = jax.local_device_count()
        require(
            self.data.num_runs % devices == 0,
            f"data.num_runs={self.data.num_runs} must be divisible by the {devices} local devices "
            "(collection splits the runs over them)",
        )
        self.study.validate()
        unknown = [k for k in self.policies if k not in OBSERVATIONS]
        require(not unknown, f"policies: unknown {unknown}; choose from {list(OBSERVATIONS)}")
        if self.policies:
            self.ppo.validate()
        if "latent" in self.policies:
            require(
                self.ppo.encoder in self.study.models and self.ppo.encoder != "cnn",
                f"ppo.encoder={self.ppo.encoder!r} must be a VAE of study.models "
                f"{list(self.study.models)}",
            )
        self.eval.validate()


def _preset(name: str, **fields) -> TrainConfig:
    return dataclasses.replace(TrainConfig(preset=name), **fields)


# Named presets. The CPU presets train one model; `paper` and `gpu` are for an accelerator.
# 32x32 images keep the smoke test fast, but the joint VAE never learns the speaker's direction
# from them (every CPU run at 32x32 stayed at chance; at 64x64 the same settings reach 0.62-0.65
# of perfect, RESULTS.md), so the `quick` default pays for 64x64 (~9 s per VAE epoch on 2 cores).
_SMOKE_ENV = GroupConfig(image_size=32, conversation=ConversationConfig(saliency_grid=16))
_QUICK_ENV = GroupConfig(image_size=64, conversation=ConversationConfig(saliency_grid=16))
# The action decoder outputs (cos, sin) of the action instead of the report's one angle: it
# left chance 3-6 epochs sooner (4 runs on two datasets) and ended at about half the angle
# head's validation action loss (RESULTS.md, session 29).
QUICK_VAE = VAEConfig(
    upsampling="subpixel", decoder_channels=32, deconv_features=(32, 16), action_head="vector"
)
# The group settings that learn (RESULTS.md): Adam 1e-3, a KL weight of 1e-4 (the report's 8
# against a per-pixel image MSE collapses q(z|x) onto the prior, so z carries nothing) and the
# periodic action loss (0.73 of perfect against MSE's 0.58 for the same CNN on CPU).
_LEARNING_STUDY = {"learning_rate": 1e-3, "kl_weight": 1e-4, "action_loss": "wrapped"}
# PPO at GPU scale: 4,096 envs, 40,960 env steps per iteration, 32 minibatches x 4 updates each.
# Learning rate 3e-4 as in `quick`: at 1e-3 the latent policy plateaued at 0.62 of perfect on an
# H200 (RESULTS.md, session 7) and on CPU even the privileged state reached only 0.26.
_GPU_PPO = ppo.PPOConfig(
    num_timesteps=3_000_000,
    num_envs=4096,
    # Small minibatches with the gradient clipped at 1.0: 16 of 256 scored 0.89 of perfect
    # against 0.61 for 4 of 1,024 unclipped (session 13); 32 of 128 scored 0.87-0.90 in four
    # runs (mean 0.885) against 0.81-0.91 in six (mean 0.85) for 16 of 256, PPO seeds 0-2 on
    # two VAEs (RESULTS.md, sessions 13 and 20).
    batch_size=128,
    num_minibatches=32,
    max_grad_norm=1.0,
    learning_rate=3e-4,
    num_evals=5,
    num_eval_envs=256,
    # brax's in-training evaluations took ~30 s of PPO's 76 s here (RESULTS.md, session 13);
    # the evaluate stage scores the policy anyway.
    run_evals=False,
)
PRESETS = {
    "cpu-smoke": lambda: _preset(
        "cpu-smoke",
        env=_SMOKE_ENV,
        data=group_data.GroupDataConfig(num_runs=8, steps_per_run=16, zero_action_target=20),
        study=group_study.StudyConfig(
            models=("vae1", "cnn"), epochs=1, image_epochs=1, batch_size=16
        ),
        ppo=ppo.PPOConfig(
            num_timesteps=320,
            num_envs=8,
            episode_length=20,
            unroll_length=5,
            batch_size=8,
            num_minibatches=4,
            num_updates_per_batch=1,
            num_evals=2,
            num_eval_envs=4,
            policy_layers=(16, 16),
            value_layers=(16, 16),
        ),
        eval=evaluate.EvalConfig(runs=3, steps=50),
    ),
    # The CPU default (meant for 10 minutes on 2 cores: 6 min 41 s to 7 min 26 s on an AMD EPYC
    # in session 31, 8 min 28 s to 15 min 20 s on a drifting Xeon in sessions 18-30): the joint VAE
    # (procedure 1), then PPO on its latent. Sub-pixel upsampling trains the VAE ~2x faster than
    # transposed convolutions on a CPU, and a decoder of half the report's widths ~1.7x faster
    # again (RESULTS.md, sessions 6, 7, 17 and 18).
    "quick": lambda: _preset(
        "quick",
        env=_QUICK_ENV,
        data=group_data.GroupDataConfig(num_runs=50),
        # No L2 on the convolutions: with the report's 5e-4 the VAE sat at chance for its first
        # 14-22 epochs (4 runs), without it for 11-12 (3 seeds), ending at a validation action
        # loss of 0.32-0.39 against 0.37-0.86 (RESULTS.md, session 18). 30 epochs even with the
        # vector action head: on a second dataset 20 of them scored 0.51 (PPO 0.37) of perfect
        # against 0.69 (0.63) for 30, the angle head's 30 0.62 (0.61) (RESULTS.md, session 29).
        study=group_study.StudyConfig(
            models=("vae1",), epochs=30, vae=QUICK_VAE, **_LEARNING_STUDY, l2=0.0
        ),
        # PPO at 3e-4: at 1e-3 it reached 0.26 of perfect even on the privileged state, 0.98 at
        # 3e-4; on the latent 0.61 against 0.54 (RESULTS.md, session 7). The gradient clipped at
        # 1.0, as in `gpu`: unclipped, the training episodes' reward fell 23-62% from its peak in
        # 3 of 6 runs (seeds 0-2, 200k and 400k steps; 0.25-0.61 of perfect), clipped it rose to
        # the end in all 3 and 200k steps scored 0.53-0.58 (RESULTS.md, session 28). Without brax's
        # evaluations (their compiles and runs took ~64 s of a 601 s PPO stage on 2 cores,
        # RESULTS.md session 27): the curve shows the training episodes, the evaluate stage
        # scores the policy.
        ppo=ppo.PPOConfig(
            num_timesteps=200_000,
            num_evals=5,
            learning_rate=3e-4,
            max_grad_norm=1.0,
            run_evals=False,
        ),
    ),
    # Ma's study as the report ran it (all four models, 150 epochs, Adam 1e-4, KL weight 8,
    # ReLU image output) at 64x64, then PPO (4,096 envs) on the latent, privileged state, pixels.
    "paper": lambda: _preset(
        "paper",
        policies=("latent", "privileged", "pixels"),
        ppo=_GPU_PPO,
    ),
    # The one-command GPU pipeline (issue 4: data, VAE, PPO, evaluation in minutes): 64x64, 4x the
    # report's data, the joint VAE with the settings that learn (0.85 of perfect at 60 epochs on
    # an H200, RESULTS.md session 7), PPO on its latent at 4,096 envs. The vector action head:
    # PPO on its latent scored 0.94 / 0.97 / 0.98 of perfect over PPO seeds 0-2 (0.95-0.96 over
    # 50 runs) against the angle head's 0.87-0.90 (RESULTS.md, sessions 20 and 42).
    "gpu": lambda: _preset(
        "gpu",
        data=group_data.GroupDataConfig(num_runs=400, zero_action_target=2000),
        study=group_study.StudyConfig(
            models=("vae1",),
            epochs=60,
            batch_size=256,
            vae=VAEConfig(action_head="vector"),
            **_LEARNING_STUDY,
        ),
        ppo=_GPU_PPO,
    ),
}


def task_of(overrides) -> str:
    """The task an override list asks for (`task=...`, the last one wins); group by default."""
    task = "group"
    for item in overrides:
        key, _, value = item.partition("=")
        if key.strip() == "task":
            task = value.strip()
    require(task in TASKS, f"task must be one of {TASKS}, got {task!r}")
    return task


def make_config(
    preset: str = "quick", overrides: tuple[str, ...] | list[str] = ()
) -> TrainConfig | peg_pipeline.PegTrainConfig:
    """The task's named preset with dotted overrides applied, validated (before anything is
    jitted). `task=peg` among the overrides selects the peg task's config and presets."""
    if task_of(overrides) == "peg":
        return peg_pipeline.make_config(preset, overrides)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
    cfg = config_lib.apply_overrides(PRESETS[preset](), overrides)
    cfg.validate()
    return cfg


def stage_collect(folder: Path, cfg: TrainConfig) -> tuple[dict[str, np.ndarray], dict]:
    """Collects (or reloads) the task's expert dataset into folder/data/."""
    path = folder / "data" / "group_dataset"
    if store.exists(path):
        arrays, meta = store.load(path)
        print(f"[collect] reusing {path}.npz ({arrays['action'].size} samples)")
        return arrays, meta
    start = time.perf_counter()
    arrays, counts = group_data.collect(cfg.env, cfg.data, cfg.seed, progress=True)
    seconds = time.perf_counter() - start
    meta = {
        "task": cfg.task,
        "seed": cfg.seed,
        "env": config_lib.to_dict(cfg.env),
        "data": config_lib.to_dict(cfg.data),
        "counts": counts,
        "collect_seconds": seconds,
    }
    meta = store.save(path, arrays, meta)
    collected = sum(v for k, v in counts.items() if k.endswith("/collected"))
    log_metrics(
        folder,
        {
            "stage": "collect",
            "data/samples": int(arrays["action"].size),
            "data/collected": collected,
            "data/seconds": seconds,
            "data/samples_per_s": collected / seconds,
        },
    )
    return arrays, meta


def summarise_dataset(arrays: dict[str, np.ndarray], meta: dict) -> str:
    """A few lines about a collected dataset, for the terminal and report.md."""
    probs = meta["data"]["heading_reset_probs"]
    lines = []
    for i, p in enumerate(probs):
        c = meta["counts"]
        actions = arrays["action"][arrays["source"] == i]
        lines.append(
            f"p={p}: {c[f'p{p}/collected']} samples collected, {c[f'p{p}/zero_collected']} zero "
            f"actions -> kept {c[f'p{p}/kept']} ({c[f'p{p}/zero_kept']} zero); "
            f"|action| mean {np.abs(actions).mean():.3f} rad, max {np.abs(actions).max():.3f} rad"
        )
    image = arrays["image"]
    lines.append(
        f"images {image.shape[1]}x{image.shape[2]}x{image.shape[3]} {image.dtype}, "
        f"{arrays['action'].size} samples in all"
    )
    return "\n".join(lines)


def stage_pretrain(
    folder: Path, cfg: TrainConfig, arrays: dict, only: tuple[str, ...] | None = None
) -> dict[str, Path]:
    """Trains (or reuses) the models of cfg.study.models (those in `only`, if given); figures
    per model. Returns the checkpoints that exist."""
    checkpoints = group_study.train_models(
        arrays,
        cfg.study,
        folder / "checkpoints",
        cfg.seed,
        log=lambda r: log_metrics(folder, r),
        only=only,
    )
    for name, path in checkpoints.items():
        curves = folder / "figures" / f"{name}_losses.png"
        if curves.exists():  # drawn by the call (or the process) that trained it
            continue
        history = json.loads((path / "history.json").read_text())
        viz.loss_curves(history, curves, title=name)
        if name.startswith("vae"):
            viz.vae_figures(path, arrays, folder / "figures")
    return checkpoints


def policy_env(
    cfg: TrainConfig, kind: str, checkpoints: dict[str, Path], env: GroupOrientation | None = None
) -> PolicyObservation:
    """The task's env (`env`, or a new one) as PPO of `kind` sees it, actions scaled from
    [-1, 1] to rad per step."""
    encode = frozen_encoder(checkpoints[cfg.ppo.encoder])[0] if kind == "latent" else None
    return PolicyObservation(
        env or GroupOrientation(cfg.env), kind, encode, action_scale=cfg.env.max_angular_speed
    )


def stage_ppo(folder: Path, cfg: TrainConfig, checkpoints: dict[str, Path]) -> dict[str, Path]:
    """Trains (or reuses, or resumes) PPO for every entry of cfg.policies -> {name: folder}."""
    trained = {}
    for kind in cfg.policies:
        name = f"ppo-{kind}"
        run_cfg = dataclasses.replace(cfg.ppo, observation=kind)
        env = policy_env(cfg, kind, checkpoints)
        trained[name] = train_ppo(folder, name, env, run_cfg, folder / "ppo" / kind, cfg.seed)
    return trained


def ppo_policy(env: PolicyObservation, policy_dir: Path) -> evaluate.Policy:
    """A saved PPO policy acting on the raw env observation of one world (deterministic)."""
    act, _ = ppo.load_policy(policy_dir)
    return lambda obs, rng: env.action_scale * act(env.observe(obs), rng)


def run_policies(
    cfg: TrainConfig,
    env: GroupOrientation,
    checkpoints: dict[str, Path],
    policies: dict[str, Path],
) -> dict[str, evaluate.Policy]:
    """{name: policy on env's raw observations}: perfect, random, every study model and every
    PPO policy of a run."""
    scored = {
        "perfect": evaluate.perfect_policy(cfg.env),
        "random": evaluate.uniform_random_policy(cfg.env),
    }
    for name, checkpoint in checkpoints.items():
        scored[name] = group_study.checkpoint_policy(checkpoint)[1]
    for name, policy_dir in policies.items():
        kind = name.removeprefix("ppo-")
        scored[name] = ppo_policy(policy_env(cfg, kind, checkpoints, env), policy_dir)
    return scored


def score_run(
    cfg: TrainConfig,
    checkpoints: dict[str, Path],
    policies: dict[str, Path],
    eval_cfg: evaluate.EvalConfig | None = None,
    env: GroupOrientation | None = None,
    scored: dict[str, evaluate.Policy] | None = None,
) -> list[dict]:
    """Closed-loop scores of run_policies (or `scored`, built by it for `env`), all on the same
    worlds (same seed), with each trained policy's training time."""
    env = env or GroupOrientation(cfg.env)
    scored = scored or run_policies(cfg, env, checkpoints, policies)
    rewards = evaluate.step_rewards(env, scored, eval_cfg or cfg.eval, cfg.seed)
    rows = evaluate.score_table({name: r.sum(-1) for name, r in rewards.items()})
    for row in rows:
        row["cumulative_by_step"] = evaluate.mean_cumulative_reward(rewards[row["policy"]])
        meta_path = checkpoints.get(row["policy"], Path("-")) / "model.json"
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            row["train_seconds"] = meta["train_seconds"]
            # Checkpoints written before study.action_loss existed name it for MSE.
            best = meta.get("best_val_action_loss", meta.get("best_val_action_mse"))
            row["best_val_action_loss"] = best
        if row["policy"] in policies:
            meta = json.loads((policies[row["policy"]] / "policy.json").read_text())
            row["train_seconds"] = meta["train_seconds"]
    return rows


def stage_evaluate(
    folder: Path, cfg: TrainConfig, checkpoints: dict[str, Path], policies: dict[str, Path]
) -> list[dict]:
    """score_run into folder/eval.json (reused when it scored the same policies)."""
    path = folder / "eval.json"
    if path.exists():
        rows = json.loads(path.read_text())["rows"]
        if [r["policy"] for r in rows] == ["perfect", "random", *checkpoints, *policies]:
            print(f"[eval] reusing {path}")
            return rows
    rows = score_run(cfg, checkpoints, policies)
    title = f"mean of {cfg.eval.runs} runs"
    figure = folder / "figures" / REWARD_FIGURE
    viz.step_curves(rows, "cumulative_by_step", "cumulative reward", figure, title)
    files.write_json(path, {"runs": cfg.eval.runs, "steps": cfg.eval.steps, "rows": rows})
    log_metrics(
        folder, {"stage": "eval", **{f"eval/{r['policy']}/median": r["median"] for r in rows}}
    )
    return rows


def load_run(folder: Path):
    """(config, study checkpoints or peg representations, PPO policy folders) of a run folder."""
    folder = Path(folder)
    path = folder / "config.json"
    if not path.exists():
        raise ValueError(f"{folder} is not a run folder (no config.json)")
    saved = json.loads(path.read_text())
    if saved.get("task") == "peg":
        return peg_pipeline.load_run(folder)
    cfg = config_lib.from_dict(TrainConfig, saved)
    checkpoints = group_study.existing_checkpoints(folder / "checkpoints", cfg.study.models)
    policies = {
        f"ppo-{k}": ppo.policy_folder(folder / "ppo" / k)
        for k in cfg.policies
        if (ppo.policy_folder(folder / "ppo" / k) / "policy.json").exists()
    }
    return cfg, checkpoints, policies


STAGES = ("collect", "pretrain", "ppo", "evaluate")
REWARD_FIGURE = "cumulative_reward.png"  # each policy's cumulative reward against step


def check_models(cfg, models: tuple[str, ...] | None) -> None:
    """ValueError unless every name in `models` is one of cfg.study.models."""
    if isinstance(cfg, peg_pipeline.PegTrainConfig):
        require(not models, "--models selects group-study models; the peg task has none")
        return
    unknown = [m for m in models or () if m not in cfg.study.models]
    require(not unknown, f"models {unknown} are not in study.models {list(cfg.study.models)}")


def train(
    cfg,
    folder: Path | None = None,
    stop_after: str = "evaluate",
    models: tuple[str, ...] | None = None,
) -> Path:
    """Runs the stages up to `stop_after` into the run folder (see open_run); returns it.

    `models` trains only those of cfg.study.models in this call, so that several processes can
    share the pretrain stage of one run folder; evaluation then waits for a call that finds
    every checkpoint.
    """
    if isinstance(cfg, peg_pipeline.PegTrainConfig):
        check_models(cfg, models)
        return peg_pipeline.train(cfg, folder or open_run(cfg), stop_after)
    cfg.validate()
    require(stop_after in STAGES, f"stop_after must be one of {STAGES}, got {stop_after!r}")
    check_models(cfg, models)
    folder = folder or open_run(cfg)
    print(f"run folder: {folder}")
    with StageClock(folder) as clock:
        with clock.stage("collect"):
            arrays, meta = stage_collect(folder, cfg)
        summary = summarise_dataset(arrays, meta)
        print(summary)
        figure = folder / "figures" / "dataset.png"
        if not figure.exists():  # once per run, not per resuming or parallel process
            viz.dataset_figure(arrays, meta["data"]["heading_reset_probs"], folder / "figures")
        if stop_after == "collect":
            return folder
        with clock.stage("pretrain"):
            checkpoints = stage_pretrain(folder, cfg, arrays, only=models)
        missing = [m for m in cfg.study.models if m not in checkpoints]
        if stop_after == "pretrain" or missing:
            if missing and stop_after != "pretrain":
                print(f"[eval] waiting for {missing}: run again without --models to evaluate")
            return folder
        with clock.stage("ppo"):
            policies = stage_ppo(folder, cfg, checkpoints)
        if stop_after == "ppo":
            return folder
        with clock.stage("evaluate"):
            rows = stage_evaluate(folder, cfg, checkpoints, policies)
        table = evaluate.format_table(rows, cfg.eval.steps)
        print(table)
        timing = clock.table()
        write_report(
            folder,
            f"preset `{cfg.preset}`, seed {cfg.seed}",
            summary,
            f"![dataset]({figure.relative_to(folder)})\n\n"
            + f"## Closed-loop scores ({cfg.eval.runs} runs x {cfg.eval.steps} steps)\n\n"
            + evaluate.markdown_table(rows)
            + "\n\n"
            + viz.figure_link(folder, REWARD_FIGURE, "cumulative reward"),
            (figure.name, REWARD_FIGURE),
            timing,
        )
        return folder
