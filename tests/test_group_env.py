"""The group-orientation environment: shapes, physics, reward, rendering, policies."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import NUM_WORLDS, SMALL_GROUP

from envs import group_view
from envs.group_orientation import (
    HEADING_ERROR,
    PRIVILEGED_FIELDS,
    GroupConfig,
    GroupOrientation,
    alignment_reward,
    expert_action,
)
from mvt_jax import evaluate
from mvt_jax.render import raster2d
from mvt_jax.tasks import group


def test_reset_and_step_shapes_dtypes_under_vmap(group_states):
    size = SMALL_GROUP.image_size
    for state in group_states:
        assert state.obs["pixels/rgb"].shape == (NUM_WORLDS, size, size, 3)
        assert state.obs["pixels/rgb"].dtype == jnp.float32
        assert state.obs["privileged_state"].shape == (NUM_WORLDS, len(PRIVILEGED_FIELDS))
        assert state.reward.shape == state.done.shape == (NUM_WORLDS,)
        assert state.info["expert_action"].shape == (NUM_WORLDS, 1)
        for leaf in jax.tree.leaves(state):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert np.all(np.isfinite(np.asarray(leaf)))
        image = np.asarray(state.obs["pixels/rgb"])
        assert image.min() >= 0.0 and image.max() <= 1.0


def test_metrics_keys_fixed_at_reset(group_states):
    state0, state1 = group_states
    assert set(state0.metrics) == set(state1.metrics)
    assert {"reward/alignment", "reward/bonus"} <= set(state1.metrics)


def test_step_is_traced_once(group_batched, group_states):
    _, step = group_batched
    state = group_states[1]
    for _ in range(3):  # chex.assert_max_traces raises on a second trace
        state = step(state, jnp.full((NUM_WORLDS, 1), 0.3, jnp.float32))
    jax.block_until_ready(state)


def test_turn_command_moves_heading_exactly_and_robot_stays_in_place(group_batched, group_states):
    _, step = group_batched
    state = group_states[1]
    commands = jnp.array([[1.5], [-2.0], [0.0], [3.0]])
    qpos0 = np.asarray(state.pipeline_state.data.qpos)
    for _ in range(5):
        state = step(state, commands)
    qpos = np.asarray(state.pipeline_state.data.qpos)
    np.testing.assert_allclose(qpos[:, 2] - qpos0[:, 2], 5 * np.asarray(commands[:, 0]), atol=2e-3)
    np.testing.assert_allclose(qpos[:, :2], qpos0[:, :2], atol=1e-5)


def test_reward_at_hand_computed_angles():
    cfg = GroupConfig(bonus=0.5)
    cases = [  # (error, command) -> exp(-d^2) + bonus
        (0.0, 0.0, 1.0 + 0.5),
        (0.1, 0.0, math.exp(-0.01) + 0.5),
        (0.1, 0.2, math.exp(-0.01)),
        (math.radians(11), 0.0, math.exp(-(math.radians(11) ** 2))),
        (math.pi, 0.0, math.exp(-(math.pi**2))),
        (-1.0, -1.0, math.exp(-1.0)),
    ]
    for error, command, expected in cases:
        alignment, bonus = alignment_reward(jnp.float32(error), jnp.float32(command), cfg)
        assert float(alignment + bonus) == pytest.approx(expected, rel=1e-5)


def test_expert_action_thresholds_and_clips():
    cfg = GroupConfig(max_angular_speed=1.0)
    errors = jnp.array([0.0, 0.17, -0.17, 0.18, -0.5, 2.0, -3.0])
    expected = [0.0, 0.0, 0.0, 0.18, -0.5, 1.0, -1.0]
    np.testing.assert_allclose(expert_action(errors, cfg), expected, atol=1e-6)


def test_step_reward_matches_privileged_error(group_batched, group_states):
    """Commanding the expert action lands on the observed speaker: reward 1 (+ bonus if 0)."""
    _, step = group_batched
    state = group_states[1]
    action = state.info["expert_action"]
    nxt = step(state, action)
    turned = np.asarray(action[:, 0]) != 0.0
    expected = np.where(turned, 1.0, 1.0 + SMALL_GROUP.bonus)
    # A world already within 10 deg keeps its small error: exp(-d^2) is just below 1.
    error = np.asarray(state.obs["privileged_state"][:, HEADING_ERROR])
    expected = np.where(turned, expected, np.exp(-(error**2)) + SMALL_GROUP.bonus)
    np.testing.assert_allclose(np.asarray(nxt.reward), expected, atol=1e-3)


def test_speaker_is_drawn_where_it_stands(group_env, group_states):
    size, state = 64, group_states[0]
    render = jax.jit(
        jax.vmap(
            lambda robot, heading, people, c: group_view.render_group(
                size, group_env.half_extent, SMALL_GROUP.ospace_radius, robot, heading, people, c
            )
        )
    )
    data = state.pipeline_state.data
    conversation = state.pipeline_state.conversation.replace(
        show_saliency=jnp.zeros(NUM_WORLDS, bool), show_wave=jnp.zeros(NUM_WORLDS, bool)
    )
    images = np.asarray(
        render(data.qpos[:, :2], data.qpos[:, 2], data.mocap_pos[:, :, :2], conversation)
    )
    for w in range(NUM_WORLDS):
        red = (images[w, ..., 0] > 0.6) & (images[w, ..., 1] < 0.35) & (images[w, ..., 2] < 0.35)
        rows, cols = np.nonzero(red)
        assert rows.size > 10
        speaker_xy = data.mocap_pos[w, conversation.speaker[w], :2]
        col, row = np.asarray(raster2d.world_to_pixel(speaker_xy, size, group_env.half_extent))
        assert abs(cols.mean() - col) < 1.0 and abs(rows.mean() - row) < 1.0


def test_perfect_policy_near_maximum_and_3x_random(group_env):
    runs, steps = 4, 100
    policies = {
        "perfect": group.perfect_policy(SMALL_GROUP),
        "random": group.uniform_random_policy(SMALL_GROUP),
    }
    cfg = evaluate.EvalConfig(runs=runs, steps=steps)
    returns = evaluate.score_policies(group_env, policies, cfg, seed=1)
    perfect, random = returns["perfect"], returns["random"]
    best = steps * (1.0 + SMALL_GROUP.bonus)
    # The perfect policy only loses the bonus on the step after each change of speaker.
    assert np.all(perfect > 0.7 * best)
    assert np.median(perfect) >= 3.0 * np.median(random)
    # Scored together (one program, a switch per policy) = scored alone on the same worlds.
    alone = evaluate.cumulative_rewards(
        group_env, policies["perfect"], jax.random.PRNGKey(1), runs, steps
    )
    np.testing.assert_allclose(perfect, alone, rtol=1e-6)


def test_works_under_brax_training_wrappers(group_env):
    from brax.envs.wrappers import training

    env = training.wrap(group_env, episode_length=3, action_repeat=1)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(2), 2))
    step = jax.jit(env.step)
    for _ in range(4):  # crosses an episode boundary: auto-reset
        state = step(state, jnp.zeros((2, 1)))
    assert state.obs["pixels/rgb"].shape == (2, SMALL_GROUP.image_size, SMALL_GROUP.image_size, 3)
    assert np.all(np.isfinite(np.asarray(state.reward)))


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("num_people", 0, "num_people"),
        ("num_people", 7, "num_people"),
        ("ospace_radius", -1.0, "ospace_radius"),
        ("image_size", 0, "image_size"),
        ("heading_reset_prob", 1.5, "heading_reset_prob"),
    ],
)
def test_bad_configs_raise_clear_errors(field, value, match):
    import dataclasses

    with pytest.raises(ValueError, match=match):
        GroupOrientation(dataclasses.replace(GroupConfig(), **{field: value}))
