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
) -> jax.Array:
    """Top-down RGB image [size, size, 3] float32 in [0, 1] of one world.

    robot_xy [2] and people_xy [N, 2] in metres around the o-space centre (world origin);
    robot_heading in rad. size and half_extent are static.
    """
    p = raster2d.pixel_centers(size, half_extent)
    px = raster2d.pixel_size(size, half_extent)
    cover = lambda sd: raster2d.coverage(sd, px)
    image = jnp.broadcast_to(jnp.asarray(FLOOR, jnp.float32), (size, size, 3))
    image = raster2d.over(image, OSPACE, cover(raster2d.sd_disc(p, jnp.zeros(2), ospace_radius)))

    speaker_xy = people_xy[conversation.speaker]
    speaker_gaze = conversation.gaze[conversation.speaker]
    for radius in WAVE_RADII:
        arc = raster2d.sd_arc(p, speaker_xy, radius, WAVE_HALF_WIDTH, speaker_gaze, WAVE_HALF_ANGLE)
        image = raster2d.over(image, WAVE, cover(arc) * conversation.show_wave)

    num_people = people_xy.shape[0]
    for i in range(num_people):
        color = jnp.where(conversation.speaker == i, jnp.array(SPEAKER), jnp.array(ADDRESSEE))
        image = raster2d.over(image, color, cover(raster2d.sd_disc(p, people_xy[i], PERSON_RADIUS)))
        mark_xy = people_xy[i] + HEAD_MARK_OFFSET * raster2d.unit(conversation.gaze[i])
        image = raster2d.over(
            image, HEAD_MARK, cover(raster2d.sd_disc(p, mark_xy, HEAD_MARK_RADIUS))
        )

    forward = raster2d.unit(robot_heading)
    left = raster2d.unit(robot_heading + 0.5 * jnp.pi)
    body = raster2d.sd_box(p, robot_xy, jnp.array([ROBOT_HALF, ROBOT_HALF]), robot_heading)
    image = raster2d.over(image, ROBOT_BODY, cover(body))
    head = jnp.stack(
        [
            robot_xy + ROBOT_HEAD_TIP * forward,
            robot_xy + ROBOT_HALF * forward + ROBOT_HEAD_HALF_BASE * left,
            robot_xy + ROBOT_HALF * forward - ROBOT_HEAD_HALF_BASE * left,
        ]
    )
    image = raster2d.over(image, ROBOT_HEAD, cover(raster2d.sd_convex_polygon(p, head)))

    dot_color = jnp.where(
        conversation.saliency_dark, jnp.array(SALIENCY_DARK), jnp.array(SALIENCY_YELLOW)
    )
    dot = raster2d.sd_disc(p, conversation.saliency_point, SALIENCY_DOT_RADIUS)
    image = raster2d.over(image, dot_color, cover(dot) * conversation.show_saliency)
    return image
