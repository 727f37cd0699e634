"""Analytic ray casting against MuJoCo primitives, for many rays and all geoms at once.

Each geom type has one intersection function working in the geom's frame on vectors stored as
three separate component arrays (x, y, z), each [..., n] for n geoms of that type, with sizes
[n]-columns; it returns the smallest t >= 0 with o + t d on the surface, or +inf. Directions need
not be unit (the renderer uses camera rays with z = -1 so that t is depth). A ray starting inside a
solid returns its exit point, as C `mj_ray` does.

Why components and not [..., 3] arrays with einsum: on a GPU, XLA lowers einsums to matrix
multiplies and writes their [worlds, rays, geoms] results to memory, which made the first version
memory-bound (130k images/s on an H200). Written as elementwise arithmetic followed by one
min-reduction over geoms, every ray's tests fuse into one kernel and stay in registers.

`cast` runs every type group of a scene (types are static, so there is no per-geom branching),
keeps the nearest hit and its geom id; `surface_normal` recomputes the normal only for the winning
geom of each ray.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mvt_jax.render import scene as sc

_EPS = 1e-9
INF = jnp.inf


# Vectors [..., 3] are combined by explicit sums of components, not jnp.sum over the last axis or
# jnp.linalg.norm: a reduction is a fusion boundary for XLA on GPU (its result goes to memory),
# while elementwise arithmetic fuses with whatever reads it.
def rotate(mat, v):
    """R v for matrices [..., 3, 3] and vectors [..., 3] (elementwise: no tiny batched matmuls)."""
    return jnp.stack([dot3(mat[..., j, :], v) for j in range(3)], axis=-1)


def unrotate(mat, v):
    """R^T v for matrices [..., 3, 3] and vectors [..., 3]."""
    return jnp.stack([dot3(mat[..., :, j], v) for j in range(3)], axis=-1)


def dot3(a, b):
    """a . b over the last axis (size 3) of broadcastable arrays."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm3(a):
    return jnp.sqrt(dot3(a, a))


def unit3(a):
    return a / jnp.maximum(norm3(a), _EPS)[..., None]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _axpy(t, d, o):
    """o + t d, componentwise."""
    return tuple(oi + t * di for oi, di in zip(o, d, strict=True))


def _nearest_nonnegative(*ts):
    out = INF
    for t in ts:
        out = jnp.minimum(out, jnp.where(t >= 0.0, t, INF))
    return out


def _safe_div(num, den):
    den = jnp.where(jnp.abs(den) < _EPS, jnp.where(den < 0, -_EPS, _EPS), den)
    return num / den


def _quadric(o, d, scale, radius_sq):
    """Both roots (t0 <= t1, +inf if none) of sum_k scale_k (o_k + t d_k)^2 = radius_sq.

    Solved about the ray's closest approach tc rather than with b^2 - ac: in float32 the
    textbook discriminant cancels catastrophically (errors of 1e-5 m at 1 m), this form does not.
    """
    sd = tuple(s * di for s, di in zip(scale, d, strict=True))
    a = _dot(sd, d)
    safe_a = jnp.maximum(a, _EPS)
    tc = -_dot(sd, o) / safe_a
    q = _axpy(tc, d, o)
    half_sq = (radius_sq - _dot(tuple(s * qi for s, qi in zip(scale, q, strict=True)), q)) / safe_a
    real = (half_sq >= 0.0) & (a > _EPS)
    half = jnp.sqrt(jnp.maximum(half_sq, 0.0))
    return jnp.where(real, tc - half, INF), jnp.where(real, tc + half, INF)


def hit_plane(o, d, size):
    t = _safe_div(-o[2], d[2])
    px, py, _ = _axpy(t, d, o)
    inside = ((size[0] <= 0) | (jnp.abs(px) <= size[0])) & (
        (size[1] <= 0) | (jnp.abs(py) <= size[1])
    )
    # Only the front face, as MuJoCo draws and ray-casts planes.
    valid = (d[2] < -_EPS) & (t >= 0.0) & inside
    return jnp.where(valid, t, INF)


def hit_sphere(o, d, size):
    return _nearest_nonnegative(*_quadric(o, d, (1.0, 1.0, 1.0), size[0] ** 2))


def hit_ellipsoid(o, d, size):
    return _nearest_nonnegative(*_quadric(o, d, tuple(1.0 / s**2 for s in size), 1.0))


def _within_height(o, d, half, t):
    return jnp.where(jnp.abs(o[2] + t * d[2]) <= half, t, INF)


def hit_capsule(o, d, size):
    radius, half = size[0], size[1]
    t0, t1 = _quadric(o, d, (1.0, 1.0, 0.0), radius**2)
    ts = [_within_height(o, d, half, t0), _within_height(o, d, half, t1)]
    for sign in (1.0, -1.0):
        shifted = (o[0], o[1], o[2] - sign * half)
        for t in _quadric(shifted, d, (1.0, 1.0, 1.0), radius**2):
            ts.append(jnp.where(sign * (o[2] + t * d[2]) >= half, t, INF))
    return _nearest_nonnegative(*ts)


def hit_cylinder(o, d, size):
    radius, half = size[0], size[1]
    t0, t1 = _quadric(o, d, (1.0, 1.0, 0.0), radius**2)
    ts = [_within_height(o, d, half, t0), _within_height(o, d, half, t1)]
    for sign in (1.0, -1.0):
        t = _safe_div(sign * half - o[2], d[2])
        x, y, _ = _axpy(t, d, o)
        ts.append(jnp.where(x * x + y * y <= radius**2, t, INF))
    return _nearest_nonnegative(*ts)


def _polytope_hit(enter, leave, outside_parallel=None):
    hit = leave >= jnp.maximum(enter, 0.0)
    if outside_parallel is not None:
        hit &= ~outside_parallel
    return jnp.where(hit, jnp.where(enter >= 0.0, enter, leave), INF)


def hit_box(o, d, size):
    # The box as the polytope |x_k| <= size_k, written directly (cheaper than six planes).
    enter, leave = -INF, INF
    for ok, dk, sk in zip(o, d, size, strict=True):
        inv = _safe_div(1.0, dk)
        ta, tb = (-sk - ok) * inv, (sk - ok) * inv
        enter = jnp.maximum(enter, jnp.minimum(ta, tb))
        leave = jnp.minimum(leave, jnp.maximum(ta, tb))
    return _polytope_hit(enter, leave)


def hit_mesh(o, d, planes):
    """Convex polytope {x : n_f . x <= c_f}; planes [n, F, 4]. Faces are few: unrolled."""
    enter, leave, outside = -INF, INF, False
    for f in range(planes.shape[1]):
        normal = tuple(planes[:, f, k] for k in range(3))
        den = _dot(d, normal)
        num = planes[:, f, 3] - _dot(o, normal)
        parallel = jnp.abs(den) < _EPS
        t = num / jnp.where(parallel, 1.0, den)
        enter = jnp.maximum(enter, jnp.where(den < -_EPS, t, -INF))
        leave = jnp.minimum(leave, jnp.where(den > _EPS, t, INF))
        outside = outside | (parallel & (num < 0.0))
    return _polytope_hit(enter, leave, outside)


_HIT = {
    sc.PLANE: hit_plane,
    sc.SPHERE: hit_sphere,
    sc.CAPSULE: hit_capsule,
    sc.ELLIPSOID: hit_ellipsoid,
    sc.CYLINDER: hit_cylinder,
    sc.BOX: hit_box,
}


def _to_geom_frames(ids, origin, direction, xpos, xmat):
    """Ray origins and directions in each geom's frame, R^T (x - p): components [..., n]."""
    pos, mat = xpos[ids], xmat[ids]  # [n, 3], [n, 3, 3]
    rel = tuple(origin[..., k : k + 1] - pos[:, k] for k in range(3))
    dirs = tuple(direction[..., k : k + 1] for k in range(3))
    o = tuple(sum(rel[k] * mat[:, k, j] for k in range(3)) for j in range(3))
    d = tuple(sum(dirs[k] * mat[:, k, j] for k in range(3)) for j in range(3))
    return o, d


def _group_hits(group: sc.TypeGroup, origin, direction, xpos, xmat):
    """(t [..., n], ray origins o and directions d in the group's geom frames) for the group's
    geoms. origin, direction: [..., 3]; xpos [ngeom, 3]."""
    o, d = _to_geom_frames(group.geom_ids, origin, direction, xpos, xmat)
    if group.geom_type == sc.MESH:
        return hit_mesh(o, d, group.planes), o, d
    size = tuple(jnp.asarray(group.size[:, k]) for k in range(3))
    return _HIT[group.geom_type](o, d, size), o, d


def _local_normal(kind: int, x, size, faces):
    """Surface normal (3 components, geom frame, not unit) at points x (3 components) on geoms
    of type `kind` (static, so only its own formula is traced), size: 3 components (unused for
    meshes), faces: the convex mesh's planes as rows (n0, n1, n2, c), all broadcast against x.

    The one formula per type for both callers: `cast` evaluates it on the [..., n] columns of a
    group's hit test, surface_normal on each pixel's winning geom."""
    zero, one = jnp.zeros_like(x[0]), jnp.ones_like(x[0])
    if kind == sc.PLANE:
        return zero, zero, one
    if kind == sc.SPHERE:
        return x
    if kind == sc.ELLIPSOID:
        return tuple(xk / jnp.maximum(sk, _EPS) ** 2 for xk, sk in zip(x, size, strict=True))
    if kind == sc.CAPSULE:
        return x[0], x[1], x[2] - jnp.clip(x[2], -size[1], size[1])
    if kind == sc.CYLINDER:
        radial = jnp.sqrt(x[0] ** 2 + x[1] ** 2) / jnp.maximum(size[0], _EPS)
        on_cap = jnp.abs(x[2]) / jnp.maximum(size[1], _EPS) > radial
        return (
            jnp.where(on_cap, 0.0, x[0]),
            jnp.where(on_cap, 0.0, x[1]),
            jnp.where(on_cap, jnp.sign(x[2]), 0.0),
        )
    if kind == sc.BOX:
        # The face is the axis of largest |x_k| / size_k: comparisons, not an argmax (XLA's
        # variadic reductions are slow on GPU, see `cast`).
        r = tuple(jnp.abs(xk) / jnp.maximum(sk, _EPS) for xk, sk in zip(x, size, strict=True))
        on_x = (r[0] >= r[1]) & (r[0] >= r[2])
        on_y = ~on_x & (r[1] >= r[2])
        on_z = ~on_x & ~on_y
        faces = (on_x, on_y, on_z)
        return tuple(jnp.where(on, jnp.sign(xk), 0.0) for on, xk in zip(faces, x, strict=True))
    # A convex mesh: the face whose plane the point lies on (largest n . x - c), by a running
    # comparison over its few faces, no gather and no argmax.
    best, local = -INF, (zero, zero, one)
    for *n, c in faces:
        score = _dot(x, n) - c
        better = score > best
        best = jnp.where(better, score, best)
        local = tuple(jnp.where(better, nk, lk) for nk, lk in zip(n, local, strict=True))
    return local


def _group_normals(group: sc.TypeGroup, o, d, t, xmat):
    """World-frame surface normals (3 components [..., n], not unit) where each ray meets each
    geom of the group, t from _group_hits (misses give finite garbage the caller discards)."""
    t = jnp.where(jnp.isfinite(t), t, 0.0)
    x = _axpy(t, d, o)  # the hit point in each geom's frame
    size = tuple(jnp.asarray(group.size[:, k]) for k in range(3))
    faces = ()
    if group.geom_type == sc.MESH:  # face f's plane, one column per geom
        faces = [
            tuple(jnp.asarray(group.planes[:, f, k]) for k in range(4))
            for f in range(group.planes.shape[1])
        ]
    local = _local_normal(group.geom_type, x, size, faces)
    mat = xmat[group.geom_ids]  # [n, 3, 3]: world = R local
    return tuple(sum(mat[:, j, k] * local[k] for k in range(3)) for j in range(3))


def cast(
    groups,
    origin,
    direction,
    xpos,
    xmat,
    t_min: float = 0.0,
    unrolled: bool | None = None,
    normals: bool = False,
):
    """Nearest hit of each ray over all geoms of `groups`.

    origin: [3] or [..., 3]; direction: [..., 3]. Returns (t [...], geom id [...], -1 and +inf for
    a miss). Hits with t < t_min are ignored (the camera's near plane, or a shadow ray's offset).
    `normals` adds a third output: the hit's world-frame surface normal [..., 3] (unit; +z for
    a miss), computed for every geom beside its hit test and carried with the nearest, instead
    of recomputed afterwards from per-pixel lookups as surface_normal does.

    How the nearest hit is kept depends on the backend (a static choice at trace time). On a GPU,
    a running elementwise minimum over the geoms, unrolled: XLA's variadic argmin reduction over
    the few geoms of each group made the cast 15x slower than the distance alone (H100, 4096
    worlds, 64x64: 134k vs 2.09M images/s), while elementwise every ray's tests fuse into one
    loop kernel (the whole render went from 111k to 489k images/s). On CPU the opposite holds
    (the unrolled form renders 7x slower there), so CPU keeps per-group min/argmin reductions.
    """
    if unrolled is None:
        unrolled = jax.default_backend() != "cpu"
    origin = jnp.broadcast_to(origin, direction.shape)
    best_t = jnp.full(direction.shape[:-1], INF)
    best_id = jnp.full(direction.shape[:-1], -1, jnp.int32)
    best_n = (jnp.zeros_like(best_t), jnp.zeros_like(best_t), jnp.ones_like(best_t))
    for group in groups:
        t, o, d = _group_hits(group, origin, direction, xpos, xmat)
        t = jnp.where(t >= t_min, t, INF)
        n = _group_normals(group, o, d, t, xmat) if normals else None
        if unrolled:
            for i, geom_id in enumerate(group.geom_ids):
                closer = t[..., i] < best_t
                best_t = jnp.where(closer, t[..., i], best_t)
                best_id = jnp.where(closer, jnp.int32(geom_id), best_id)
                if normals:
                    best_n = tuple(
                        jnp.where(closer, nk[..., i], bk) for nk, bk in zip(n, best_n, strict=True)
                    )
        else:
            nearest = jnp.argmin(t, axis=-1)
            t_near = jnp.min(t, axis=-1)
            id_near = jnp.asarray(group.geom_ids)[nearest]
            closer = t_near < best_t
            best_t = jnp.where(closer, t_near, best_t)
            best_id = jnp.where(closer, id_near, best_id)
            if normals:
                picked = [jnp.take_along_axis(nk, nearest[..., None], -1)[..., 0] for nk in n]
                pairs = zip(picked, best_n, strict=True)
                best_n = tuple(jnp.where(closer, pk, bk) for pk, bk in pairs)
    if not normals:
        return best_t, best_id
    return best_t, best_id, unit3(jnp.stack(best_n, axis=-1))


def lookup(table, ids, unrolled: bool | None = None):
    """table[max(ids, 0)] for a small static table [ngeom, ...] and per-pixel ids [...].

    On a GPU as a chain of selects over the table's rows (elementwise, so it fuses with what
    reads it), on CPU as a gather; the backend choice is `cast`'s."""
    table = np.asarray(table)
    if unrolled is None:
        unrolled = jax.default_backend() != "cpu"
    if not unrolled:
        return jnp.asarray(table)[jnp.maximum(ids, 0)]
    out = jnp.broadcast_to(jnp.asarray(table[0]), ids.shape + table.shape[1:])
    expand = (...,) + (None,) * (table.ndim - 1)
    for i in range(1, len(table)):
        out = jnp.where((ids == i)[expand], jnp.asarray(table[i]), out)
    return out


def surface_normal(scene: sc.Scene, geom, point, xpos, xmat):
    """Unit world-frame normals at world points on geoms `geom` [...] (any id for a miss).

    Each type present in the scene evaluates its formula for every pixel and a select keeps the
    pixel's own (a mesh's planes are static per geom: one formula per mesh geom)."""
    g = jnp.maximum(geom, 0)
    mat = xmat[g]  # [..., 3, 3]
    x = unrotate(mat, point - xpos[g])  # geom frame
    xs = tuple(x[..., k] for k in range(3))
    size = jnp.asarray(_full_sizes(scene))[g]
    sizes = tuple(size[..., k] for k in range(3))
    gtype = jnp.asarray(scene.geom_type)[g]
    zero = jnp.zeros_like(xs[0])
    local = (zero, zero, jnp.ones_like(zero))

    def keep(where, n):
        return tuple(jnp.where(where, nk, lk) for nk, lk in zip(n, local, strict=True))

    for group in scene.groups:
        if group.geom_type != sc.MESH:
            local = keep(gtype == group.geom_type, _local_normal(group.geom_type, xs, sizes, ()))
            continue
        for geom_id, planes in zip(group.geom_ids, group.planes, strict=True):
            faces = [tuple(float(v) for v in row) for row in planes]
            local = keep(geom == geom_id, _local_normal(sc.MESH, xs, sizes, faces))
    return unit3(rotate(mat, jnp.stack(local, axis=-1)))


def _full_sizes(scene: sc.Scene) -> np.ndarray:
    size = np.ones((scene.num_geoms, 3), np.float32)
    for g in scene.groups:
        size[g.geom_ids] = g.size
    return size
