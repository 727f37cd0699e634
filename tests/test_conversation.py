"""Turn-taking, gaze and the saliency peak, on hand-built cases."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import conversation as conv

CFG = conv.ConversationConfig(saliency_grid=41, saliency_sigma=0.08)


def test_distance_to_rays_hand_values():
    origins = jnp.array([[0.0, 0.0]])
    angles = jnp.array([0.0])  # the +x half-line
    points = jnp.array([[2.0, 0.5], [-1.0, 0.0], [1.0, -0.3]])
    dist = conv.distance_to_rays(points, origins, angles)
    np.testing.assert_allclose(dist[:, 0], [0.5, 1.0, 0.3], atol=1e-6)  # behind: to the origin


def test_saliency_peak_where_gaze_rays_cross():
    # Three people on a circle of radius 1 all look at (0.2, 0.3): their rays cross there.
    target = jnp.array([0.2, 0.3])
    origins = jnp.array([[1.0, 0.0], [-0.6, 0.8], [-0.6, -0.8]])
    angles = conv.bearing(origins, target)
    peak = conv.saliency_peak(origins, angles, jnp.zeros(2), 0.8, CFG)
    spacing = 2 * 0.8 / (CFG.saliency_grid - 1)
    assert float(jnp.linalg.norm(peak - target)) <= spacing


def test_saliency_peak_stays_inside_the_ospace():
    # Two people look at each other across the circle: the peak lies on their line, inside.
    origins = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    angles = jnp.array([math.pi, 0.0])
    peak = conv.saliency_peak(origins, angles, jnp.zeros(2), 0.5, CFG)
    assert float(jnp.linalg.norm(peak)) <= 0.5 + 1e-6
    assert abs(float(peak[1])) < 0.05


def test_next_speaker_is_never_the_current_one():
    keys = jax.random.split(jax.random.PRNGKey(0), 500)
    current = jnp.full((500,), 2)
    nxt = np.asarray(jax.vmap(conv.next_speaker, in_axes=(0, 0, None))(keys, current, 4))
    assert not np.any(nxt == 2)
    assert set(np.unique(nxt)) == {0, 1, 3}


def test_talk_durations_have_the_configured_minimum_and_mean():
    cfg = conv.ConversationConfig(talk_mean=4.0, talk_min=1.5)
    keys = jax.random.split(jax.random.PRNGKey(1), 20000)
    durations = np.asarray(jax.vmap(lambda k: conv.draw_talk_duration(k, cfg))(keys))
    assert durations.min() >= 1.5
    assert durations.mean() == pytest.approx(4.0, rel=0.03)


def test_listeners_look_at_the_speaker_and_turns_change_speakers():
    people = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    cfg = conv.ConversationConfig(talk_mean=2.0, talk_min=1.0, glance_prob=0.0)
    advance = jax.jit(lambda k, s: conv.advance(k, cfg, s, people, jnp.zeros(2), 0.6))
    state = conv.init(jax.random.PRNGKey(2), cfg, people, jnp.zeros(2), 0.6)
    speakers = []
    for i in range(40):
        state = advance(jax.random.PRNGKey(100 + i), state)
        speakers.append(int(state.speaker))
        listeners = jnp.arange(4) != state.speaker
        to_speaker = conv.bearing(people, people[state.speaker])
        error = np.abs(np.asarray(conv.wrap_angle(state.gaze - to_speaker)))[np.asarray(listeners)]
        assert np.all(error < 5 * cfg.listener_gaze_noise)
    changes = int(np.sum(np.diff(speakers) != 0))
    assert int(state.turns) >= changes > 5  # mean turn of 2 steps: many turns in 40 steps


def test_glances_look_away_for_glance_steps():
    people = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    cfg = conv.ConversationConfig(glance_prob=1.0, glance_steps=3, talk_mean=100.0)
    state = conv.init(jax.random.PRNGKey(3), cfg, people, jnp.zeros(2), 0.6)
    state = conv.advance(jax.random.PRNGKey(4), cfg, state, people, jnp.zeros(2), 0.6)
    listeners = np.asarray(jnp.arange(3) != state.speaker)
    assert np.all(np.asarray(state.glance_left)[listeners] == 3)
    offsets = np.abs(np.asarray(state.glance_offset))[listeners]
    assert np.all((offsets >= cfg.glance_min) & (offsets <= cfg.glance_max))
