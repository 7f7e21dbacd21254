import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magijax.camera import (NEAR, Camera, angles_from_c2w, c2w_from_angles, camera_to_world, depth_to_points,
                            invert_c2w, look_at, nearest_pixel, pixel_rays, project, unproject, world_to_camera)

CAM = Camera.from_fov(36, 64, 60.0)


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-20, 20, (n, 3))
    elev = rng.uniform(-89, 89, n)
    azim = rng.uniform(-180, 180, n)
    return pos, elev, azim, np.asarray(c2w_from_angles(pos, elev, azim))


def test_from_fov_intrinsics():
    f = 18.0 / np.tan(np.radians(30.0))
    assert CAM.fx == pytest.approx(f) and CAM.fy == pytest.approx(f)
    assert (CAM.cx, CAM.cy) == (32.0, 18.0)
    # the top and bottom pixel edges subtend exactly the field of view
    half = np.degrees(np.arctan((0 - CAM.cy) / CAM.fy))
    assert half == pytest.approx(-30.0)


def test_bad_camera_raises():
    with pytest.raises(ValueError, match="fov"):
        Camera.from_fov(10, 10, 190.0)
    with pytest.raises(ValueError, match="positive"):
        Camera.from_fov(0, 10, 60.0)


def test_pose_is_rigid_and_matches_angles():
    pos, elev, azim, c2w = random_poses(50)
    rot = c2w[:, :3, :3]
    np.testing.assert_allclose(np.einsum("bji,bjk->bik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    np.testing.assert_allclose(c2w[:, :3, 3], pos, rtol=1e-6)
    # viewing direction in float64 from the definition of elevation / azimuth
    e, a = np.radians(elev), np.radians(azim)
    fwd = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1)
    np.testing.assert_allclose(rot[:, :, 2], fwd, atol=1e-5)
    assert np.abs(rot[:, 2, 0]).max() < 1e-6  # camera x (right) stays horizontal: no roll
    assert np.all(rot[:, 2, 1] <= 1e-6)  # camera y points down, never up
    e2, a2 = angles_from_c2w(c2w)
    np.testing.assert_allclose(e2, elev, atol=1e-3)
    np.testing.assert_allclose(np.cos(np.radians(a2 - azim)), 1.0, atol=1e-6)


def test_opencv_axes_for_level_camera_looking_along_x():
    c2w = np.asarray(c2w_from_angles(jnp.zeros(3), 0.0, 0.0))
    np.testing.assert_allclose(c2w[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-7)
    # a point to the world's left (+Y) appears on the image's left, a point above appears at the top
    uv_left, _ = project(CAM, world_to_camera(c2w, jnp.array([10.0, 1.0, 0.0])))
    uv_up, _ = project(CAM, world_to_camera(c2w, jnp.array([10.0, 0.0, 1.0])))
    assert uv_left[0] < CAM.cx and uv_up[1] < CAM.cy


def test_projection_backprojection_identity():
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [64, 36], (200, 2)).astype(np.float32)
    depth = rng.uniform(0.1, 100.0, 200).astype(np.float32)
    uv2, z = project(CAM, unproject(CAM, uv, depth))
    np.testing.assert_allclose(uv2, uv, atol=2e-4)
    np.testing.assert_allclose(z, depth, rtol=1e-6)
    _, _, _, c2w = random_poses(5, seed=2)
    pts = rng.uniform(-30, 30, (100, 3))
    for pose in c2w:
        np.testing.assert_allclose(camera_to_world(pose, world_to_camera(pose, pts)), pts, atol=1e-4)
        np.testing.assert_allclose(np.asarray(invert_c2w(pose)) @ pose, np.eye(4), atol=1e-5)


def test_optical_axis_hits_principal_point():
    _, _, _, c2w = random_poses(10, seed=3)
    for pose in c2w:
        p = pose[:3, 3] + 7.5 * pose[:3, 2]
        uv, z = project(CAM, world_to_camera(pose, p))
        np.testing.assert_allclose(uv, [CAM.cx, CAM.cy], atol=1e-3)
        assert float(z) == pytest.approx(7.5, rel=1e-5)


def test_pixel_rays_pass_through_pixel_centres():
    _, _, _, c2w = random_poses(1, seed=4)
    origins, dirs = pixel_rays(CAM, c2w[0])
    pts = origins + 3.0 * dirs  # z-scaled directions: 3 units of camera z-depth
    uv, z = project(CAM, world_to_camera(c2w[0], pts.reshape(-1, 3)))
    np.testing.assert_allclose(z, 3.0, rtol=1e-5)
    np.testing.assert_allclose(uv.reshape(36, 64, 2), CAM.pixel_centres(), atol=1e-3)
    assert tuple(CAM.pixel_centres()[0, 0]) == (0.5, 0.5)
    # depth_to_points uses the same rays; invalid (depth 0) pixels are flagged
    d = np.full((36, 64), 3.0, np.float32)
    d[0, :5] = 0
    p, valid = depth_to_points(CAM, c2w[0], d)
    np.testing.assert_allclose(p[valid], pts.reshape(-1, 3)[np.asarray(valid)], atol=1e-4)
    assert int((~valid).sum()) == 5


def test_look_at_and_vmap_jit():
    pos = jnp.array([[0.0, 0.0, 10.0], [5.0, -3.0, 2.0]])
    tgt = jnp.array([[1.0, 2.0, 0.0], [5.0, -3.0, -4.0]])  # second one looks straight down
    c2w = jax.jit(jax.vmap(look_at))(pos, tgt)
    for k in range(2):
        d = np.asarray(tgt[k] - pos[k])
        np.testing.assert_allclose(c2w[k, :3, 2], d / np.linalg.norm(d), atol=1e-6)
        assert np.all(np.isfinite(c2w[k]))


def test_nearest_pixel_cells_edges_near_plane_and_far_off_axis():
    """The pixel whose cell [j, j + 1) x [i, i + 1) holds the projection; outside the image, behind the near
    plane or 1e12 px off-axis: not inside, and the clipped indices still address the image."""
    cam = Camera(fx=10.0, fy=10.0, cx=8.0, cy=6.0, height=12, width=16)
    c2w = jnp.eye(4)  # camera at the origin looking along +z (OpenCV axes = world axes)
    uv = np.array([[0.0, 0.0], [15.999, 11.999], [16.0, 3.0], [-0.001, 3.0], [7.5, 12.0], [3.2, 4.7],
                   [1e12, 5.0], [3.0, -1e12]])
    z = np.array([2.0, 2.0, 2.0, 2.0, 2.0, NEAR, 2.0, 2.0])
    pts = np.stack([(uv[:, 0] - 8.0) / 10.0 * z, (uv[:, 1] - 6.0) / 10.0 * z, z], -1)
    row, col, depth, inside = (np.asarray(x) for x in nearest_pixel(cam, c2w, jnp.asarray(pts, jnp.float32)))
    np.testing.assert_array_equal(inside, [True, True, False, False, False, False, False, False])
    np.testing.assert_array_equal(col[:2], [0, 15])
    np.testing.assert_array_equal(row[:2], [0, 11])
    assert (row >= 0).all() and (row < 12).all() and (col >= 0).all() and (col < 16).all()
    np.testing.assert_allclose(depth, z, rtol=1e-6)
