import numpy as np
import pytest
import trimesh

from conftest import square_mesh
from magijax.camera import Camera, c2w_from_angles
from magijax.scene import Scene, make_intersector
from magijax.sensor import backproject, capture_depth, cast

CAM = Camera.from_fov(48, 80, 60.0)


def scene_of(mesh, name="procedural") -> Scene:
    lo, hi = mesh.bounds
    box = np.stack([lo, hi])
    return Scene(name=name, path=None, mesh=mesh, kind="outdoor", scene_box=box, camera_box=box,
                 grid_shape=(1, 1, 1), start_indices=np.zeros((1, 5), np.int64), ground_clearance=0.5,
                 settings_source="test", settings={})


def rays_f64(cam, c2w):
    """float64 world ray directions with unit camera z, straight from the pinhole definition."""
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d_cam = np.stack([(j - cam.cx) / cam.fx, (i - cam.cy) / cam.fy, np.ones_like(j)], -1)
    return d_cam @ np.asarray(c2w, np.float64)[:3, :3].T


def test_plane_depth_is_analytic():
    scene = scene_of(square_mesh(500.0))
    c2w = np.asarray(c2w_from_angles(np.array([3.0, -2.0, 12.0]), -50.0, 20.0))
    depth = capture_depth(scene, CAM, c2w, max_range=1e4)
    d = rays_f64(CAM, c2w)
    expect = np.where(d[..., 2] < 0, -12.0 / np.minimum(d[..., 2], -1e-12), 0.0)  # z = 0 plane
    assert (depth > 0).sum() == (expect > 0).sum() > 0
    rel = np.abs(depth - expect)[expect > 0] / expect[expect > 0]
    assert rel.max() < 1e-6


def test_sphere_depth_is_analytic_and_points_lie_on_mesh():
    r, centre = 4.0, np.array([10.0, 1.0, 2.0])
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=r)
    mesh.apply_translation(centre)
    scene = scene_of(mesh)
    c2w = np.asarray(c2w_from_angles(np.array([0.0, 0.0, 2.5]), -3.0, 4.0))
    depth = capture_depth(scene, CAM, c2w)
    # ray-sphere intersection in float64; rays have unit camera z so t is the z-depth
    d = rays_f64(CAM, c2w)
    oc = c2w[:3, 3] - centre
    a, b, c = (d * d).sum(-1), 2 * (d * oc).sum(-1), oc @ oc - r * r
    disc = b * b - 4 * a * c
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    sag = r * (1 - np.cos(np.radians(1.2)))  # the icosphere's deviation from the true sphere is below this
    # clear hits (away from the silhouette, where the polyhedron and the sphere disagree)
    clear = disc > 0.05 * (b * b)
    assert clear.sum() > 200
    err = np.abs(depth - t)[clear]
    assert err.max() < 2 * sag and err.max() / t[clear].max() < 1e-3
    assert np.all(depth[disc < -0.05 * (b * b)] == 0)
    pts = backproject(CAM, c2w, depth)
    assert len(pts) == int((depth > 0).sum())
    assert np.abs(np.linalg.norm(pts - centre, axis=1) - r).max() < 2 * sag


def test_backprojected_points_lie_on_their_triangles(castle):
    c2w = castle.start_c2w[:2]
    depth, tri = cast(castle, CAM, c2w.astype(np.float64))
    assert np.isfinite(depth).any()
    d32 = capture_depth(castle, CAM, c2w)
    pts = backproject(CAM, c2w, d32).astype(np.float64)
    t = tri[d32 > 0]
    v0, v1, v2 = (castle.mesh.triangles[t, k] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    plane_dist = np.abs(np.einsum("ij,ij->i", pts - v0, n))
    assert plane_dist.max() < 1e-5 * castle.scale * 10  # float32 depth and pose rounding only
    # barycentric coordinates inside the triangle (small tolerance for edge pixels)
    e0, e1, e2 = v1 - v0, v2 - v0, pts - v0
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (e2 * e0).sum(1), (e2 * e1).sum(1)
    den = d00 * d11 - d01 * d01
    bv, bw = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    assert min(bv.min(), bw.min(), (1 - bv - bw).min()) > -1e-3


def test_batched_equals_single_and_max_range(castle):
    c2w = castle.start_c2w
    batch = capture_depth(castle, CAM, c2w)
    assert batch.shape == (len(c2w), 48, 80) and batch.dtype == np.float32
    for k in range(len(c2w)):
        np.testing.assert_array_equal(batch[k], capture_depth(castle, CAM, c2w[k]))
    near = capture_depth(castle, CAM, c2w, max_range=20.0)
    np.testing.assert_array_equal(near, np.where(batch <= 20.0, batch, 0.0))


def test_rgb_is_shaded_and_black_on_misses(castle):
    depth, rgb = capture_depth(castle, CAM, castle.start_c2w[0], return_rgb=True)
    assert rgb.shape == (48, 80, 3) and rgb.min() >= 0.0 and rgb.max() <= 1.0
    assert np.all(rgb[depth == 0] == 0) and np.all(rgb[depth > 0].max(axis=-1) >= 0.25 * 0.8 - 1e-6)


def test_bad_pose_raises(castle):
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        capture_depth(castle, CAM, bad)
    with pytest.raises(ValueError, match=r"\[4, 4\]"):
        capture_depth(castle, CAM, np.eye(3))


def test_embree_backend_is_used(castle):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    assert isinstance(castle.intersector, RayMeshIntersector)
    assert isinstance(make_intersector(castle.mesh), RayMeshIntersector)


def test_segment_hits_mesh_against_a_plane():
    from magijax.sensor import segment_hits_mesh

    scene = scene_of(square_mesh(10.0))  # z = 0
    start = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [20.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    end = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.5], [3.0, 0.0, 1.0], [20.0, 0.0, -1.0], [1.0, 1.0, 1.0]])
    # through the plane; stops 0.5 above it (blocked only with a margin above 0.5); parallel to it; beside the
    # square; a pure rotation
    assert segment_hits_mesh(scene, start, end).tolist() == [True, False, False, False, False]
    assert segment_hits_mesh(scene, start, end, margin=0.6).tolist() == [True, True, False, False, False]
    assert segment_hits_mesh(scene, start[0], end[0]) is True


def test_several_cameras_in_one_ray_cast_equal_each_alone(castle):
    from magijax.camera import Camera
    from magijax.sensor import capture_depths

    big, small = Camera.from_fov(30, 50, 60.0), Camera.from_fov(12, 20, 45.0)
    c2w = castle.start_c2w
    d_big, d_small = capture_depths(castle, (big, small), c2w)
    np.testing.assert_array_equal(d_big, capture_depth(castle, big, c2w))
    np.testing.assert_array_equal(d_small, capture_depth(castle, small, c2w))
    one = capture_depths(castle, (small,), c2w[2])[0]
    assert one.shape == (12, 20) and np.array_equal(one, d_small[2]) and one.max() > 0
