"""The map (update_map, carving, reservoir), ground-truth labels and the three occupancy backends."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import square_mesh
from magijax.camera import Camera, c2w_from_angles
from magijax.occupancy import backends as B
from magijax.occupancy import data as D
from magijax.occupancy.mapping import carving_evidence, carving_probability, init_map, update_map
from magijax.occupancy.model import SMALL
from magijax.scene import Scene, make_intersector
from magijax.sensor import capture_depth

CAM = Camera.from_fov(24, 32, 60.0)
BOX = np.array([[-20.0, -20.0, -5.0], [20.0, 20.0, 15.0]])


def scene_of(mesh, name="procedural", kind="outdoor", box=None):
    lo, hi = mesh.bounds
    box = np.stack([lo, hi]) if box is None else box
    return Scene(name=name, path=None, mesh=mesh, kind=kind, scene_box=box, camera_box=box, grid_shape=(1, 1, 1),
                 start_indices=np.zeros((1, 5), np.int64), ground_clearance=0.5, settings_source="test", settings={},
                 intersector=make_intersector(mesh))


@pytest.fixture(scope="module")
def plane_view():
    scene = scene_of(square_mesh(50.0), box=BOX)
    c2w = np.asarray(c2w_from_angles(np.array([0.0, 0.0, 10.0]), -90.0, 0.0))  # straight down from 10 m
    return scene, c2w, capture_depth(scene, CAM, c2w, max_range=100.0)


def test_update_map_appends_points_camera_and_carves(plane_view):
    scene, c2w, depth = plane_view
    proxies = np.array([[0.0, 0.0, 5.0],     # between camera and plane: free
                        [1.0, 1.0, 0.1],     # on the plane (within tolerance): surface
                        [0.0, 0.0, -3.0],    # behind the plane: unknown
                        [40.0, 40.0, 5.0]],  # outside the frustum: unknown
                       np.float32)
    state = init_map(1000, 3, 4, BOX, points_per_view=300)
    state = jax.jit(update_map, static_argnums=(1,))(state, CAM, c2w, depth, proxies, 0.5)
    assert int(state.point_count) == 300 and int(np.asarray(state.valid).sum()) == 300
    pts = np.asarray(state.points)[np.asarray(state.valid)]
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-4)  # back-projected onto the plane
    assert len(np.unique(pts, axis=0)) == 300  # distinct pixels
    np.testing.assert_allclose(np.asarray(state.cameras[0]), [0, 0, 10], atol=1e-6)
    assert int(state.camera_count) == 1 and np.asarray(state.camera_valid).tolist() == [True, False, False]
    np.testing.assert_array_equal(np.asarray(state.n_free), [1, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(state.n_surface), [0, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(carving_probability(state.n_free, state.n_surface)), [0, 1, 0.5, 0.5])


def test_buffer_becomes_a_reservoir_when_full_and_history_a_ring(plane_view):
    scene, c2w, depth = plane_view
    state = init_map(64, 2, 0, BOX, points_per_view=48)
    step = jax.jit(update_map, static_argnums=(1,))
    for _ in range(3):
        state = step(state, CAM, c2w, depth, np.zeros((0, 3), np.float32), 0.5)
    assert int(state.point_count) == 144 and bool(np.asarray(state.valid).all())
    np.testing.assert_allclose(np.asarray(state.points)[:, 2], 0.0, atol=1e-4)  # only observed points
    assert int(state.camera_count) == 3 and np.asarray(state.camera_valid).all()
    # pure: the same inputs give the same map, bit for bit
    again = init_map(64, 2, 0, BOX, points_per_view=48)
    for _ in range(3):
        again = step(again, CAM, c2w, depth, np.zeros((0, 3), np.float32), 0.5)
    np.testing.assert_array_equal(np.asarray(again.points), np.asarray(state.points))


def test_reservoir_keeps_a_uniform_sample_of_all_views():
    # 8 "views" of 32 distinct points each into 64 slots: each view should keep ~ 64 / 8 of its points
    cam = Camera.from_fov(4, 8, 60.0)
    step = jax.jit(update_map, static_argnums=(1,))
    kept = np.zeros(8)
    for trial in range(20):
        st = init_map(64, 8, 0, BOX, points_per_view=32)
        for v in range(8):
            depth = np.full((4, 8), 1.0 + v, np.float32)  # view v's points sit at z = 1 + v
            st = step(st, cam, np.eye(4, dtype=np.float32), depth, np.zeros((0, 3), np.float32), 0.1, None,
                      jax.random.PRNGKey(100 * trial + v))
        z = np.round(np.asarray(st.points)[:, 2]).astype(int)
        kept += np.bincount(z - 1, minlength=8)
    share = kept / kept.sum()
    assert np.abs(share - 1 / 8).max() < 0.05, share


def test_carving_rules():
    n_free, n_surface = np.array([0, 2, 0, 1]), np.array([0, 0, 3, 1])
    np.testing.assert_array_equal(np.asarray(carving_probability(n_free, n_surface)), [0.5, 0, 1, 1])
    np.testing.assert_array_equal(np.asarray(carving_probability(n_free, n_surface, "free_wins")), [0.5, 0, 1, 0])
    with pytest.raises(ValueError, match="carving rule"):
        carving_probability(n_free, n_surface, "vote")
    # the classes behind both: exclusive, and unknown = no evidence at all, whatever the rule
    for rule, free, surf in (("surface_wins", [0, 1, 0, 0], [0, 0, 1, 1]), ("free_wins", [0, 1, 0, 1], [0, 0, 1, 0])):
        f, s_, u = (np.asarray(x) for x in carving_evidence(n_free, n_surface, rule))
        np.testing.assert_array_equal(f, np.array(free, bool))
        np.testing.assert_array_equal(s_, np.array(surf, bool))
        np.testing.assert_array_equal(u, [True, False, False, False])


def test_procedural_and_mesh_labels_are_inside_or_within_the_shell():
    box = D.Primitive("box", np.array([0.0, 0.0, 5.0]), np.array([4.0, 2.0, 5.0]), yaw=0.0)
    p = np.array([[0.0, 0.0, 5.0], [4.0, 0.0, 5.0], [7.0, 0.0, 5.0], [0.0, 0.0, 12.0], [5.0, 3.0, 5.0]])
    np.testing.assert_allclose(box.sdf(p), [-2.0, 0.0, 3.0, 2.0, np.sqrt(2.0)], atol=1e-12)
    turned = D.Primitive("box", np.array([0.0, 0.0, 5.0]), np.array([4.0, 2.0, 5.0]), yaw=np.pi / 2)
    assert turned.sdf(np.array([[0.0, 3.5, 5.0]]))[0] < 0 < box.sdf(np.array([[0.0, 3.5, 5.0]]))[0]
    mesh = trimesh.creation.box(extents=[20.0, 20.0, 20.0])
    mesh.apply_translation([0.0, 0.0, 10.0])
    scene = scene_of(mesh, box=np.array([[-30.0, -30.0, 0.0], [30.0, 30.0, 30.0]]))
    shell = D.SHELL_FRACTION * scene.scale  # 0.9 m
    occ = D.mesh_occupancy(scene)(np.array([[0.0, 0.0, 10.0], [10.0 + 0.5 * shell, 0.0, 10.0],
                                            [10.0 + 2.0 * shell, 0.0, 10.0], [25.0, 25.0, 25.0]]))
    np.testing.assert_array_equal(occ, [True, True, False, False])


def test_carving_and_oracle_backends():
    mesh = trimesh.creation.box(extents=[20.0, 20.0, 20.0])
    mesh.apply_translation([0.0, 0.0, 10.0])
    scene = scene_of(mesh, box=np.array([[-30.0, -30.0, 0.0], [30.0, 30.0, 30.0]]))
    proxies = np.array([[0.0, 0.0, 10.0], [25.0, 25.0, 25.0], [0.0, 25.0, 5.0]], np.float32)
    state = init_map(128, 4, 3, scene.scene_box)
    state = state.replace(n_free=jnp.array([0, 1, 0]), n_surface=jnp.array([1, 0, 0]))
    carving, cparams = B.load_backend("carving")
    np.testing.assert_array_equal(np.asarray(jax.jit(carving.query)(cparams, state, proxies)), [1.0, 0.0, 0.5])
    oracle, oparams = B.load_backend("oracle", scene=scene, proxies=proxies)
    np.testing.assert_array_equal(np.asarray(oracle.query(oparams, state, proxies)), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="3 proxies"):
        carving.query(cparams, state, proxies[:2])
    with pytest.raises(ValueError, match="scene= and proxies="):
        B.load_backend("oracle")
    with pytest.raises(ValueError, match="unknown occupancy backend"):
        B.load_backend("magic")


def test_learned_backend_loads_the_shipped_checkpoint_and_runs_with_the_map_update_in_one_jit(plane_view):
    scene, c2w, depth = plane_view
    learned, params = B.load_backend("learned", expect=SMALL)
    assert learned.cfg == SMALL
    rng = np.random.default_rng(0)
    proxies = np.concatenate([rng.uniform(BOX[0], BOX[1], (150, 3)),       # mostly unseen
                              rng.uniform([-3, -3, 1], [3, 3, 9], (150, 3))]  # under the camera: carved free
                             ).astype(np.float32)
    fn = B.occupancy_fn(learned, params)

    @jax.jit
    def observe_and_query(params, state, depth):
        state = update_map(state, CAM, c2w, depth, proxies, 0.5)
        return learned.query(params, state, proxies), fn(state, proxies), learned.query_points(params, state,
                                                                                             proxies[:7]), state

    prob, prob_fn, anywhere, state = observe_and_query(params, init_map(512, 8, 300, BOX), depth)
    prob = np.asarray(prob)
    assert prob.shape == (300,) and np.all((prob >= 0) & (prob <= 1)) and prob.std() > 1e-3
    np.testing.assert_allclose(np.asarray(prob_fn), prob, atol=1e-6)
    # carved-free proxies (between the camera and the plane) come out less occupied than the unobserved ones
    free = np.asarray(state.n_free) > 0
    unseen = (np.asarray(state.n_free) == 0) & (np.asarray(state.n_surface) == 0)
    assert free.sum() > 5 and unseen.sum() > 5 and prob[free].mean() < prob[unseen].mean()
    # any points, without carving evidence
    anywhere = np.asarray(anywhere)
    assert anywhere.shape == (7,) and np.all((anywhere >= 0) & (anywhere <= 1))
    with pytest.raises(ValueError, match="300 proxies"):
        learned.query(params, state, proxies[:7])


def test_learned_query_does_not_depend_on_the_last_bit_of_the_frame(plane_view):
    """Point sampling hashes the stored world buffer, not the normalised coordinates (x - c) / r, whose last
    bit can differ between compilations (jit vs eager): nudging r by one ulp must not change the answer."""
    scene, c2w, depth = plane_view
    learned, params = B.load_backend("learned")
    rng = np.random.default_rng(1)
    proxies = rng.uniform(BOX[0], BOX[1], (64, 3)).astype(np.float32)
    state = jax.jit(update_map, static_argnums=(1,))(init_map(512, 8, 64, BOX), CAM, c2w, depth, proxies, 0.5)
    nudged = state.replace(radius=jnp.nextafter(state.radius, jnp.float32(np.inf)))
    query = jax.jit(dataclasses.replace(learned, chunk=64).query)
    np.testing.assert_allclose(np.asarray(query(params, nudged, proxies)), np.asarray(query(params, state, proxies)),
                               atol=1e-4)


@settings(max_examples=40, deadline=None)
@given(counts=st.lists(st.tuples(st.integers(0, 5), st.integers(0, 5)), min_size=1, max_size=30),
       rule=st.sampled_from(("surface_wins", "free_wins")))
def test_carving_classes_partition_the_proxies(counts, rule):
    """Property: free, surface and unknown are exclusive and exhaustive for any counts; unknown is exactly
    "no evidence"; the carving occupancy is 0 / 1 / 0.5 on them."""
    n_free, n_surface = (np.array(c, np.int32) for c in zip(*counts))
    f, s, u = (np.asarray(x) for x in carving_evidence(n_free, n_surface, rule))
    np.testing.assert_array_equal(f.astype(int) + s.astype(int) + u.astype(int), 1)
    np.testing.assert_array_equal(u, (n_free == 0) & (n_surface == 0))
    p = np.asarray(carving_probability(n_free, n_surface, rule))
    np.testing.assert_array_equal(p, np.where(s, 1.0, np.where(f, 0.0, 0.5)))
