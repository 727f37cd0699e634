"""Top-down colour image of a group conversation, drawn with mvt_jax.render.raster2d.

The look follows Ma's report and Vazquez et al.: white floor, the o-space as a grey disc, people as
discs (speaker red, addressees green) with a dark mark towards where their head points, the robot
as a blue square body with a triangular head pointing along its heading, and, only on some steps,
the point of maximum social saliency (yellow or dark grey dot) and a speaking wave (grey arcs in
front of the speaker).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.conversation import ConversationState
from mvt_jax.render import raster2d

# Sizes (m). People are ~0.4 m across from above; the robot is a 0.3 m square base.
PERSON_RADIUS = 0.2
HEAD_MARK_RADIUS = 0.06
HEAD_MARK_OFFSET = 0.12
ROBOT_HALF = 0.15
ROBOT_HEAD_TIP = 0.34  # distance of the head's apex from the robot centre
ROBOT_HEAD_HALF_BASE = 0.12
SALIENCY_DOT_RADIUS = 0.06
WAVE_RADII = (0.28, 0.37, 0.46)
WAVE_HALF_WIDTH = 0.018
WAVE_HALF_ANGLE = 0.6  # rad
VIEW_MARGIN = 0.1

# Colours (RGB in [0, 1]).
FLOOR = (1.0, 1.0, 1.0)
OSPACE = (0.78, 0.78, 0.78)
SPEAKER = (0.9, 0.1, 0.1)
ADDRESSEE = (0.1, 0.7, 0.2)
HEAD_MARK = (0.1, 0.1, 0.1)
ROBOT_BODY = (0.15, 0.25, 0.65)
ROBOT_HEAD = (0.3, 0.65, 1.0)
SALIENCY_YELLOW = (1.0, 0.85, 0.0)
SALIENCY_DARK = (0.3, 0.3, 0.3)
WAVE = (0.45, 0.45, 0.45)


def view_half_extent(formation_radius: float, position_jitter: float) -> float:
    """Half side (m) of the square view that holds the whole formation with a margin."""
    reach = formation_radius + 3.0 * position_jitter + ROBOT_HEAD_TIP
    return reach + VIEW_MARGIN


def render_group(
    size: int,
    half_extent: float,
    ospace_radius: float,
    robot_xy: jax.Array,
    robot_heading: jax.Array,
    people_xy: jax.Array,
    conversation: ConversationState,
    composite: str = "unrolled",
) -> jax.Array:
    """Top-down RGB image [size, size, 3] float32 in [0, 1] of one world.

    robot_xy [2] and people_xy [N, 2] in metres around the o-space centre (world origin);
    robot_heading in rad. size, half_extent and composite (raster2d.COMPOSITE_METHODS) are static.

    The view is 7 + 2N layers, back to front. Shapes of one kind are evaluated together along a
    layer axis (all discs at once, all wave arcs at once), so the per-pixel code exists once per
    kind however many people there are: a chain of per-layer code fused into one kernel compiled
    for about a minute on an H100 (RESULTS.md, 2026-12-14).
    """
    p = raster2d.pixel_centers(size, half_extent)
    px = raster2d.pixel_size(size, half_extent)
    num_people = people_xy.shape[0]
    cover = lambda sd: raster2d.coverage(sd, px)

    def discs(centers, radii):  # [K, 2], [K] -> coverage [K, size, size]
        return cover(raster2d.sd_disc(p[None], centers[:, None, None], radii[:, None, None]))

    ospace = discs(jnp.zeros((1, 2)), jnp.full((1,), ospace_radius))
    speaker_xy = people_xy[conversation.speaker]
    speaker_gaze = conversation.gaze[conversation.speaker]
    wave_radii = jnp.asarray(WAVE_RADII)[:, None, None]
    waves = raster2d.sd_arc(
        p[None], speaker_xy, wave_radii, WAVE_HALF_WIDTH, speaker_gaze, WAVE_HALF_ANGLE
    )
    waves = cover(waves) * conversation.show_wave
    # People and their head marks, interleaved (person i, then its mark) so marks lie on top.
    marks_xy = people_xy + HEAD_MARK_OFFSET * raster2d.unit(conversation.gaze)
    bodies_and_marks = discs(
        jnp.stack([people_xy, marks_xy], axis=1).reshape(2 * num_people, 2),
        jnp.tile(jnp.array([PERSON_RADIUS, HEAD_MARK_RADIUS]), num_people),
    )
    forward = raster2d.unit(robot_heading)
    left = raster2d.unit(robot_heading + 0.5 * jnp.pi)
    body = raster2d.sd_box(p, robot_xy, jnp.array([ROBOT_HALF, ROBOT_HALF]), robot_heading)
    head = jnp.stack(
        [
            robot_xy + ROBOT_HEAD_TIP * forward,
            robot_xy + ROBOT_HALF * forward + ROBOT_HEAD_HALF_BASE * left,
            robot_xy + ROBOT_HALF * forward - ROBOT_HEAD_HALF_BASE * left,
        ]
    )
    head = raster2d.sd_convex_polygon(p, head)
    dot = discs(conversation.saliency_point[None], jnp.full((1,), SALIENCY_DOT_RADIUS))
    alphas = jnp.concatenate(
        [
            ospace,
            waves,
            bodies_and_marks,
            cover(body)[None],
            cover(head)[None],
            dot * conversation.show_saliency,
        ]
    )

    is_speaker = (jnp.arange(num_people) == conversation.speaker)[:, None]
    person_colors = jnp.where(is_speaker, jnp.array(SPEAKER), jnp.array(ADDRESSEE))
    mark_colors = jnp.broadcast_to(jnp.array(HEAD_MARK), (num_people, 3))
    dot_color = jnp.where(
        conversation.saliency_dark, jnp.array(SALIENCY_DARK), jnp.array(SALIENCY_YELLOW)
    )
    colors = jnp.concatenate(
        [
            jnp.array([OSPACE, WAVE, WAVE, WAVE]),
            jnp.stack([person_colors, mark_colors], axis=1).reshape(2 * num_people, 3),
            jnp.array([ROBOT_BODY, ROBOT_HEAD]),
            dot_color[None],
        ]
    )
    return raster2d.composite(jnp.asarray(FLOOR), colors, alphas, composite)
