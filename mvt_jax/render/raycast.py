"""Analytic ray casting against MuJoCo primitives, for many rays and all geoms at once.

Each geom type has one intersection function working on broadcast arrays in the geom's frame:
ray origins `o` [..., n, 3] and directions `d` [..., n, 3] (n geoms of that type), sizes [n, 3];
it returns the smallest t >= 0 with o + t d on the surface, or +inf. Directions need not be unit
(the renderer uses camera rays with z = -1 so that t is depth). A ray starting inside a solid
returns its exit point, as C `mj_ray` does.

`cast` runs every type group of a scene (types are static, so there is no per-geom branching),
takes the nearest hit and reports it with its geom id; `surface_normal` recomputes the normal only
for the winning geom of each ray.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mvt_jax.render import scene as sc

_EPS = 1e-9
INF = jnp.inf


def _nearest_nonnegative(*ts):
    out = INF
    for t in ts:
        out = jnp.minimum(out, jnp.where(t >= 0.0, t, INF))
    return out


def _safe_div(num, den):
    den = jnp.where(jnp.abs(den) < _EPS, jnp.where(den < 0, -_EPS, _EPS), den)
    return num / den


def hit_plane(o, d, size):
    t = _safe_div(-o[..., 2], d[..., 2])
    px = o[..., 0] + t * d[..., 0]
    py = o[..., 1] + t * d[..., 1]
    inside = ((size[:, 0] <= 0) | (jnp.abs(px) <= size[:, 0])) & (
        (size[:, 1] <= 0) | (jnp.abs(py) <= size[:, 1])
    )
    # Only the front face, as MuJoCo draws and ray-casts planes.
    valid = (d[..., 2] < -_EPS) & (t >= 0.0) & inside
    return jnp.where(valid, t, INF)


def _quadric(o, d, scale, radius_sq):
    """Both roots (t0 <= t1, +inf if none) of sum_k scale_k (o_k + t d_k)^2 = radius_sq.

    Solved about the ray's closest approach tc rather than with b^2 - ac: in float32 the
    textbook discriminant cancels catastrophically (errors of 1e-5 m at 1 m), this form does not.
    """
    a = jnp.sum(scale * d * d, axis=-1)
    safe_a = jnp.maximum(a, _EPS)
    tc = -jnp.sum(scale * d * o, axis=-1) / safe_a
    q = o + tc[..., None] * d
    half_sq = (radius_sq - jnp.sum(scale * q * q, axis=-1)) / safe_a
    real = (half_sq >= 0.0) & (a > _EPS)
    half = jnp.sqrt(jnp.maximum(half_sq, 0.0))
    return jnp.where(real, tc - half, INF), jnp.where(real, tc + half, INF)


def hit_sphere(o, d, size):
    t0, t1 = _quadric(o, d, 1.0, size[:, 0] ** 2)
    return _nearest_nonnegative(t0, t1)


def hit_ellipsoid(o, d, size):
    t0, t1 = _quadric(o, d, 1.0 / size**2, 1.0)
    return _nearest_nonnegative(t0, t1)


_XY = np.array([1.0, 1.0, 0.0], np.float32)


def hit_capsule(o, d, size):
    radius, half = size[:, 0], size[:, 1]
    t0, t1 = _quadric(o, d, _XY, radius**2)
    on_side = lambda t: jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= half, t, INF)  # noqa: E731
    ts = [on_side(t0), on_side(t1)]
    for sign in (1.0, -1.0):
        centre = jnp.stack([jnp.zeros_like(half), jnp.zeros_like(half), sign * half], axis=-1)
        c0, c1 = _quadric(o - centre, d, 1.0, radius**2)
        for t in (c0, c1):
            z = o[..., 2] + t * d[..., 2]
            ts.append(jnp.where(sign * z >= half, t, INF))
    return _nearest_nonnegative(*ts)


def hit_cylinder(o, d, size):
    radius, half = size[:, 0], size[:, 1]
    t0, t1 = _quadric(o, d, _XY, radius**2)
    on_side = lambda t: jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= half, t, INF)  # noqa: E731
    ts = [on_side(t0), on_side(t1)]
    for sign in (1.0, -1.0):
        t = _safe_div(sign * half - o[..., 2], d[..., 2])
        x = o[..., 0] + t * d[..., 0]
        y = o[..., 1] + t * d[..., 1]
        ts.append(jnp.where(x * x + y * y <= radius**2, t, INF))
    return _nearest_nonnegative(*ts)


def _slabs(o, d, normals, offsets):
    """Convex polytope {x : normals . x <= offsets}: entry and exit t of each ray."""
    den = jnp.einsum("...k,...fk->...f", d, normals)
    num = offsets - jnp.einsum("...k,...fk->...f", o, normals)
    parallel = jnp.abs(den) < _EPS
    t = num / jnp.where(parallel, 1.0, den)
    enter = jnp.max(jnp.where(den < -_EPS, t, -INF), axis=-1)
    leave = jnp.min(jnp.where(den > _EPS, t, INF), axis=-1)
    outside_parallel = jnp.any(parallel & (num < 0.0), axis=-1)
    return enter, leave, outside_parallel


def _polytope_hit(enter, leave, outside_parallel):
    hit = leave >= jnp.maximum(enter, 0.0)
    if outside_parallel is not None:
        hit &= ~outside_parallel
    return jnp.where(hit, jnp.where(enter >= 0.0, enter, leave), INF)


def hit_box(o, d, size):
    # The box as the polytope |x_k| <= size_k, written directly (cheaper than six planes).
    inv = _safe_div(1.0, d)
    ta = (-size - o) * inv
    tb = (size - o) * inv
    enter = jnp.max(jnp.minimum(ta, tb), axis=-1)
    leave = jnp.min(jnp.maximum(ta, tb), axis=-1)
    return _polytope_hit(enter, leave, None)


def hit_mesh(o, d, planes):
    return _polytope_hit(*_slabs(o, d, planes[..., :3], planes[..., 3]))


def _group_hits(group: sc.TypeGroup, origin, direction, xpos, xmat):
    """t [..., n] for the group's geoms. origin, direction: [..., 3]; xpos [ngeom, 3]."""
    ids = group.geom_ids
    pos, mat = xpos[ids], xmat[ids]  # [n, 3], [n, 3, 3]
    # Into each geom's frame: R^T (x - p). Rows of x @ R are R^T x.
    o = jnp.einsum("...k,nkj->...nj", origin, mat) - jnp.einsum("nk,nkj->nj", pos, mat)
    d = jnp.einsum("...k,nkj->...nj", direction, mat)
    if group.geom_type == sc.MESH:
        return hit_mesh(o, d, jnp.asarray(group.planes))
    fn = {
        sc.PLANE: hit_plane,
        sc.SPHERE: hit_sphere,
        sc.CAPSULE: hit_capsule,
        sc.ELLIPSOID: hit_ellipsoid,
        sc.CYLINDER: hit_cylinder,
        sc.BOX: hit_box,
    }[group.geom_type]
    return fn(o, d, jnp.asarray(group.size))


def cast(groups, origin, direction, xpos, xmat, t_min: float = 0.0):
    """Nearest hit of each ray over all geoms of `groups`.

    origin: [3] or [..., 3]; direction: [..., 3]. Returns (t [...], geom id [...], -1 and +inf for
    a miss). Hits with t < t_min are ignored (the camera's near plane, or a shadow ray's offset).
    """
    origin = jnp.broadcast_to(origin, direction.shape)
    if not groups:
        shape = direction.shape[:-1]
        return jnp.full(shape, INF), jnp.full(shape, -1, jnp.int32)
    ts = [_group_hits(g, origin, direction, xpos, xmat) for g in groups]
    t_all = jnp.concatenate(ts, axis=-1)
    t_all = jnp.where(t_all >= t_min, t_all, INF)
    ids = jnp.asarray(np.concatenate([g.geom_ids for g in groups]))
    best = jnp.argmin(t_all, axis=-1)
    t = jnp.take_along_axis(t_all, best[..., None], axis=-1)[..., 0]
    geom = jnp.where(jnp.isinf(t), -1, ids[best])
    return t, geom


def surface_normal(scene: sc.Scene, geom, point, xpos, xmat):
    """Unit world-frame normals at world points on geoms `geom` [...] (any id for a miss)."""
    g = jnp.maximum(geom, 0)
    mat = xmat[g]  # [..., 3, 3]
    x = jnp.einsum("...k,...kj->...j", point - xpos[g], mat)  # geom frame
    size = jnp.asarray(_full_sizes(scene))[g]
    gtype = jnp.asarray(scene.geom_type)[g]
    zero = jnp.zeros_like(x[..., 0])
    ez = jnp.stack([zero, zero, jnp.ones_like(zero)], axis=-1)
    capsule_axis = jnp.clip(x[..., 2], -size[..., 1], size[..., 1])
    capsule = x - jnp.stack([zero, zero, capsule_axis], axis=-1)
    radial = jnp.sqrt(x[..., 0] ** 2 + x[..., 1] ** 2) / jnp.maximum(size[..., 0], _EPS)
    on_cap = jnp.abs(x[..., 2]) / jnp.maximum(size[..., 1], _EPS) > radial
    cylinder = jnp.where(
        on_cap[..., None], ez * jnp.sign(x[..., 2:3]), x * jnp.array([1.0, 1.0, 0.0])
    )
    box_axis = jnp.argmax(jnp.abs(x) / jnp.maximum(size, _EPS), axis=-1)
    box = jax.nn.one_hot(box_axis, 3, dtype=x.dtype) * jnp.sign(x)
    cases = {
        sc.PLANE: ez,
        sc.SPHERE: x,
        sc.ELLIPSOID: x / jnp.maximum(size, _EPS) ** 2,
        sc.CAPSULE: capsule,
        sc.CYLINDER: cylinder,
        sc.BOX: box,
    }
    mesh_table = _mesh_plane_table(scene)
    if mesh_table is not None:
        slot_of_geom, planes = mesh_table
        p = jnp.asarray(planes)[jnp.asarray(slot_of_geom)[g]]  # [..., F, 4]
        face = jnp.argmax(jnp.einsum("...k,...fk->...f", x, p[..., :3]) - p[..., 3], axis=-1)
        cases[sc.MESH] = jnp.take_along_axis(p[..., :3], face[..., None, None], axis=-2)[..., 0, :]
    local = ez
    for geom_type, n in cases.items():
        local = jnp.where((gtype == geom_type)[..., None], n, local)
    world = jnp.einsum("...kj,...j->...k", mat, local)
    return world / jnp.maximum(jnp.linalg.norm(world, axis=-1, keepdims=True), _EPS)


def _full_sizes(scene: sc.Scene) -> np.ndarray:
    size = np.ones((scene.num_geoms, 3), np.float32)
    for g in scene.groups:
        size[g.geom_ids] = g.size
    return size


def _mesh_plane_table(scene: sc.Scene):
    """(slot of each geom into the mesh plane table, planes [slots, F, 4]) or None."""
    meshes = [g for g in scene.groups if g.geom_type == sc.MESH]
    if not meshes:
        return None
    group = meshes[0]
    slot = np.zeros(scene.num_geoms, np.int32)
    slot[group.geom_ids] = np.arange(group.geom_ids.size)
    return slot, group.planes
