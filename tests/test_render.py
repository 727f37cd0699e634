"""The ray-cast renderer against MuJoCo itself (its OpenGL renderer and C mj_ray), and its flow."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.primitives import primitives_xml
from mvt_jax.render import RenderConfig, Renderer
from mvt_jax.render.camera import pixel_rays, project
from mvt_jax.render.noise import SensorNoise, apply_noise
from mvt_jax.render.renderer import scene_poses

VIEWS = [("top", 64, 64), ("side", 64, 64), ("side", 48, 80)]
GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


@pytest.fixture(scope="module")
def still_life():
    model = mujoco.MjModel.from_xml_string(primitives_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def ours(still_life):
    """Jitted renders of every view, keyed by view."""
    model, data = still_life
    out = {}
    for view in VIEWS:
        cam, h, w = view
        renderer = Renderer(model, RenderConfig(camera=cam, height=h, width=w))
        out[view] = jax.tree.map(np.asarray, jax.jit(renderer.render)(scene_poses(data)))
    return out


def _mujoco_reference(model, data, cam, h, w):
    gl = mujoco.Renderer(model, h, w)
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    gl.enable_depth_rendering()
    gl.update_scene(data, camera=cam, scene_option=option)
    depth = gl.render().copy()
    gl.disable_depth_rendering()
    gl.enable_segmentation_rendering()
    gl.update_scene(data, camera=cam, scene_option=option)
    seg = gl.render().copy()
    gl.close()
    return depth, np.where(seg[..., 1] == GEOM, seg[..., 0], -1)


def _edges(seg):
    """Pixels whose 3x3 neighbourhood holds more than one id (silhouettes differ there)."""
    h, w = seg.shape
    pad = np.pad(seg, 1, mode="edge")
    edge = np.zeros(seg.shape, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            edge |= pad[1 + di : 1 + di + h, 1 + dj : 1 + dj + w] != seg
    return edge


@pytest.mark.parametrize("view", VIEWS)
def test_matches_mujoco_opengl_renderer(still_life, ours, view):
    model, data = still_life
    depth_ref, seg_ref = _mujoco_reference(model, data, *view)
    frame = ours[view]
    assert (frame.segmentation == seg_ref).mean() >= 0.98
    interior = ~_edges(seg_ref) & (seg_ref >= 0)
    assert interior.mean() > 0.5  # the comparison covers most of the image
    assert (np.abs(frame.depth - depth_ref)[interior] < 1e-3).mean() >= 0.99
    # Every visible geom but the transparent one shows up, in both.
    invisible = model.geom("invisible").id
    assert invisible not in frame.segmentation
    assert set(np.unique(frame.segmentation)) == set(np.unique(seg_ref))


@pytest.mark.parametrize("view", VIEWS)
def test_matches_c_mj_ray_per_pixel(still_life, ours, view):
    model, data = still_life
    cam, h, w = view
    cam_id = model.camera(cam).id
    rays = pixel_rays(model.cam_fovy[cam_id], h, w) @ data.cam_xmat[cam_id].reshape(3, 3).T
    groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    geom = np.zeros(1, np.int32)
    ids, dist = [], []
    for ray in rays:  # mj_ray's distance is in units of the (unnormalised) ray: our depth
        dist.append(mujoco.mj_ray(model, data, data.cam_xpos[cam_id], ray, groups, 1, -1, geom))
        ids.append(geom[0])
    ids, dist = np.array(ids).reshape(h, w), np.array(dist).reshape(h, w)
    frame = ours[view]
    np.testing.assert_array_equal(frame.segmentation, ids)
    hit = ids >= 0
    assert np.abs(frame.depth - dist)[hit].max() < 1e-5


def _moved(model, data):
    """The still-life one step later: mover translated and rotated, tumbler unchanged."""
    moved = mujoco.MjData(model)
    moved.qpos[:] = data.qpos
    adr = model.jnt_qposadr[model.body("mover").jntadr[0]]
    moved.qpos[adr : adr + 3] += [0.02, -0.01, 0.005]
    turn = np.zeros(4)
    axis = np.array([0.3, 0.2, 1.0])
    mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis), 0.3)
    mujoco.mju_mulQuat(moved.qpos[adr + 3 : adr + 7], turn, data.qpos[adr + 3 : adr + 7].copy())
    mujoco.mj_forward(model, moved)
    return moved


def test_optical_flow_exact_and_consistent(still_life):
    model, data0 = still_life
    data1 = _moved(model, data0)
    renderer = Renderer(model, RenderConfig(camera="top", height=64, width=64))

    @jax.jit
    def flow_of(d0, d1):
        f0, f1 = renderer.render(d0), renderer.render(d1)
        return f0, f1, renderer.optical_flow(d0, d1, f0, f1)

    f0, f1, (flow, mask) = jax.tree.map(np.asarray, flow_of(scene_poses(data0), scene_poses(data1)))
    mover = model.geom("mover").id
    seg0, seg1 = f0.segmentation, f1.segmentation
    on_mover = seg0 == mover
    assert on_mover.sum() >= 10
    static = (seg0 >= 0) & ~on_mover
    assert np.abs(flow[static]).max() < 1e-4
    assert np.abs(flow[on_mover]).max() > 0.5

    # Analytic: carry each mover pixel's hit point with the body (float64) and project it.
    cam = model.camera("top").id
    body = model.body("mover").id
    rays = pixel_rays(model.cam_fovy[cam], 64, 64) @ data0.cam_xmat[cam].reshape(3, 3).T
    rows, cols = np.nonzero(on_mover)
    points = data0.cam_xpos[cam] + f0.depth[rows, cols, None] * rays[rows * 64 + cols]
    r0, r1 = data0.xmat[body].reshape(3, 3), data1.xmat[body].reshape(3, 3)
    moved = (points - data0.xpos[body]) @ r0 @ r1.T + data1.xpos[body]
    col, row, _ = project(
        moved, data1.cam_xpos[cam], data1.cam_xmat[cam].reshape(3, 3), model.cam_fovy[cam], 64, 64
    )
    np.testing.assert_allclose(flow[rows, cols, 0], np.asarray(col) - cols, atol=1e-3)
    np.testing.assert_allclose(flow[rows, cols, 1], np.asarray(row) - rows, atol=1e-3)

    # Warping frame t by the flow lands on the same geom in frame t+1.
    vr, vc = np.nonzero(mask)
    assert len(vr) >= 0.9 * (seg0 >= 0).sum()
    r2 = np.round(vr + flow[vr, vc, 1]).astype(int)
    c2 = np.round(vc + flow[vr, vc, 0]).astype(int)
    assert (seg1[r2, c2] == seg0[vr, vc]).mean() >= 0.98


def test_project_inverts_pixel_rays():
    rays = pixel_rays(50.0, 24, 40)
    mat = np.eye(3)
    col, row, depth = project(jnp.asarray(rays * 2.5), jnp.zeros(3), jnp.asarray(mat), 50.0, 24, 40)
    r, c = np.divmod(np.arange(24 * 40), 40)
    np.testing.assert_allclose(col, c, atol=1e-4)
    np.testing.assert_allclose(row, r, atol=1e-4)
    np.testing.assert_allclose(depth, 2.5, atol=1e-6)


def test_vmapped_worlds_render_like_single_worlds_and_trace_once(still_life):
    model, data = still_life
    renderer = Renderer(model, RenderConfig(camera="side", height=32, width=32))
    worlds = []
    for k in range(3):
        d = mujoco.MjData(model)
        d.qpos[:] = data.qpos
        d.qpos[0] += 0.05 * k
        mujoco.mj_forward(model, d)
        worlds.append(scene_poses(d))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *worlds)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def render_batch(poses):
        return jax.vmap(renderer.render)(poses)

    frames = render_batch(batch)
    render_batch(jax.tree.map(lambda x: x + 0.0, batch))  # same shapes: no second trace
    assert frames.rgb.shape == (3, 32, 32, 3) and frames.rgb.dtype == jnp.float32
    assert frames.depth.shape == (3, 32, 32) and frames.segmentation.dtype == jnp.int32
    assert bool(jnp.all(jnp.isfinite(frames.rgb))) and bool(jnp.all(jnp.isfinite(frames.depth)))
    assert float(frames.rgb.min()) >= 0.0 and float(frames.rgb.max()) <= 1.0
    single = renderer.render(worlds[2])
    np.testing.assert_array_equal(frames.segmentation[2], single.segmentation)
    np.testing.assert_allclose(frames.depth[2], single.depth, atol=1e-6)
    assert not np.array_equal(frames.segmentation[0], frames.segmentation[2])


LIT_PLANE = """<mujoco>
  <visual><headlight active="0"/></visual>
  <worldbody>
    <light directional="true" dir="0 {s} -{c}" diffuse="0.6 0.6 0.6" ambient="0.2 0.2 0.2"
           castshadow="true"/>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.5 0.8 1.0 1"/>
    <geom name="block" type="box" pos="0 0 0.3" size="0.1 0.1 0.02" rgba="1 1 1 {alpha}"/>
    <camera name="down" pos="0 0 1" xyaxes="1 0 0 0 1 0" fovy="60"/>
  </worldbody>
</mujoco>"""


def _lit(alpha=1.0, shadows=False):
    angle = np.radians(30.0)
    xml = LIT_PLANE.format(s=np.sin(angle), c=np.cos(angle), alpha=alpha)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cfg = RenderConfig(camera="down", height=32, width=32, shadows=shadows)
    return model, np.asarray(Renderer(model, cfg).render(scene_poses(data)).rgb), angle


def test_lambert_shading_hand_computed():
    model, rgb, angle = _lit()
    # A floor pixel far from the block: rgb * (ambient + diffuse * cos(angle)).
    expected = np.array([0.5, 0.8, 1.0]) * (0.2 + 0.6 * np.cos(angle))
    np.testing.assert_allclose(rgb[1, 1], np.clip(expected, 0, 1), atol=1e-5)
    np.testing.assert_allclose(rgb[16, 16], np.clip(0.2 + 0.6 * np.cos(angle), 0, 1), atol=1e-5)


def test_shadows_darken_what_the_light_cannot_see():
    _, lit, _ = _lit(shadows=False)
    _, shadowed, _ = _lit(shadows=True)
    floor_lit = lit[1, 1]
    changed = np.abs(lit - shadowed).sum(-1) > 1e-3
    assert changed.sum() > 5  # the block casts a shadow on the floor
    # Inside the shadow only the ambient light remains.
    np.testing.assert_allclose(shadowed[changed][0], np.array([0.5, 0.8, 1.0]) * 0.2, atol=1e-5)
    np.testing.assert_allclose(shadowed[1, 1], floor_lit, atol=1e-6)


def test_translucent_geom_blends_one_layer():
    _, opaque, _ = _lit(alpha=1.0)
    _, glass, _ = _lit(alpha=0.5)
    _, gone, _ = _lit(alpha=0.0)
    # Centre pixel: block over floor. Half of the block's colour, half of the floor behind it.
    np.testing.assert_allclose(glass[16, 16], 0.5 * opaque[16, 16] + 0.5 * gone[16, 16], atol=1e-5)
    assert not np.allclose(gone[16, 16], opaque[16, 16])


def test_sensor_noise():
    model, data = mujoco.MjModel.from_xml_string(primitives_xml()), None
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    frame = Renderer(model, RenderConfig(camera="side", height=32, width=32)).render(
        scene_poses(data)
    )
    clean = apply_noise(jax.random.PRNGKey(0), frame, SensorNoise())
    np.testing.assert_allclose(clean.depth, frame.depth, atol=0)
    np.testing.assert_allclose(clean.rgb, frame.rgb, atol=1e-6)
    noise = SensorNoise(depth_std=0.01, max_depth=1.0, dropout=0.1, brightness=0.2)
    noisy = apply_noise(jax.random.PRNGKey(1), frame, noise)
    far = np.asarray(frame.depth) > 1.0
    assert np.all(np.asarray(noisy.depth)[far] == 0)
    near = ~far & (np.asarray(noisy.depth) > 0)
    residual = np.asarray(noisy.depth - frame.depth)[near]
    assert 0.005 < residual.std() < 0.015
    assert 0.03 < (np.asarray(noisy.depth)[~far] == 0).mean() < 0.2
    np.testing.assert_array_equal(noisy.segmentation, frame.segmentation)
    for bad, message in (
        ({"dropout": 1.5}, r"dropout must be in \[0, 1\)"),
        ({"depth_std": -0.01}, "depth_std must be >= 0"),
        ({"contrast": -1.0}, "contrast must be >= 0"),
        ({"max_depth": 0.0}, "max_depth must be > 0"),
    ):
        with pytest.raises(ValueError, match=message):
            SensorNoise(**bad).validate()


# An L-shaped prism: 6 vertices at z = 0, the same 6 at z = 1, caps fanned from the corner.
_L_RING = ["0 0", "1 0", "1 0.2", "0.2 0.2", "0.2 1", "0 1"]
_L_VERTS = "  ".join(f"{xy} {z}" for z in (0, 1) for xy in _L_RING)
_L_FACES = " ".join(
    " ".join(map(str, t))
    for t in [(0, 2, 1), (0, 3, 2), (0, 4, 3), (0, 5, 4)]
    + [(0 + 6, 1 + 6, 2 + 6), (6, 8, 9), (6, 9, 10), (6, 10, 11)]
    + [
        f
        for i in range(6)
        for f in ((i, (i + 1) % 6, (i + 1) % 6 + 6), (i, (i + 1) % 6 + 6, i + 6))
    ]
)

BAD_SCENES = {
    "hfield": (
        '<asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset>'
        '<worldbody><geom type="hfield" hfield="h"/>',
        "mjGEOM_HFIELD",
    ),
    "nonconvex": (
        f'<asset><mesh name="L" vertex="{_L_VERTS}" face="{_L_FACES}"/></asset>'
        '<worldbody><geom type="mesh" mesh="L"/>',
        "not convex",
    ),
    "orthographic": ('<worldbody><geom type="sphere" size="1"/>', "orthographic"),
    "intrinsics": ('<worldbody><geom type="sphere" size="1"/>', "sensorsize/focal"),
    "tracking_light": (
        '<worldbody><body><freejoint/><light pos="0 0 3" mode="trackcom"/>'
        '<geom type="sphere" size="1"/></body>',
        "track or target a body",
    ),
}
CAMERA_ATTRIBUTES = {
    "orthographic": ' projection="orthographic"',
    "intrinsics": ' sensorsize="0.01 0.01" focal="0.01 0.01" resolution="32 32"',
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_clear_errors_for_what_it_cannot_draw(case):
    body, message = BAD_SCENES[case]
    camera = CAMERA_ATTRIBUTES.get(case, "")
    xml = f'<mujoco>{body}<camera name="c" pos="0 0 5"{camera}/></worldbody></mujoco>'
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match=message):
        Renderer(model, RenderConfig(camera="c", height=32, width=32))


def test_clear_errors_for_bad_config(still_life):
    model, _ = still_life
    with pytest.raises(ValueError, match="no camera named 'nope'"):
        Renderer(model, RenderConfig(camera="nope"))
    with pytest.raises(ValueError, match="height"):
        Renderer(model, RenderConfig(camera="top", height=8))
    with pytest.raises(ValueError, match="width"):
        Renderer(model, RenderConfig(camera="top", width=300))
    with pytest.raises(ValueError, match="out of range"):
        Renderer(model, RenderConfig(camera=5))
    with pytest.raises(ValueError, match=r"geom groups must be in \[0, 6\), got \[7\]"):
        Renderer(model, RenderConfig(camera="top", geom_groups=(0, 7)))
    with pytest.raises(ValueError, match="background must be an RGB triple"):
        Renderer(model, RenderConfig(camera="top", background=(0.0, 0.0)))
    with pytest.raises(ValueError, match="flow_depth_tolerance must be > 0"):
        Renderer(model, RenderConfig(camera="top", flow_depth_tolerance=0.0))
    # Hiding the group of the unsupported geom is allowed.
    hidden = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset>'
        '<worldbody><geom type="hfield" hfield="h" group="4"/><camera name="c" pos="0 0 5"/>'
        "</worldbody></mujoco>"
    )
    Renderer(hidden, RenderConfig(camera="c", height=16, width=16))


def test_lights_follow_their_bodies():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="arm" pos="0.3 0.1 1" euler="20 40 10">'
        '<light name="lamp" pos="0.1 0.2 0.3" dir="0 1 -1"/><geom size="0.1"/></body>'
        "</worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    from mvt_jax.render.scene import _lights
    from mvt_jax.render.shading import light_poses

    poses = scene_poses(data)
    pos, xdir = light_poses(_lights(model), poses.xpos, poses.xmat)
    np.testing.assert_allclose(pos, data.light_xpos, atol=1e-6)
    np.testing.assert_allclose(xdir, data.light_xdir, atol=1e-6)


@pytest.fixture(scope="module")
def side_rays(still_life):
    """(scene, cast arguments: camera position, ray directions, geom poses) of the side camera
    at 32x32."""
    from mvt_jax.render import raycast

    model, data = still_life
    renderer = Renderer(model, RenderConfig(camera="side", height=32, width=32))
    poses, scene = scene_poses(data), renderer.scene
    cam = scene.camera_id
    dirs = raycast.rotate(poses.cam_xmat[cam], renderer.rays)
    return scene, (poses.cam_xpos[cam], dirs, poses.geom_xpos, poses.geom_xmat)


def test_unrolled_and_reduced_nearest_hit_agree(side_rays):
    """The GPU path (unrolled running minimum) picks the same hits as the CPU path (argmin)."""
    from mvt_jax.render import raycast

    scene, args = side_rays
    t_gpu, g_gpu = jax.jit(lambda *a: raycast.cast(scene.groups, *a, unrolled=True))(*args)
    t_cpu, g_cpu = jax.jit(lambda *a: raycast.cast(scene.groups, *a, unrolled=False))(*args)
    np.testing.assert_array_equal(g_gpu, g_cpu)
    np.testing.assert_array_equal(t_gpu, t_cpu)
    assert (np.asarray(g_cpu) >= 0).mean() > 0.5


@pytest.mark.parametrize("unrolled", [False, True])
def test_carried_normals_equal_the_looked_up_ones(side_rays, unrolled):
    """cast(normals=True) carries each hit's normal beside its hit test (GPU path: unrolled
    selects; CPU path: argmin and take) and gives surface_normal's normals, on every type."""
    from mvt_jax.render import raycast

    scene, args = side_rays

    @jax.jit
    def both(*a):
        t, g, carried = raycast.cast(scene.groups, *a, unrolled=unrolled, normals=True)
        point = a[0] + jnp.where(g >= 0, t, 0.0)[:, None] * a[1]
        return g, carried, raycast.surface_normal(scene, g, point, a[2], a[3])

    g, carried, looked_up = both(*args)
    hit = np.asarray(g) >= 0
    drawn = {int(scene.geom_type[i]) for i in np.unique(np.asarray(g)[hit])}
    assert len(drawn) >= 6  # planes, spheres, capsules, ellipsoids, cylinders, boxes, meshes
    np.testing.assert_allclose(np.asarray(carried)[hit], np.asarray(looked_up)[hit], atol=1e-5)


def test_select_lookup_equals_the_gather():
    from mvt_jax.render import raycast

    table = np.arange(12, dtype=np.float32).reshape(4, 3)
    ids = jnp.array([[-1, 0, 3], [2, 1, 1]])
    np.testing.assert_array_equal(
        raycast.lookup(table, ids, unrolled=True), table[np.maximum(np.asarray(ids), 0)]
    )
    np.testing.assert_array_equal(
        raycast.lookup(table[:, 0], ids, unrolled=True), [[0, 0, 9], [6, 3, 3]]
    )


@pytest.mark.parametrize("lit", [dict(), dict(alpha=0.5), dict(shadows=True)])
def test_carried_surface_renders_the_same_images(still_life, lit):
    model, data = still_life
    if lit:  # the lit plane: a directional light, a translucent block, shadows
        angle = np.radians(30.0)
        model = mujoco.MjModel.from_xml_string(
            LIT_PLANE.format(s=np.sin(angle), c=np.cos(angle), alpha=lit.get("alpha", 1.0))
        )
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    cfg = RenderConfig(
        camera="down" if lit else "side", height=32, width=32, shadows=lit.get("shadows", False)
    )
    frames = [
        jax.jit(Renderer(model, c).render)(scene_poses(data))
        for c in (cfg, dataclasses.replace(cfg, carry_surface=True))
    ]
    np.testing.assert_array_equal(frames[0].segmentation, frames[1].segmentation)
    # The same hits; the two programs fuse their arithmetic differently (1 ulp with some of XLA's
    # CPU emitters).
    np.testing.assert_allclose(frames[0].depth, frames[1].depth, rtol=1e-6)
    np.testing.assert_allclose(frames[0].rgb, frames[1].rgb, atol=1e-5)
