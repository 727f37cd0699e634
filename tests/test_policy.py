"""brax PPO through the compatibility shim, the policy-observation wrapper, policy checkpoints."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics
from target_env import TINY, TargetEnv

from mvt_jax import compat, evaluate, files
from mvt_jax.images import to_float_images, to_uint8
from mvt_jax.models.conv_vae import VAE
from mvt_jax.policy import ppo
from mvt_jax.policy.observation import PolicyObservation
from mvt_jax.tasks import group_study


def test_the_shim_replicates_along_a_device_axis():
    tree = {"a": jnp.arange(3.0), "b": jnp.float32(2.0)}
    devices = jax.local_devices()[:1]
    out = compat.device_put_replicated(tree, devices)
    assert out["a"].shape == (1, 3) and out["b"].shape == (1,)
    np.testing.assert_array_equal(jax.pmap(lambda t: t["a"] * t["b"])(out), [[0.0, 2.0, 4.0]])
    compat.patch_brax()
    assert hasattr(jax, "device_put_replicated")  # brax's PPO calls it


def test_a_replicated_state_does_not_retrace_brax_s_pmap_on_its_own_output():
    """brax feeds its pmapped training epoch the shim's replica, then the epoch's own output: the
    second call must hit the compile cache (it compiled the whole epoch twice before)."""
    traces = []

    def epoch(state):
        traces.append(1)
        return state + 1.0

    step = jax.pmap(epoch, axis_name=compat.BRAX_PMAP_AXIS)
    state = compat.device_put_replicated(jnp.zeros(3), jax.local_devices()[:1])
    for _ in range(3):
        state = step(state)
    assert len(traces) == 1
    np.testing.assert_array_equal(state, [[3.0, 3.0, 3.0]])


def test_brax_s_evaluator_compiles_its_rollout_once_across_evaluations():
    """brax's PPO evaluates the shim's replica first, then its training epochs' outputs; every
    evaluation must reuse the first one's program (under jax >= 0.10 it compiled a second one,
    ~20 s for the quick preset on a 2-core CPU, for a weak-typed normaliser leaf and an
    uncommitted env state)."""
    from brax import envs
    from brax.training import acting

    compat.patch_brax()
    devices = jax.local_devices()[:1]

    def first_replica(tree):  # what brax's _unpmap hands the evaluator
        return jax.tree.map(lambda x: x.addressable_shards[0].data.squeeze(0), tree)

    # A weak-typed scalar, like brax's initial normaliser std_eps.
    replica = compat.device_put_replicated({"w": jnp.zeros(1), "eps": 0.0}, devices)
    assert not any(leaf.weak_type for leaf in jax.tree.leaves(first_replica(replica)))

    def make_policy(p):
        return lambda obs, key: (obs["state"] * 0.0 + p["w"] + p["eps"], {})

    env = envs.training.wrap(TargetEnv(), episode_length=5)
    evaluator = acting.Evaluator(env, make_policy, 2, 5, 1, jax.random.PRNGKey(0))
    step = jax.pmap(lambda t: jax.tree.map(lambda x: x + 1.0, t), axis_name=compat.BRAX_PMAP_AXIS)
    for _ in range(3):
        evaluator.run_evaluation(first_replica(replica), {})
        replica = step(replica)  # a training epoch's output, as brax evaluates next
    assert evaluator._generate_eval_unroll._cache_size() == 1


def evaluations(records):
    """The records of brax's evaluations (the others report its training episodes)."""
    return [r for r in records if "eval/episode_reward" in r]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """PPO on the trivial task (through the shim), its folder and progress records."""
    folder = tmp_path_factory.mktemp("ppo")
    records = []
    policy_dir = ppo.train(TargetEnv(), TINY, folder, seed=0, log=records.append)
    return folder, policy_dir, records


def test_brax_steps_is_what_brax_ran(trained):
    folder, _, records = trained
    # TINY: 2 epochs of ceil(40,000 / (2 x 640)) = 32 iterations of 640 steps.
    assert ppo.brax_steps(TINY, TINY.num_timesteps) == 40_960
    assert ppo.latest_checkpoint(folder)[1] == 40_960 == max(r["step"] for r in records)
    exact = dataclasses.replace(TINY, num_timesteps=2 * 640 * 5)
    assert ppo.brax_steps(exact, exact.num_timesteps) == exact.num_timesteps
    gpu = dataclasses.replace(TINY, num_envs=2048, batch_size=256, num_minibatches=64,
                              unroll_length=10, num_evals=10)  # fmt: skip
    assert ppo.brax_steps(gpu, 2_400_000) == 9 * 2 * 163_840  # 2,949,120


def test_importing_the_project_keeps_mjx_s_warp_notice_off_stdout():
    # mujoco-mjx prints "Failed to import warp: ..." when Warp is absent; a fresh process shows
    # whether importing mvt_jax / envs (which import mjx first) keeps it out of users' output.
    code = "import mvt_jax, envs, mujoco.mjx; print('imported')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "imported"


def test_ppo_learns_the_trivial_task(trained):
    _, _, records = trained
    rewards = [r["eval/episode_reward"] for r in evaluations(records)]
    # Random actions in [-1, 1] score E[(a - t)^2] = 2/3 per step, i.e. about -13 per 20 steps.
    assert rewards[0] < -5.0
    assert rewards[-1] > -2.0, rewards
    # brax's training episodes are recorded too (the reward curve when evaluations are off):
    # about training_curve_points records, steps rising, the stochastic policy learning.
    train = [(r["step"], r["episode/sum_reward"]) for r in records if "episode/sum_reward" in r]
    assert TINY.training_curve_points // 2 <= len(train) <= TINY.training_curve_points + 1, train
    assert [s for s, _ in train] == sorted(s for s, _ in train)
    assert train[0][1] < -5.0 and train[-1][1] > -3.0, train


def test_the_reward_curve_draws_evaluations_and_training_episodes(trained, tmp_path):
    from mvt_jax import viz

    folder, _, _ = trained
    curves = ppo.REWARD_CURVES
    drawn = viz.ppo_curve(folder / "progress.jsonl", tmp_path / "curve.png", curves)
    assert drawn.stat().st_size > 0
    assert set(curves.values()) == {"eval/episode_reward", "episode/sum_reward"}
    # A run without brax's evaluations still gets its curve from the training episodes.
    only_training = tmp_path / "progress.jsonl"
    only_training.write_text('{"step": 10, "episode/sum_reward": -3.0}\n{"step": 20}\n')
    assert viz.ppo_curve(only_training, tmp_path / "train.png", curves).exists()
    only_training.write_text('{"step": 10, "training/sps": 5.0}\n')
    assert viz.ppo_curve(only_training, tmp_path / "none.png", curves) is None


def test_a_loaded_policy_reproduces_the_saved_actions(trained):
    folder, policy_dir, _ = trained
    policy, params = ppo.load_policy(policy_dir)
    obs = {"state": jnp.linspace(-1.0, 1.0, 7)[:, None]}
    actions = policy(obs, jax.random.PRNGKey(0))
    assert actions.shape == (7, 1)
    # The same params through brax's own network give identical actions.
    network = ppo.network_factory(TINY)(
        {"state": (1,)},
        1,
        preprocess_observations_fn=running_statistics.normalize,
    )
    reference = ppo.ppo_networks.make_inference_fn(network)(params, deterministic=True)
    np.testing.assert_array_equal(actions, reference(obs, jax.random.PRNGKey(1))[0])
    # ... and the policy tracks the target it sees.
    assert np.all(np.diff(actions[:, 0]) > 0), actions
    np.testing.assert_allclose(actions[:, 0], obs["state"][:, 0], atol=0.6)
    assert json.loads((policy_dir / "policy.json").read_text())["ppo"]["num_envs"] == 16
    assert ppo.latest_checkpoint(folder)[1] >= TINY.num_timesteps


def test_with_run_evals_off_the_env_is_reset_for_training_only_and_trains_the_same(
    trained, tmp_path
):
    """brax builds its Evaluator even with run_evals off, and the Evaluator resets its env when
    built (for the peg env: MJX, rendering and the encoder compiled for nothing). ppo hands it
    NothingToEvaluate instead: the real env is traced for the training reset alone, and the
    policy is bit for bit the one trained with brax's evaluations on."""
    resets = []

    class CountingResets(TargetEnv):
        def reset(self, rng):
            resets.append(rng.shape)
            return super().reset(rng)

    policy_dir = ppo.train(CountingResets(), dataclasses.replace(TINY, run_evals=False), tmp_path)
    assert len(resets) == 1, resets
    expected = jax.tree.leaves(ppo.load_policy(trained[1])[1])
    got = jax.tree.leaves(ppo.load_policy(policy_dir)[1])
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_staggered_episodes_start_out_of_phase_and_stay_so_the_eval_env_is_not_staggered():
    env = TargetEnv()
    wrap = ppo.training_wrapper(env)
    train_env = wrap(env, episode_length=20, action_repeat=1)
    eval_env = wrap(TargetEnv(), episode_length=20, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    state = jax.jit(train_env.reset)(keys)
    start = np.asarray(state.info["steps"]).astype(int)
    assert start.min() >= 0 and start.max() <= 19 and len(np.unique(start)) >= 15
    np.testing.assert_array_equal(np.asarray(jax.jit(eval_env.reset)(keys).info["steps"]), 0)
    step = jax.jit(train_env.step)
    action = jnp.zeros((256, 1))
    cut_at = np.full(256, -1)
    for t in range(1, 26):
        state = step(state, action)
        done = np.asarray(state.done) > 0
        cut_at[done & (cut_at < 0)] = t
    np.testing.assert_array_equal(cut_at, 20 - start)  # the first episode is cut early
    # then whole episodes, the phase kept (the count reads 20 on the step that cuts, 1 after)
    after = np.asarray(state.info["steps"]).astype(int)
    np.testing.assert_array_equal(after, (25 - cut_at - 1) % 20 + 1)


def test_in_a_staggered_run_training_episodes_start_cut_and_brax_s_evaluations_stay_whole(
    tmp_path,
):
    """A reward of 1 per step: an episode's reward is its length. brax's first training
    episodes end early (their mean length < 20), its evaluation episodes run all 20 steps."""

    class OnePerStep(TargetEnv):
        def step(self, state, action):
            return super().step(state, action).replace(reward=jnp.ones(()))

    records = []
    cfg = dataclasses.replace(
        TINY, stagger_episodes=True, num_timesteps=2560, num_evals=2, training_curve_points=4
    )
    policy_dir = ppo.train(OnePerStep(), cfg, tmp_path, seed=0, log=records.append)
    assert [r["eval/episode_reward"] for r in evaluations(records)] == [20.0, 20.0]
    training = [r["episode/sum_reward"] for r in records if "episode/sum_reward" in r]
    assert training[0] < 19.0 and training[-1] == 20.0, training
    assert json.loads((policy_dir / "policy.json").read_text())["ppo"]["stagger_episodes"]


def test_an_interrupted_run_resumes_from_its_last_checkpoint(trained, tmp_path):
    folder, _, _ = trained
    path, step = ppo.latest_checkpoint(folder)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / path.name).symlink_to(path)
    # Asking for 2 more iterations than were done: only those are trained.
    more = ppo.steps_per_iteration(TINY) * 2
    cfg = dataclasses.replace(TINY, num_timesteps=step + more, num_evals=2)
    # The killed run's log: what the checkpoint holds, then its evaluation of the checkpoint and
    # training past it (redone now), ending in a torn line.
    held = [r for r in files.read_jsonl(folder / "progress.jsonl") if r["step"] <= step]
    held = [r for r in held if not (r["step"] == step and "eval/episode_reward" in r)]
    stale = [{"step": step, "eval/episode_reward": 99.0}, {"step": step + 1, "stale": True}]
    log = "".join(json.dumps(r) + "\n" for r in held + stale) + '{"step": 9'
    (tmp_path / "progress.jsonl").write_text(log)
    records = []
    ppo.train(TargetEnv(), cfg, tmp_path, seed=0, log=records.append)
    # Its log is what the checkpoint held, then this run's records.
    assert files.read_jsonl(tmp_path / "progress.jsonl") == held + records
    # whose clock goes on from the time the checkpoint's steps took.
    assert records[0]["seconds"] > max(r["seconds"] for r in held)
    policy = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert policy["train_seconds"] > records[-1]["seconds"]
    records = evaluations(records)
    assert records[0]["step"] == step  # starts where the checkpoint left off
    assert records[0]["eval/episode_reward"] > -2.0  # with the trained policy
    assert records[-1]["step"] >= step + more
    # The resumed run's checkpoints count on from `step` and leave the first run's in place.
    assert ppo.latest_checkpoint(tmp_path)[1] == records[-1]["step"]
    assert (tmp_path / "checkpoints" / path.name).resolve() == path.resolve()
    assert list((tmp_path / "checkpoints").glob("from-*/[0-9]*"))


def test_the_adaptive_kl_schedule_moves_the_learning_rate_and_still_learns(tmp_path):
    """brax's adaptive-KL schedule (with TINY's gradient clipping) is wired through: the
    learning rate it reports leaves its start value, and PPO still solves the trivial task."""
    cfg = dataclasses.replace(TINY, learning_rate_schedule="adaptive_kl", desired_kl=0.01)
    records = []
    ppo.train(TargetEnv(), cfg, tmp_path, seed=0, log=records.append)
    rates = [r["training/learning_rate"] for r in records if "training/learning_rate" in r]
    assert rates and not np.allclose(rates, cfg.learning_rate), rates
    assert evaluations(records)[-1]["eval/episode_reward"] > -2.0, records[-1]


def test_a_late_learning_rate_trains_a_second_phase_from_the_first_one_s_checkpoint(tmp_path):
    """ppo.late_learning_rate: the steps after late_from x num_timesteps run as a second brax run
    resumed from the first one's checkpoint (saved under checkpoints/from-<N>/), and the policy
    still solves the trivial task."""
    cfg = dataclasses.replace(TINY, late_learning_rate=3e-4, late_from=0.5)
    assert ppo.phase(cfg, 0) == (20_000, TINY.learning_rate)
    assert ppo.phase(cfg, 20_480) == (40_000, 3e-4)
    assert ppo.phase(TINY, 0) == (40_000, TINY.learning_rate)
    records = []
    ppo.train(TargetEnv(), cfg, tmp_path, seed=0, log=records.append)
    steps = [r["step"] for r in records]
    assert steps == sorted(steps) and steps[-1] >= cfg.num_timesteps
    (second,) = (tmp_path / "checkpoints").glob("from-*")
    assert int(second.name.removeprefix("from-")) >= 20_000
    assert ppo.latest_checkpoint(tmp_path)[1] == steps[-1]
    assert evaluations(records)[-1]["eval/episode_reward"] > -2.0, records[-1]


def test_rollouts_in_chunks_meet_the_same_worlds_and_compile_once():
    """7 runs 3 at a time (3 chunks, the last padded) give exactly the one-call result, from as
    many traces of the program as the one call."""
    env, traces = TargetEnv(), {"whole": 0, "chunked": 0}

    def reward(name):
        def record(state):
            traces[name] += 1  # at trace time only
            return state.reward

        return record

    acts = [
        lambda state, key: state.obs["state"] + 0.1,
        lambda state, key: jax.random.uniform(key, (1,)),
    ]
    rng = jax.random.PRNGKey(3)
    whole = evaluate.policy_rollouts(env, acts, rng, 7, 4, reward("whole"), chunk=7)
    chunked = evaluate.policy_rollouts(env, acts, rng, 7, 4, reward("chunked"), chunk=3)
    assert chunked.shape == (2, 7, 4)
    np.testing.assert_array_equal(chunked, whole)
    np.testing.assert_allclose(whole[0], -0.01, rtol=1e-5)  # the first is off by 0.1 every step
    assert traces["chunked"] == traces["whole"] >= 1
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        evaluate.policy_rollouts(env, acts, rng, 7, 4, reward("whole"), chunk=0)


def test_bad_ppo_configs_are_refused_before_training():
    with pytest.raises(ValueError, match="ppo.observation"):
        dataclasses.replace(TINY, observation="rgb").validate()
    with pytest.raises(ValueError, match="multiple of ppo.num_envs"):
        dataclasses.replace(TINY, num_envs=24).validate()
    with pytest.raises(ValueError, match="num_timesteps"):
        dataclasses.replace(TINY, num_timesteps=0).validate()
    with pytest.raises(ValueError, match="learning_rate_schedule"):
        dataclasses.replace(TINY, learning_rate_schedule="cosine").validate()
    with pytest.raises(ValueError, match="max_grad_norm"):
        dataclasses.replace(TINY, max_grad_norm=-1.0).validate()
    with pytest.raises(ValueError, match="late_learning_rate"):
        dataclasses.replace(TINY, late_learning_rate=-1e-4).validate()
    with pytest.raises(ValueError, match="training_curve_points"):
        dataclasses.replace(TINY, training_curve_points=-1).validate()
    with pytest.raises(ValueError, match="late_from"):
        dataclasses.replace(TINY, late_from=1.0).validate()
    with pytest.raises(ValueError, match="ppo.select must be one of"):
        dataclasses.replace(TINY, select="best").validate()
    with pytest.raises(ValueError, match="needs brax's evaluations"):
        dataclasses.replace(TINY, select="best_eval", run_evals=False).validate()
    with pytest.raises(ValueError, match="gae_lambda"):
        dataclasses.replace(TINY, gae_lambda=1.5).validate()


def test_the_best_checkpoint_is_the_one_brax_scored_highest(tmp_path):
    """Steps count across resumed runs (from-<N>/), a record without a checkpoint (the initial
    evaluation, or a deleted one) is passed over, and a re-evaluated step keeps its later score."""
    for name in (
        "000000000010",
        "from-000000000020/000000000010",
        "from-000000000020/000000000020",
    ):
        (tmp_path / "checkpoints" / name).mkdir(parents=True)
        (tmp_path / "checkpoints" / name / "ppo_network_config.json").write_text("{}")
    rewards = [(0, 50.0), (10, 1.0), (20, 9.0), (20, 2.0), (30, 5.0), (40, 4.0)]
    (tmp_path / "progress.jsonl").write_text(
        "".join(json.dumps({"step": s, "eval/episode_reward": r}) + "\n" for s, r in rewards)
    )
    assert [step for step, _ in ppo.checkpoints(tmp_path)] == [10, 30, 40]
    path, step, reward = ppo.best_checkpoint(tmp_path)
    assert (step, reward) == (30, 5.0)
    assert path == tmp_path / "checkpoints" / "from-000000000020" / "000000000010"
    assert ppo.latest_checkpoint(tmp_path)[1] == 40


def test_policy_observation_refuses_bad_kinds():
    with pytest.raises(ValueError, match="needs an encoder"):
        PolicyObservation(TargetEnv(), "latent")
    with pytest.raises(ValueError, match="observation must be"):
        PolicyObservation(TargetEnv(), "rgb")


def test_the_latent_observation_is_the_frozen_encoder_of_the_rendered_frame(group_env, tmp_path):
    """On the group env: obs['state'] == mean of q(z | quantised frame), pixels dropped, actions
    scaled to rad per step, and the baselines' observations."""
    cfg = group_study.StudyConfig()
    shape = (group_env.config.image_size,) * 2
    model = group_study.build_model("vae1", cfg, shape)
    params = group_study.init_params(model, shape, seed=0)
    group_study.save_checkpoint(tmp_path / "vae1", "vae1", cfg, shape, params, {})
    encode, latent = group_study.frozen_encoder(tmp_path / "vae1")
    env = PolicyObservation(group_env, "latent", encode, action_scale=np.pi)
    assert env.observation_size == {"state": (latent,)}

    key = jax.random.PRNGKey(3)
    raw, wrapped = jax.jit(group_env.reset)(key), jax.jit(env.reset)(key)
    assert set(wrapped.obs) == {"state"}
    frame = to_float_images(to_uint8(raw.obs["pixels/rgb"]))[None]
    expected = model.apply(params, frame, method=VAE.encode)[0]
    np.testing.assert_allclose(env.observe(raw.obs)["state"], expected, rtol=1e-5, atol=1e-6)
    # reset renders the frame inside another compiled program, whose rounding may move a pixel
    # to the neighbouring uint8 level (seen at -O0: z moved by 3e-5); another reset's frame
    # moved z by 0.027, other params by 0.55.
    np.testing.assert_allclose(wrapped.obs["state"], expected, atol=2e-4)
    # The encoder is frozen: no gradient reaches its params through the observation.
    grad = jax.grad(lambda img: jnp.sum(env.observe({"pixels/rgb": img})["state"]))(
        raw.obs["pixels/rgb"]
    )
    assert not np.any(np.asarray(grad))

    # PPO's action 0.5 in [-1, 1] is a command of pi / 2 rad in the env.
    stepped = jax.jit(env.step)(wrapped, jnp.array([0.5]))
    direct = jax.jit(group_env.step)(raw, jnp.array([np.pi / 2]))
    np.testing.assert_allclose(
        stepped.pipeline_state.data.qpos, direct.pipeline_state.data.qpos, atol=1e-6
    )
    privileged = PolicyObservation(group_env, "privileged").observe(raw.obs)
    np.testing.assert_array_equal(privileged["state"], raw.obs["privileged_state"])
    pixels = PolicyObservation(group_env, "pixels").observe(raw.obs)
    assert set(pixels) == {"pixels/rgb"} and pixels["pixels/rgb"].shape == (*shape, 3)


def test_select_best_eval_keeps_the_best_scored_checkpoint(trained, tmp_path):
    """A finished run with ppo.select=best_eval saves the params of brax's best evaluation, not
    the last ones (here the progress file ranks the first checkpoint highest)."""
    folder, _, _ = trained
    found = ppo.checkpoints(folder)
    assert len(found) >= 2
    (tmp_path / "checkpoints").mkdir()
    for _, path in found:
        (tmp_path / "checkpoints" / path.name).symlink_to(path)
    (tmp_path / "progress.jsonl").write_text(
        "".join(
            json.dumps({"step": step, "eval/episode_reward": 10.0 if i == 0 else -1.0}) + "\n"
            for i, (step, _) in enumerate(found)
        )
    )
    cfg = dataclasses.replace(TINY, num_timesteps=found[-1][0], select="best_eval")
    saved = ppo.train(TargetEnv(), cfg, tmp_path, seed=0)  # nothing left to train
    selected = json.loads((saved / "policy.json").read_text())["selected"]
    assert selected["step"] == found[0][0] and selected["eval_reward"] == 10.0
    first = ppo.ppo_checkpoint.load(found[0][1])
    kept = ppo.load_policy(saved)[1]
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(kept), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_finished_run_without_a_saved_policy_saves_its_last_checkpoint(trained, tmp_path):
    folder, policy_dir, _ = trained
    path, step = ppo.latest_checkpoint(folder)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / path.name).symlink_to(path)
    cfg = dataclasses.replace(TINY, num_timesteps=step)
    assert not files.is_finished(tmp_path)
    saved = ppo.train(TargetEnv(), cfg, tmp_path, seed=0)  # nothing left to train
    assert files.is_finished(tmp_path)  # marked once policy/ is saved: reused from now on
    obs = {"state": jnp.linspace(-1.0, 1.0, 5)[:, None]}
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(
        ppo.load_policy(saved)[0](obs, key), ppo.load_policy(policy_dir)[0](obs, key)
    )

    class Untouched(TargetEnv):
        def reset(self, rng):
            raise AssertionError("a finished run must be reused, not trained again")

    assert ppo.train(Untouched(), cfg, tmp_path, seed=0) == saved
