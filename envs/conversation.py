"""Turn-taking, gaze and social saliency of a group conversation, as pure JAX functions.

A stand-in for the simulator of Vazquez et al. (RO-MAN 2016), whose details are not public; the
behaviour follows Ma's report: one person speaks at a time, listeners look at the speaker with
noise and occasional glances away, and the point of maximum social saliency (Park et al. 2012) is
the point of greatest concurrence of the gaze rays. The robot is never a speaker.

Angles are radians in the world frame (yaw about +z, counter-clockwise from +x); lengths metres;
time in control steps. Everything here is for one world; vmap for many.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from mvt_jax.config import require


@dataclasses.dataclass(frozen=True)
class ConversationConfig:
    """How the group talks and looks. Durations are in control steps."""

    # A turn lasts talk_min + Exponential(talk_mean - talk_min) steps: the mean is talk_mean and
    # no turn is shorter than talk_min. Ma's report set both to 0.1 steps (a new speaker drawn
    # every step); our default keeps turns of a few steps so that the turning is learnable.
    talk_mean: float = 3.0
    talk_min: float = 1.0
    listener_gaze_noise: float = 0.08  # rad, std of a listener's head around the speaker direction
    speaker_gaze_noise: float = 0.3  # rad, std of the speaker's head around the o-space centre
    glance_prob: float = 0.05  # per listener per step: start looking away
    glance_steps: int = 3  # how long a glance away lasts
    glance_min: float = 0.6  # rad, smallest head offset of a glance away
    glance_max: float = 1.5  # rad, largest head offset of a glance away
    saliency_sigma: float = 0.12  # m, width of the Gaussian around each gaze ray
    saliency_grid: int = 32  # grid points per side over the o-space disc
    saliency_prob: float = 0.5  # per step: draw the saliency dot in the image
    wave_prob: float = 0.5  # per step: draw the speaking wave near the speaker

    def validate(self) -> None:
        require(self.talk_min > 0, f"conversation.talk_min must be > 0, got {self.talk_min}")
        require(
            self.talk_mean >= self.talk_min,
            f"conversation.talk_mean ({self.talk_mean}) must be >= talk_min ({self.talk_min})",
        )
        for name in ("listener_gaze_noise", "speaker_gaze_noise", "glance_min"):
            require(getattr(self, name) >= 0, f"conversation.{name} must be >= 0")
        require(self.glance_max >= self.glance_min, "conversation.glance_max must be >= glance_min")
        require(self.glance_steps >= 1, "conversation.glance_steps must be >= 1")
        require(self.saliency_sigma > 0, "conversation.saliency_sigma must be > 0")
        require(self.saliency_grid >= 2, "conversation.saliency_grid must be >= 2")
        for name in ("glance_prob", "saliency_prob", "wave_prob"):
            value = getattr(self, name)
            require(0.0 <= value <= 1.0, f"conversation.{name} must be in [0, 1], got {value}")


@struct.dataclass
class ConversationState:
    """The changing part of a conversation of N people (one world)."""

    speaker: jax.Array  # int32 [], index of the person speaking
    talk_left: jax.Array  # float32 [], steps until the current turn ends
    gaze: jax.Array  # float32 [N], head yaw of each person (rad)
    glance_left: jax.Array  # int32 [N], steps a listener keeps looking away (0: not glancing)
    glance_offset: jax.Array  # float32 [N], head offset from the speaker during a glance (rad)
    saliency_point: jax.Array  # float32 [2], point of maximum social saliency (m)
    show_saliency: jax.Array  # bool [], draw the saliency dot this step
    saliency_dark: jax.Array  # bool [], dot drawn dark grey (else yellow), as in the report
    show_wave: jax.Array  # bool [], draw the speaking wave this step
    turns: jax.Array  # int32 [], speaker changes so far


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Wraps radians to [-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def bearing(src: jax.Array, dst: jax.Array) -> jax.Array:
    """Yaw (rad) of the direction from points src [..., 2] to points dst [..., 2]."""
    delta = dst - src
    return jnp.arctan2(delta[..., 1], delta[..., 0])


def draw_talk_duration(rng: jax.Array, cfg: ConversationConfig) -> jax.Array:
    """Length of a turn in steps: talk_min + Exponential(mean talk_mean - talk_min)."""
    return cfg.talk_min + (cfg.talk_mean - cfg.talk_min) * jax.random.exponential(rng)


def next_speaker(rng: jax.Array, current: jax.Array, num_people: int) -> jax.Array:
    """A person other than `current`, uniformly (a turn always changes the speaker)."""
    return (current + jax.random.randint(rng, (), 1, num_people)) % num_people


def distance_to_rays(points: jax.Array, origins: jax.Array, angles: jax.Array) -> jax.Array:
    """Distance (m) from points [P, 2] to the half-lines (origin [R, 2], yaw [R]) -> [P, R].

    A point behind a ray's origin is measured to the origin: people do not look backwards.
    """
    direction = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # [R, 2]
    rel = points[:, None, :] - origins[None, :, :]  # [P, R, 2]
    along = jnp.maximum(jnp.sum(rel * direction[None], axis=-1), 0.0)  # [P, R]
    closest = origins[None] + along[..., None] * direction[None]
    return jnp.linalg.norm(points[:, None, :] - closest, axis=-1)


def saliency_grid_points(center: jax.Array, radius: float, size: int) -> jax.Array:
    """Grid [size*size, 2] of points spanning the square around the o-space disc."""
    ticks = jnp.linspace(-radius, radius, size)
    gx, gy = jnp.meshgrid(ticks, ticks, indexing="xy")
    return center + jnp.stack([gx.ravel(), gy.ravel()], axis=-1)


def saliency_map(
    points: jax.Array, origins: jax.Array, angles: jax.Array, sigma: float
) -> jax.Array:
    """Social saliency at points [P, 2]: sum over gaze rays of exp(-dist^2 / (2 sigma^2))."""
    dist = distance_to_rays(points, origins, angles)
    return jnp.sum(jnp.exp(-0.5 * jnp.square(dist / sigma)), axis=-1)


def saliency_peak(
    origins: jax.Array,
    angles: jax.Array,
    center: jax.Array,
    radius: float,
    cfg: ConversationConfig,
) -> jax.Array:
    """Point [2] of maximum social saliency on a grid inside the o-space disc."""
    points = saliency_grid_points(center, radius, cfg.saliency_grid)
    values = saliency_map(points, origins, angles, cfg.saliency_sigma)
    inside = jnp.linalg.norm(points - center, axis=-1) <= radius
    return points[jnp.argmax(jnp.where(inside, values, -jnp.inf))]


def _head_yaws(
    rng: jax.Array,
    cfg: ConversationConfig,
    people_xy: jax.Array,
    center: jax.Array,
    speaker: jax.Array,
    glance_offset: jax.Array,
) -> jax.Array:
    """Listeners face the speaker (plus any glance offset), the speaker faces the o-space."""
    num_people = people_xy.shape[0]
    noise = jax.random.normal(rng, (num_people,))
    to_speaker = bearing(people_xy, people_xy[speaker])
    listener = to_speaker + glance_offset + cfg.listener_gaze_noise * noise
    talker = bearing(people_xy, center) + cfg.speaker_gaze_noise * noise
    is_speaker = jnp.arange(num_people) == speaker
    return wrap_angle(jnp.where(is_speaker, talker, listener))


def _finish(
    rng: jax.Array,
    cfg: ConversationConfig,
    people_xy: jax.Array,
    center: jax.Array,
    radius: float,
    speaker: jax.Array,
    talk_left: jax.Array,
    glance_left: jax.Array,
    glance_offset: jax.Array,
    turns: jax.Array,
) -> ConversationState:
    """Heads, saliency and what is drawn, given who speaks and who glances away."""
    k_gaze, k_sal, k_dark, k_wave = jax.random.split(rng, 4)
    offset = jnp.where(glance_left > 0, glance_offset, 0.0)
    gaze = _head_yaws(k_gaze, cfg, people_xy, center, speaker, offset)
    return ConversationState(
        speaker=speaker,
        talk_left=talk_left,
        gaze=gaze,
        glance_left=glance_left,
        glance_offset=glance_offset,
        saliency_point=saliency_peak(people_xy, gaze, center, radius, cfg),
        show_saliency=jax.random.bernoulli(k_sal, cfg.saliency_prob),
        saliency_dark=jax.random.bernoulli(k_dark, 0.5),
        show_wave=jax.random.bernoulli(k_wave, cfg.wave_prob),
        turns=turns,
    )


def init(
    rng: jax.Array,
    cfg: ConversationConfig,
    people_xy: jax.Array,
    center: jax.Array,
    radius: float,
) -> ConversationState:
    """A conversation of people at people_xy [N, 2] around an o-space (center [2], radius m)."""
    num_people = people_xy.shape[0]
    k_speaker, k_talk, k_rest = jax.random.split(rng, 3)
    return _finish(
        k_rest,
        cfg,
        people_xy,
        center,
        radius,
        speaker=jax.random.randint(k_speaker, (), 0, num_people),
        talk_left=draw_talk_duration(k_talk, cfg),
        glance_left=jnp.zeros((num_people,), jnp.int32),
        glance_offset=jnp.zeros((num_people,), jnp.float32),
        turns=jnp.zeros((), jnp.int32),
    )


def advance(
    rng: jax.Array,
    cfg: ConversationConfig,
    state: ConversationState,
    people_xy: jax.Array,
    center: jax.Array,
    radius: float,
) -> ConversationState:
    """One control step of conversation: maybe a new turn, glances, heads, saliency."""
    num_people = people_xy.shape[0]
    k_next, k_talk, k_start, k_sign, k_size, k_rest = jax.random.split(rng, 6)

    talk_left = state.talk_left - 1.0
    turn_over = talk_left <= 0.0
    speaker = jnp.where(turn_over, next_speaker(k_next, state.speaker, num_people), state.speaker)
    talk_left = jnp.where(turn_over, draw_talk_duration(k_talk, cfg), talk_left)

    # A listener who is not glancing may start a glance away of glance_steps steps.
    starts = (state.glance_left == 0) & jax.random.bernoulli(
        k_start, cfg.glance_prob, (num_people,)
    )
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (num_people,)), 1.0, -1.0)
    size = jax.random.uniform(k_size, (num_people,), minval=cfg.glance_min, maxval=cfg.glance_max)
    glance_offset = jnp.where(starts, sign * size, state.glance_offset)
    glance_left = jnp.where(starts, cfg.glance_steps, jnp.maximum(state.glance_left - 1, 0))
    glance_left = jnp.where(jnp.arange(num_people) == speaker, 0, glance_left)

    return _finish(
        k_rest,
        cfg,
        people_xy,
        center,
        radius,
        speaker=speaker,
        talk_left=talk_left,
        glance_left=glance_left.astype(jnp.int32),
        glance_offset=glance_offset,
        turns=state.turns + turn_over.astype(jnp.int32),
    )
