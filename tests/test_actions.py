import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import free_depth64
from magijax.actions import (DRONE_ACTIONS, SEEN_FREE, SEEN_NONE, SEEN_SHADOW, DronePose, ViewMemory, drone_grid,
                             empty_moves, legal_moves, moves_in_shadow, scene_action_space, seen_points,
                             segment_blocked, wheeled)
from magijax.camera import NEAR, Camera, c2w_from_angles


class _G:  # only means and opacity are read by the collision test
    def __init__(self, means, opacity):
        self.means = jnp.asarray(means, jnp.float32)
        self.opacity = jnp.asarray(opacity, jnp.float32)


SPACE = drone_grid([-8.0, -8.0, 0.0], [8.0, 8.0, 4.0], shape=(4, 4, 2))


# the tests below call these compiled whole, as the planner and the episode step do: an op-by-op run costs a
# compile per primitive and shape, most of the tests' time
@jax.jit
def _legal(space, state, means, opacity, safety_radius, **kw):
    return legal_moves(space, state, _G(means, opacity), safety_radius, **kw)


def legal(space, state, g, safety_radius, **kw):
    """`legal_moves`, compiled (``g``: a `_G`)."""
    return _legal(space, state, g.means, g.opacity, safety_radius, **kw)


shadow_moves = jax.jit(moves_in_shadow, static_argnames="samples")
seen, remember = jax.jit(seen_points), jax.jit(ViewMemory.remember)


def test_drone_grid_has_ten_moves_and_cell_centres():
    assert SPACE.n_actions == 10 == len(DRONE_ACTIONS)
    s = SPACE.state((0, 3, 1, 2, 0))
    np.testing.assert_allclose(SPACE.position(s), [-6.0, 6.0, 3.0])
    # the host-side table lookup gives the same positions, every cell
    cells = np.array(list(itertools.product(*[range(n) for n in (4, 4, 2)])), np.int32)
    pos = SPACE.position(DronePose(index=jnp.asarray(np.concatenate([cells, np.zeros((len(cells), 2), np.int32)], 1))))
    np.testing.assert_array_equal(SPACE.cell_centres(cells).astype(np.float32), np.asarray(pos))
    elev, azim = SPACE.angles(SPACE.state((1, 1, 0, 4, 7)))
    assert float(elev) == 60.0 and float(azim) == pytest.approx(252.0)
    # c2w is c2w_from_angles at the cell centre
    np.testing.assert_allclose(SPACE.c2w(SPACE.state((1, 1, 0, 4, 7))),
                               c2w_from_angles([-2.0, -2.0, 1.0], 60.0, 252.0), atol=1e-6)


def test_drone_moves_match_the_definition_at_every_pose():
    # every pose of the grid x every action, against a plain Python statement of the move rules
    lim = (4, 4, 2, 5, 10)
    idx = np.array(list(itertools.product(*[range(n) for n in lim])), np.int32)
    nxt, ok = jax.vmap(SPACE.successors)(DronePose(index=jnp.asarray(idx)))
    nxt, ok = np.asarray(nxt.index), np.asarray(ok)
    for p in range(0, len(idx), 7):  # a spread of poses keeps the Python loop short
        for a in range(10):
            axis, sign = a // 2, 1 - 2 * (a % 2)
            want = idx[p].copy()
            want[axis] += sign
            if axis == 4:
                want[4] %= 10
                legal = True
            else:
                legal = 0 <= want[axis] < lim[axis]
            assert ok[p, a] == legal, (idx[p], a)
            np.testing.assert_array_equal(nxt[p, a], want if legal else idx[p])


def test_drone_state_rejects_indices_outside_the_grid():
    with pytest.raises(ValueError, match="outside the grid"):
        SPACE.state((4, 0, 0, 2, 0))
    with pytest.raises(ValueError, match="outside the grid"):
        SPACE.state((0, 0, 0, 5, 0))
    with pytest.raises(ValueError, match="5 integers"):
        SPACE.state((0, 0, 0))
    with pytest.raises(ValueError, match="box_min < box_max"):
        drone_grid([0, 0, 0], [1, 0, 1], shape=(1, 1, 1))
    with pytest.raises(ValueError, match="positive"):
        drone_grid([0, 0, 0], [1, 1, 1], shape=(0, 1, 1))


def test_drone_grid_derived_from_scale():
    # S = 40 m: cells of about 10 m; at most 16 per axis
    sp = drone_grid([0, 0, 0], [40.0, 20.0, 10.0], scale=40.0)
    assert sp.shape == (4, 2, 1)
    assert drone_grid([0, 0, 0], [1000.0, 10.0, 10.0], scale=10.0).shape == (16, 4, 4)


def test_scene_action_space_uses_the_scene_grid(castle):
    sp = scene_action_space(castle, "drone")
    assert sp.shape == castle.grid_shape
    idx = castle.start_indices[0]
    np.testing.assert_allclose(sp.c2w(sp.state(idx)), castle.pose_c2w(idx), atol=1e-4)
    w = scene_action_space(castle, "wheeled")
    assert castle.camera_box[0][2] <= float(w.camera_z) <= castle.camera_box[1][2]


def test_wheeled_moves():
    w = wheeled([0.0, 0.0, 0.0], [1.0, 1.0, 2.0])
    assert w.n_actions == 3 and w.n_headings == 36
    assert float(w.camera_z) == pytest.approx(1.25) and float(w.forward) == pytest.approx(0.065)
    s = w.state((0.5, 0.5), azimuth_deg=90.0)
    nxt, ok = w.successors(s)
    np.testing.assert_allclose(nxt.xy, [[0.5, 0.565], [0.5, 0.5], [0.5, 0.5]], atol=1e-7)
    np.testing.assert_array_equal(nxt.heading, [9, 10, 8])
    assert bool(ok.all())
    # turning wraps, the camera stays level at its height
    n2, _ = w.step(w.state((0.5, 0.5), 0.0), 2)
    assert int(n2.heading) == 35
    c = w.c2w(n2)
    np.testing.assert_allclose(c, c2w_from_angles([0.5, 0.5, 1.25], 0.0, 350.0), atol=1e-6)
    # forward out of the box is illegal and leaves the pose
    edge = w.state((0.99, 0.5), 0.0)
    n3, ok3 = w.step(edge, 0)
    assert not bool(ok3)
    np.testing.assert_allclose(n3.xy, edge.xy)
    # scaled settings (x10 scenes)
    w10 = wheeled([0, 0, 0], [100.0, 100.0, 20.0], scale=10.0)
    assert float(w10.forward) == pytest.approx(0.65) and float(w10.camera_z) == pytest.approx(12.5)


def test_wheeled_rejects_bad_settings():
    with pytest.raises(ValueError, match="outside the camera box z"):
        wheeled([0, 0, 0], [1, 1, 1.0])
    with pytest.raises(ValueError, match="divide 360"):
        wheeled([0, 0, 0], [1, 1, 2], turn_deg=7.0)
    w = wheeled([0, 0, 0], [1, 1, 2])
    with pytest.raises(ValueError, match="outside the camera box"):
        w.state((1.5, 0.5))


def test_segment_blocked_distances():
    pts = np.array([[5.0, 0.4, 0.0],    # 0.4 from the middle of the segment
                    [5.0, 0.6, 0.0],    # 0.6: clear of a 0.5 radius
                    [10.3, 0.0, 0.0],   # 0.3 beyond the end
                    [-0.3, 0.0, 0.0]])  # 0.3 behind the start: the move leaves it
    p0, p1 = jnp.zeros(3), jnp.array([10.0, 0.0, 0.0])
    blocked = [bool(segment_blocked(pts[i:i + 1], jnp.ones(1, bool), p0, p1, 0.5)) for i in range(4)]
    assert blocked == [True, False, True, False]
    # an unoccupied point never blocks; radius 0 disables the test
    assert not bool(segment_blocked(pts[:1], jnp.zeros(1, bool), p0, p1, 0.5))
    assert not bool(segment_blocked(pts, jnp.ones(4, bool), p0, p1, 0.0))
    # a pose already near an obstacle may turn in place and back away, but not approach it
    near = np.array([[0.2, 0.0, 0.0]])
    assert not bool(segment_blocked(near, jnp.ones(1, bool), p0, p0, 0.5))
    assert not bool(segment_blocked(near, jnp.ones(1, bool), p0, -p1, 0.5))
    assert bool(segment_blocked(near, jnp.ones(1, bool), p0, p1, 0.5))


def test_flown_moves_stay_valid_in_a_passage_the_imagined_map_has_narrowed():
    """The cage: the agent flew x = -2 -> +2, then the map put obstacles 0.4 m beside the middle of that
    segment (inside the 0.5 m safety radius), so the way back is blocked; remembered as flown, it is
    valid again in both directions, and only that move."""
    flank = np.array([[0.0, -1.6, 1.0], [0.0, -2.4, 1.0], [0.0, -2.0, 1.4]])  # x = 0, beside the path
    g = _G(flank, np.full(len(flank), 0.9))
    here, there = SPACE.state((2, 1, 0, 2, 0)), SPACE.state((1, 1, 0, 2, 0))  # x = +2 / -2, y = -2, z = 1
    p_here, p_there = np.asarray(SPACE.position(here)), np.asarray(SPACE.position(there))
    np.testing.assert_allclose(p_here - p_there, [4.0, 0.0, 0.0])
    flown = empty_moves(4)
    flown[2] = [p_there, p_here]  # as flown, the reverse of the way back
    _, plain = legal(SPACE, here, g, 0.5)
    _, valid = legal(SPACE, here, g, 0.5, flown=flown)
    assert not bool(plain[1])  # -x, the way back, is blocked by the flanking obstacles
    want = np.asarray(plain).copy()
    want[1] = True
    np.testing.assert_array_equal(valid, want)
    _, valid_there = legal(SPACE, there, g, 0.5, flown=flown)  # and forwards from the other end
    assert bool(valid_there[0]) and not bool(legal(SPACE, there, g, 0.5)[1][0])
    # a move the simulator refused stays invalid even if it were also remembered as flown
    _, both = legal(SPACE, here, g, 0.5, refused=flown, flown=flown)
    assert not bool(both[1])


def test_wall_blocks_moves_through_it():
    # an opaque wall in the plane x = 0 between the cells at x = -2 and x = +2
    yz = np.stack(np.meshgrid(np.arange(-8, 8.01, 0.5), np.arange(0, 4.01, 0.5), indexing="ij"), -1).reshape(-1, 2)
    wall = np.concatenate([np.zeros((len(yz), 1)), yz], 1)
    g = _G(wall, np.full(len(wall), 0.9))
    s = SPACE.state((1, 1, 0, 2, 0))  # x = -2
    _, valid = legal(SPACE, s, g, 0.5)
    want = np.ones(10, bool)
    want[0] = False  # +x crosses the wall
    want[5] = False  # -z leaves the grid (iz = 0)
    np.testing.assert_array_equal(valid, want)
    # transparent (opacity <= 0.5) Gaussians are not obstacles; radius 0 disables the test
    np.testing.assert_array_equal(legal(SPACE, s, _G(wall, np.full(len(wall), 0.5)), 0.5)[1], want | (np.arange(10) == 0))
    np.testing.assert_array_equal(legal(SPACE, s, g, 0.0)[1], want | (np.arange(10) == 0))
    # at the box edge the outward move is illegal even without obstacles
    _, v_edge = legal(SPACE, SPACE.state((0, 0, 0, 0, 0)), _G(wall, np.zeros(len(wall))), 0.5)
    np.testing.assert_array_equal(v_edge, [True, False, True, False, True, False, True, False, True, True])
    # a transparent wall marked blocking (never seen, with "look before moving") is an obstacle like an opaque
    # one; a blocking mask that marks nothing changes nothing; a flown move stays valid through it
    clear = _G(wall, np.full(len(wall), 0.15))
    np.testing.assert_array_equal(legal(SPACE, s, clear, 0.5, blocking=np.ones(len(wall), bool))[1], want)
    np.testing.assert_array_equal(legal(SPACE, s, clear, 0.5, blocking=np.zeros(len(wall), bool))[1],
                                  want | (np.arange(10) == 0))
    half = wall[:, 1] < 0  # only the wall's half at y < 0 (the move, at y = -2, crosses it)
    np.testing.assert_array_equal(legal(SPACE, s, clear, 0.5, blocking=half)[1], want)
    np.testing.assert_array_equal(legal(SPACE, s, clear, 0.5, blocking=~half & (wall[:, 1] > 2))[1],
                                  want | (np.arange(10) == 0))
    flown = empty_moves(2)
    p0 = np.asarray(SPACE.position(s))
    flown[0] = [p0, p0 + [4.0, 0, 0]]
    assert bool(legal(SPACE, s, clear, 0.5, flown=flown, blocking=np.ones(len(wall), bool))[1][0])


def test_obstacle_points_block_like_occupied_gaussians_by_float64_distances():
    """Obstacle points (the seen surface, `imagine.surface_obstacles`) block every move that passes within
    the radius of one of them ahead of the start, as a float64 segment distance says; NaN rows are empty;
    a flown move stays valid through them."""
    rng = np.random.default_rng(3)
    s = SPACE.state((1, 1, 1, 2, 3))
    p0 = np.asarray(SPACE.position(s), np.float64)
    nxt, _ = SPACE.successors(s)
    p1 = np.asarray(SPACE.position(nxt), np.float64)  # [A, 3]
    pts = p0 + rng.uniform(-3.0, 3.0, (400, 3))
    r = 0.5
    none = _G(pts[:1], np.zeros(1))  # one transparent Gaussian: only the obstacles block
    _, free = legal(SPACE, s, none, r)
    for k in (0, 5, 40, 400):
        obs = np.full((450, 3), np.nan)
        obs[:k] = pts[:k]
        _, valid = legal(SPACE, s, none, r, obstacles=obs)
        want = np.asarray(free).copy()
        for a in range(len(p1)):
            d = p1[a] - p0
            len2 = d @ d
            if len2 == 0 or k == 0:
                continue
            t = np.clip((pts[:k] - p0) @ d / len2, 0.0, 1.0)
            dist = np.linalg.norm(pts[:k] - (p0 + t[:, None] * d), axis=1)
            if np.any((t > 0) & (dist < r)):
                want[a] = False
        np.testing.assert_array_equal(valid, want)
    assert not np.all(want[np.asarray(free)])  # some legal move is blocked by the 400 points
    # the same points as occupied Gaussians block the same moves
    np.testing.assert_array_equal(legal(SPACE, s, _G(pts, np.full(len(pts), 0.9)), r)[1], valid)
    # a flown move is valid whatever the obstacles
    a = int(np.flatnonzero(np.asarray(free) & ~np.asarray(valid))[0])
    flown = empty_moves(2)
    flown[0] = [p0, p1[a]]
    assert bool(legal(SPACE, s, none, r, flown=flown, obstacles=obs)[1][a])
    # a move the simulator refused stays invalid with obstacles too, and only that move changes
    few = np.full((8, 3), np.nan)
    few[:5] = pts[:5]
    valid_few = np.asarray(legal(SPACE, s, none, r, obstacles=few)[1])
    b = int(np.flatnonzero(valid_few & np.any(p1 != p0, axis=1))[0])  # a translation the five points allow
    refused = empty_moves(2)
    refused[0] = [p1[b], p0]  # remembered the other way round
    want = valid_few.copy()
    want[b] = False
    np.testing.assert_array_equal(legal(SPACE, s, none, r, refused=refused, obstacles=few)[1], want)


def _seen64(cam, views, points, margin, max_range, pool):
    """float64 reference of `seen_points`: (class per point, ambiguous per point: within 1e-3 of a pixel edge
    or of the free-depth test, where float32 may decide otherwise)."""
    free = np.zeros(len(points), bool)
    inside_any = np.zeros(len(points), bool)
    ambiguous = np.zeros(len(points), bool)
    for c2w, depth in views:
        c2w = np.asarray(c2w, np.float64)
        reach = free_depth64(depth, max_range, pool)
        xyz = (points - c2w[:3, 3]) @ c2w[:3, :3]
        z = xyz[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        u, v = cam.fx * xyz[:, 0] / zs + cam.cx, cam.fy * xyz[:, 1] / zs + cam.cy
        inside = (z > NEAR) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        row = np.clip(np.floor(v), 0, cam.height - 1).astype(int) // pool
        col = np.clip(np.floor(u), 0, cam.width - 1).astype(int) // pool
        gap = reach[row, col] - margin - z
        free |= inside & (gap > 0)
        inside_any |= inside
        edge = lambda x: np.abs(x - np.round(x)) < 1e-3  # noqa: E731
        ambiguous |= (z > 0) & (edge(u) | edge(v) | (inside & (np.abs(gap) < 1e-3)) | (np.abs(z - NEAR) < 1e-3))
    return np.where(free, SEEN_FREE, np.where(inside_any, SEEN_SHADOW, SEEN_NONE)), ambiguous


@pytest.mark.parametrize("height, width, pool", [(24, 40, 1), (160, 96, 3)])
def test_seen_points_match_a_float64_per_pixel_reference(height, width, pool):
    """Every point's class against the kept views (random poses and depth images with holes, pooled for a
    tall image) equals a float64 per-pixel reference; a ring of 6 slots keeps only the last 6 of 9 views."""
    rng = np.random.default_rng(0)
    cam = Camera.from_fov(height, width, 60.0)
    mem = ViewMemory.empty(height, width, capacity=6)
    assert mem.pool == pool and mem.reach.shape == (6, -(-height // pool), -(-width // pool))
    views = []
    for _ in range(9):
        c2w = np.asarray(c2w_from_angles(rng.uniform(-2, 2, 3), rng.uniform(-30, 30), rng.uniform(-180, 180)))
        v, u = np.mgrid[0:height, 0:width] / 8.0  # a smooth surface, with holes (no hit) in blocks of pixels
        depth = 3.0 + 4.0 * (1.0 + np.sin(u + rng.uniform(0, 6)) * np.cos(v + rng.uniform(0, 6)))
        depth = (depth * (rng.uniform(size=(height // 8 + 1, width // 8 + 1)) > 0.3)[v.astype(int), u.astype(int)])
        depth = depth.astype(np.float32)
        views.append((c2w, depth))
        mem = remember(mem, c2w, depth, 15.0)
    assert int(mem.count) == 9
    points = rng.uniform(-12, 12, (4000, 3))
    got = np.asarray(seen(cam, mem, points, 0.3))
    want, ambiguous = _seen64(cam, views[-6:], points, 0.3, 15.0, pool)
    assert ambiguous.mean() < 0.02, ambiguous.mean()
    np.testing.assert_array_equal(got[~ambiguous], want[~ambiguous])
    assert min(np.sum(want == k) for k in (SEEN_FREE, SEEN_SHADOW, SEEN_NONE)) > 100  # every class occurs
    # with all 9 views the answer differs: the ring dropped the first three
    assert np.any(_seen64(cam, views, points, 0.3, 15.0, pool)[0][~ambiguous] != got[~ambiguous])
    # no view kept: nothing seen
    assert np.all(np.asarray(seen(cam, ViewMemory.empty(height, width, 6), points, 0.3)) == SEEN_NONE)


def test_moves_in_shadow_stop_moves_behind_a_wall():
    """One view from x = -2 looking along +x at a wall in the plane x = 4 (z-depth 6 at every pixel). From
    x = 2 the move +x (to x = 6, through the wall) goes into its shadow and is stopped; -x (to x = -2, the
    camera centre, and the margin behind it) ends in space no view had inside, which does not stop it;
    every move's verdict equals the float64 reference at the same sample points, also with the vertical test
    (three poses, both flags in every combination); rotations and flown moves are never stopped."""
    cam = Camera.from_fov(49, 85, 60.0)
    viewer = SPACE.state((1, 1, 0, 2, 0))  # x = -2, y = -2, z = 1, level, azimuth 0: looking along +x
    c2w = np.asarray(SPACE.c2w(viewer), np.float64)
    np.testing.assert_allclose(c2w[:3, 2], [1.0, 0.0, 0.0], atol=1e-6)
    mem = ViewMemory.empty(49, 85).remember(c2w, np.full((49, 85), 6.0, np.float32), 30.0)
    s = SPACE.state((2, 1, 0, 2, 0))  # x = 2
    margin, k = 0.25, 32
    vertical = (np.arange(SPACE.n_actions) >= 4) & (np.arange(SPACE.n_actions) < 6)

    def reference(pose):  # per move: in shadow, unseen, vertical and not seen free all along (float64)
        p0 = np.asarray(SPACE.position(pose), np.float64)
        p1 = np.asarray(SPACE.position(SPACE.successors(pose)[0]), np.float64)
        out = np.zeros((3, len(p1)), bool)
        for a in range(len(p1)):
            d = p1[a] - p0
            length = np.linalg.norm(d)
            if length == 0:
                continue
            pts = p0 + (np.arange(1, k + 1) / k * (length + margin))[:, None] * d / length
            cls, amb = _seen64(cam, [(c2w, np.full((49, 85), 6.0))], pts, margin, 30.0, 1)
            assert not amb.any()
            out[:, a] = np.any(cls == SEEN_SHADOW), np.any(cls == SEEN_NONE), vertical[a] and np.any(cls != SEEN_FREE)
        return out, p0, p1

    got = np.asarray(shadow_moves(SPACE, s, mem, cam, margin, samples=k))
    (want, unseen, _), p0, p1 = reference(s)
    np.testing.assert_array_equal(got, want)
    assert got[0] and not got[1] and unseen[1] and not got[6:].any()
    # the vertical test (`vertical_seen`), at three poses and every combination of the two flags, against the
    # reference: a vertical move is stopped unless all its points are seen free. From x = 2 the +z move lies
    # inside the view in front of the wall (it stays); from the viewer's own pose it is in no image; from x = 6,
    # behind the wall, it is in shadow. Horizontal moves into unseen space are never stopped.
    for pose, plus_z in ((s, False), (viewer, True), (SPACE.state((3, 1, 0, 2, 0)), True)):
        (shadow, _, blind), _, _ = reference(pose)
        assert blind[4] == plus_z
        for on_shadow in (False, True):
            for on_vertical in (False, True):
                got2 = np.asarray(shadow_moves(SPACE, pose, mem, cam, margin, samples=k, shadow=on_shadow,
                                                  vertical=on_vertical))
                np.testing.assert_array_equal(got2, (on_shadow & shadow) | (on_vertical & blind))
    # the +x move through the wall, flown before (say the wall was a door), is not stopped
    flown = empty_moves(2)
    flown[0] = [p1[0], p0]
    assert not bool(shadow_moves(SPACE, s, mem, cam, margin, flown=flown)[0])
    # a shorter reach of the view (a surface at z-depth 3, between the camera and x = 2) puts the whole +x
    # move in shadow, and a view with no hit (depth 0 = the range) frees it
    near = ViewMemory.empty(49, 85).remember(c2w, np.full((49, 85), 3.0, np.float32), 30.0)
    assert bool(shadow_moves(SPACE, s, near, cam, margin)[0])
    open_ = ViewMemory.empty(49, 85).remember(c2w, np.zeros((49, 85), np.float32), 30.0)
    assert not bool(shadow_moves(SPACE, s, open_, cam, margin)[0])
