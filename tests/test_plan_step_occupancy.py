"""plan_step with the occupancy model inside: online training + occupancy query + beam search, one program."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from magijax.actions import drone_grid
from magijax.camera import Camera, c2w_from_angles
from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
from magijax.occupancy.backends import OccupancyBackend
from magijax.occupancy.mapping import init_map, update_map
from magijax.occupancy.model import OccupancyConfig, init_model
from magijax.occupancy.train import make_online_train_step
from magijax.planner import PlannerConfig, PlanState, beam_search, make_plan_step

TINY = OccupancyConfig(name="tiny", global_points=32, global_dim=16, global_blocks=1, global_heads=2, global_qk=8,
                       global_ffn=16, global_out=16, local_k=4, local_scales=2, downsample=2, local_dim=8,
                       local_blocks=1, local_heads=1, local_qk=8, local_ffn=8, local_out=8,
                       query_hidden=(8, 16), head_hidden=(16,), chunk=128)
CAM = Camera.from_fov(12, 16, 60.0)
BOX = np.array([[-10.0, -10.0, 0.0], [10.0, 10.0, 10.0]])


def setup():
    proxies = sample_proxies(BOX[0], BOX[1], 300, seed=0)
    g = Gaussians.from_proxies(proxies, np.full(300, 0.5, np.float32), radii=radii_from_knn(proxies))
    # one synthetic observation: a wall 6 m in front of a camera at the box centre looking along +x
    c2w = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 0.0)
    m = update_map(init_map(256, 8, 300, BOX, points_per_view=64), CAM, c2w, jnp.full((12, 16), 6.0),
                   jnp.asarray(proxies), 0.5, max_range=30.0)
    graphdef, params = init_model(TINY, seed=0)
    backend = OccupancyBackend("learned", TINY, graphdef)
    optimizer = optax.adamw(1e-2)
    online = make_online_train_step(graphdef, TINY, optimizer, n_samples=64)
    space = drone_grid(BOX[0], BOX[1], shape=(3, 3, 2))
    cfg = PlannerConfig(cam=CAM, space=space, d_th=5.0, tolerance=0.5, safety_radius=0.0, max_beams=3,
                        max_horizon=2, occupancy=backend, online_train=online)
    state = PlanState.create(cfg, g, space.state((0, 1, 0, 2, 0)), map=m, params=params,
                             opt_state=optimizer.init(params))
    return cfg, state, backend, online, proxies


def frustum_float64(proxies):
    """Brute force in float64 for the one view of `setup`: camera at (-6, 0, 5) looking along +x (camera z),
    image 12 x 16, 60 deg vertical, range 30 m. Returns (z, u, v, inside)."""
    rel = np.asarray(proxies, np.float64) - np.array([-6.0, 0.0, 5.0])
    z = rel[:, 0]
    f = 6.0 / np.tan(np.radians(30.0))
    u = f * (-rel[:, 1]) / np.maximum(z, 1e-9) + 8.0  # camera x = -world y
    v = f * (-rel[:, 2]) / np.maximum(z, 1e-9) + 6.0  # camera y = -world z
    inside = (z > 1e-6) & (u >= 0) & (u < 16) & (v >= 0) & (v < 12) & (z < 30.0)
    return z, u, v, inside


def test_one_program_trains_queries_and_plans():
    cfg, state, backend, online, proxies = setup()
    step = jax.jit(make_plan_step(cfg))
    key = jax.random.PRNGKey(1)
    new_state, plan = step(state, key)
    # (a) one online step, exactly as the standalone training step takes it
    want_params, _, want_loss = jax.jit(online)(state.params, state.opt_state, state.map, jnp.asarray(proxies), key)
    assert float(new_state.loss) > 0 and np.isclose(float(new_state.loss), float(want_loss), rtol=1e-5)
    leaves_new = jax.tree_util.tree_leaves(new_state.params)
    leaves_old = jax.tree_util.tree_leaves(state.params)
    assert any(not np.array_equal(a, b) for a, b in zip(leaves_new, leaves_old))
    for a, b in zip(leaves_new, jax.tree_util.tree_leaves(want_params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # (b) opacities = the > 0.5 rule on the trained model's occupancy of the proxies
    # (never-seen proxies stay at 0.5 and are not Gaussians)
    prob = jax.jit(backend.query)(want_params, state.map, jnp.asarray(proxies))
    seen = np.asarray(state.map.seen_at) > 0
    assert 0 < seen.sum() < len(seen)
    want_opacity = np.where(seen & (np.asarray(prob) > 0.5), np.asarray(prob), 0.0)
    np.testing.assert_allclose(new_state.gaussians.opacity, want_opacity, atol=1e-5)
    # (c) the plan is the beam search over those Gaussians
    ref = beam_search(new_state.gaussians, CAM, state.pose, cfg.space, 3, 2, d_th=5.0, tolerance=0.5)
    np.testing.assert_array_equal(plan.actions, ref.actions)
    np.testing.assert_allclose(plan.value, ref.value, rtol=1e-5)
    # a second call with new inputs reuses the executable
    step(new_state, jax.random.PRNGKey(2))
    assert step._cache_size() == 1


def test_without_training_the_query_still_sets_opacities():
    cfg, state, backend, _, proxies = setup()
    cfg = dataclasses.replace(cfg, online_train=None)
    new_state, _ = jax.jit(make_plan_step(cfg))(state, jax.random.PRNGKey(0))
    prob = np.asarray(jax.jit(backend.query)(state.params, state.map, jnp.asarray(proxies)))
    seen = np.asarray(state.map.seen_at) > 0
    np.testing.assert_allclose(new_state.gaussians.opacity, np.where(seen & (prob > 0.5), prob, 0.0), atol=1e-6)
    assert float(new_state.loss) == 0.0


def test_seen_proxies_are_those_inside_a_frustum_within_range():
    _, state, _, _, proxies = setup()
    _, u, v, want = frustum_float64(proxies)
    margin = (np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3)  # pixel-edge ties
    got = np.asarray(state.map.seen_at) > 0
    assert want.sum() > 20 and np.array_equal(got[~margin], want[~margin])


def test_occupancy_budget_refreshes_due_proxies_round_robin():
    """With a budget of M proxies per step, repeated refreshes (no new view) reach the full refresh, M new
    proxies at a time, and proxies never seen are never Gaussians."""
    cfg, state, backend, _, proxies = setup()
    full = jax.jit(lambda st: make_plan_step(dataclasses.replace(cfg, online_train=None))(st, jax.random.PRNGKey(0))[0])
    want = np.asarray(full(state).gaussians.opacity)
    seen = np.asarray(state.map.seen_at) > 0
    m = 40
    part = dataclasses.replace(cfg, online_train=None, occupancy_budget=m)
    from magijax.planner import refresh_occupancy
    step = jax.jit(lambda st: refresh_occupancy(part, st, jax.random.PRNGKey(0)))
    st = state
    done = np.zeros(len(seen), bool)
    for i in range(-(-int(seen.sum()) // m)):
        st = step(st)
        q = np.asarray(st.map.queried_at) > 0
        assert q.sum() == min(m * (i + 1), seen.sum()) and not (q & ~seen).any()  # only seen proxies, M more each time
        op = np.asarray(st.gaussians.opacity)
        np.testing.assert_allclose(op[q], want[q], atol=1e-6)
        assert (op[~q] == 0).all()
        done = q
    assert done.sum() == seen.sum()
    np.testing.assert_allclose(np.asarray(st.gaussians.opacity), want, atol=1e-6)
    assert step._cache_size() == 1


def test_trust_carving_clears_what_the_sensor_saw_through():
    """A backend that calls every seen proxy occupied (0.9): with trust_carving the proxies in front of the
    observed wall (camera depth < 6 m - tolerance, inside the frustum; brute force in float64) get opacity 0,
    the wall layer and the proxies behind it keep 0.9, never-seen ones stay 0; same with a budget."""
    cfg, state, _, _, proxies = setup()
    oracle = OccupancyBackend("oracle")
    state = state.replace(params={"prob": jnp.full((300,), 0.9, jnp.float32)})
    z, u, v, inside = frustum_float64(proxies)
    margin = (np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3) | (np.abs(z - 5.5) < 1e-3)
    carved = inside & (z < 6.0 - 0.5)
    want = np.where(inside & ~carved, 0.9, 0.0)
    assert carved.sum() > 5 and (inside & ~carved).sum() > 5
    from magijax.planner import refresh_occupancy
    for budget in (None, 64):
        c = dataclasses.replace(cfg, occupancy=oracle, online_train=None, occupancy_budget=budget)
        plain = refresh_occupancy(c, state, jax.random.PRNGKey(0))
        st = refresh_occupancy(dataclasses.replace(c, trust_carving=True), state, jax.random.PRNGKey(0))
        op, op0 = np.asarray(st.gaussians.opacity), np.asarray(plain.gaussians.opacity)
        q = np.asarray(st.map.queried_at) > 0
        np.testing.assert_allclose(op[q & ~margin], want[q & ~margin], atol=1e-6)
        np.testing.assert_array_equal(op[~margin], np.where(carved, 0.0, op0)[~margin])  # nothing else changes
        assert (op0[carved & q & ~margin] == np.float32(0.9)).all()  # without it they were obstacles


def test_unseen_opacity_is_a_fog_over_never_seen_space_and_never_an_obstacle():
    """unseen_opacity = 0.2: the proxies outside the one view's frustum (brute force in float64) get 0.2,
    the seen ones the backend's 0.9 once queried and 0 before (with a budget); the fog blocks no move; a
    view turned away from the seen wall renders only the fog, all of it novel."""
    cfg, state, _, _, proxies = setup()
    oracle = OccupancyBackend("oracle")
    state = state.replace(params={"prob": jnp.full((300,), 0.9, jnp.float32)})
    _, u, v, inside = frustum_float64(proxies)
    margin = (np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3)
    from magijax.actions import legal_moves
    from magijax.gain import coverage_gain
    from magijax.planner import refresh_occupancy
    from magijax.splat import render
    for budget in (None, 64):
        c = dataclasses.replace(cfg, occupancy=oracle, online_train=None, occupancy_budget=budget,
                                safety_radius=3.0)
        plain = refresh_occupancy(c, state, jax.random.PRNGKey(0))
        fog = refresh_occupancy(dataclasses.replace(c, unseen_opacity=0.2), state, jax.random.PRNGKey(0))
        op, op0 = np.asarray(fog.gaussians.opacity), np.asarray(plain.gaussians.opacity)
        q = np.asarray(fog.map.queried_at) > 0
        want = np.where(inside, np.where(q, 0.9, 0.0), 0.2)
        np.testing.assert_allclose(op[~margin], want[~margin], atol=1e-6)
        np.testing.assert_array_equal(op[inside & ~margin], op0[inside & ~margin])  # seen: unchanged
        assert (~inside).sum() > 20 and (op0[~inside & ~margin] == 0).all()
        # the fog is not an obstacle: the same moves are legal with and without it
        pose = c.space.state((1, 1, 0, 2, 0))
        np.testing.assert_array_equal(legal_moves(c.space, pose, fog.gaussians, 3.0)[1],
                                      legal_moves(c.space, pose, plain.gaussians, 3.0)[1])
    # looking back (azimuth 180 deg) from the observing camera sees no seen proxy: only the fog is rendered,
    # novel (novelty 1) wherever it is, and under the gain's median-depth rule (4 m of box behind the camera
    # holds too little fog for T to fall to 0.5) it gains nothing here
    back = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 180.0)
    r0, r1 = render(plain.gaussians, CAM, back), render(fog.gaussians, CAM, back)
    assert float(r0.alpha.max()) == 0.0 and 0.0 < float(r1.alpha.max()) < 0.5
    np.testing.assert_allclose(r1.novelty, r1.alpha, atol=1e-6)
    assert float(coverage_gain(r1, 5.0)) == 0.0
    for bad in (-0.1, 0.6):
        with pytest.raises(ValueError, match="unseen_opacity"):
            refresh_occupancy(dataclasses.replace(c, unseen_opacity=bad), state, jax.random.PRNGKey(0))


def test_unknown_fog_also_covers_space_hidden_behind_the_seen_surface():
    """fog = "unknown": the seen proxies behind the wall (no carving evidence; float64 brute force against
    the 6 m wall and the 0.5 m tolerance) get at least the fog's 0.2, where "unseen" leaves them to the
    backend (0 below occupancy 0.5); carved-free, surface and never-seen proxies are as under "unseen"."""
    cfg, state, _, _, proxies = setup()
    prob = np.where(np.arange(300) % 2 == 0, 0.9, 0.3).astype(np.float32)
    state = state.replace(params={"prob": jnp.asarray(prob)})
    z, u, v, inside = frustum_float64(proxies)
    clear = ~((np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3)
              | (np.abs(np.abs(z - 6.0) - 0.5) < 1e-3))
    free, hidden = inside & (z < 5.5), inside & (z > 6.5)
    surface = inside & ~free & ~hidden
    from magijax.planner import refresh_occupancy

    c = dataclasses.replace(cfg, occupancy=OccupancyBackend("oracle"), online_train=None, trust_carving=True,
                            unseen_opacity=0.2)
    m = state.map
    n_free, n_surf = np.asarray(m.n_free), np.asarray(m.n_surface)
    np.testing.assert_array_equal((n_free > 0)[clear], free[clear])
    np.testing.assert_array_equal((n_surf > 0)[clear], surface[clear])
    assert min(free[clear].sum(), hidden[clear].sum(), surface[clear].sum(), (~inside)[clear].sum()) >= 3
    occupied = np.where(prob > 0.5, prob, 0.0)
    unseen = np.asarray(refresh_occupancy(c, state, jax.random.PRNGKey(0)).gaussians.opacity)
    unknown = np.asarray(refresh_occupancy(dataclasses.replace(c, fog="unknown"), state,
                                           jax.random.PRNGKey(0)).gaussians.opacity)
    want_unseen = np.where(~inside, 0.2, np.where(free, 0.0, occupied))
    want_unknown = np.where(hidden, np.maximum(occupied, 0.2), want_unseen)
    np.testing.assert_allclose(unseen[clear], want_unseen[clear], atol=1e-6)
    np.testing.assert_allclose(unknown[clear], want_unknown[clear], atol=1e-6)
    assert (hidden[clear] & (prob[clear] < 0.5)).sum() >= 2  # some hidden proxies do change
    with pytest.raises(ValueError, match="fog"):
        refresh_occupancy(dataclasses.replace(c, fog="everywhere"), state, jax.random.PRNGKey(0))
