"""The imagined map (imagine.py) and the planning step built on it: online training + occupancy query +
opacities + beam search in one program; the map's rules against float64 brute force of one view."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magijax import imagine
from magijax.actions import drone_grid, legal_moves
from magijax.camera import Camera, c2w_from_angles
from magijax.gain import coverage_gain, mark_observed, visibility
from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
from magijax.imagine import ImagineConfig, refresh
from magijax.occupancy.backends import OccupancyBackend
from magijax.occupancy.mapping import init_map, update_map
from magijax.occupancy.model import OccupancyConfig, init_model
from magijax.occupancy.train import make_online_train_step
from magijax.planner import PlannerConfig, PlanState, beam_search
from magijax.policies import make_plan_step
from magijax.splat import render

TINY = OccupancyConfig(name="tiny", global_points=32, global_dim=16, global_blocks=1, global_heads=2, global_qk=8,
                       global_ffn=16, global_out=16, local_k=4, local_scales=2, downsample=2, local_dim=8,
                       local_blocks=1, local_heads=1, local_qk=8, local_ffn=8, local_out=8,
                       query_hidden=(8, 16), head_hidden=(16,), chunk=128)
CAM = Camera.from_fov(12, 16, 60.0)
BOX = np.array([[-10.0, -10.0, 0.0], [10.0, 10.0, 10.0]])
ORACLE = OccupancyBackend("oracle")
KEY = jax.random.PRNGKey(0)
# the project's rules without the fog and trust_carving, so each test turns on the rule it checks
PLAIN = dict(trust_carving=False, fog=0.0)


def setup():
    proxies = sample_proxies(BOX[0], BOX[1], 300, seed=0)
    g = Gaussians.from_proxies(proxies, np.full(300, 0.5, np.float32), radii=radii_from_knn(proxies))
    # one synthetic observation: a wall 6 m in front of a camera at the box centre looking along +x
    c2w = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 0.0)
    # compiled whole (an op-by-op run costs a compile per primitive and shape)
    m = jax.jit(update_map)(init_map(256, 8, 300, BOX, points_per_view=64), CAM, c2w, jnp.full((12, 16), 6.0),
                            jnp.asarray(proxies), 0.5, max_range=30.0)
    graphdef, params = init_model(TINY, seed=0)
    icfg = ImagineConfig(backend=OccupancyBackend("learned", TINY, graphdef), online_lr=1e-2, online_samples=64,
                         **PLAIN)
    space = drone_grid(BOX[0], BOX[1], shape=(3, 3, 2))
    cfg = PlannerConfig(cam=CAM, space=space, d_th=5.0, tolerance=0.5, safety_radius=0.0, max_beams=3,
                        max_horizon=2)
    state = PlanState.create(cfg, g, space.state((0, 1, 0, 2, 0)))
    return cfg, icfg, state, imagine.init_belief(icfg, m, params), proxies


def with_oracle(belief, prob, **rules):
    """An oracle config with the given rules and ``prob [300]`` as its answers."""
    return ImagineConfig(backend=ORACLE, **{**PLAIN, **rules}), belief.replace(
        params={"prob": jnp.asarray(prob, jnp.float32)}, opt_state=None)


def frustum_float64(proxies):
    """Brute force in float64 for the one view of `setup`: camera at (-6, 0, 5) looking along +x (camera z),
    image 12 x 16, 60 deg vertical, range 30 m. Returns (z, u, v, inside)."""
    rel = np.asarray(proxies, np.float64) - np.array([-6.0, 0.0, 5.0])
    z = rel[:, 0]
    f = 6.0 / np.tan(np.radians(30.0))
    u = f * (-rel[:, 1]) / np.maximum(z, 1e-9) + 8.0  # camera x = -world y
    v = f * (-rel[:, 2]) / np.maximum(z, 1e-9) + 6.0  # camera y = -world z
    inside = (z > 0.05) & (u >= 0) & (u < 16) & (v >= 0) & (v < 12) & (z < 30.0)
    return z, u, v, inside


def test_one_program_trains_queries_and_plans():
    cfg, icfg, state, belief, proxies = setup()
    step = jax.jit(make_plan_step(cfg, icfg))
    key = jax.random.PRNGKey(1)
    new_state, new_belief, plan = step(state, belief, key)
    # (a) one online step, exactly as the standalone training step takes it
    online = make_online_train_step(icfg.backend.graphdef, TINY, imagine.optimizer(icfg), n_samples=64)
    want_params, _, want_loss = jax.jit(online)(belief.params, belief.opt_state, belief.map, jnp.asarray(proxies),
                                                key)
    assert float(new_belief.loss) > 0 and np.isclose(float(new_belief.loss), float(want_loss), rtol=1e-5)
    leaves_new = jax.tree_util.tree_leaves(new_belief.params)
    assert any(not np.array_equal(a, b) for a, b in zip(leaves_new, jax.tree_util.tree_leaves(belief.params)))
    for a, b in zip(leaves_new, jax.tree_util.tree_leaves(want_params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # (b) opacities = the > 0.5 rule on the trained model's occupancy of the proxies
    # (never-seen proxies stay at 0.5 and are not Gaussians)
    prob = jax.jit(icfg.backend.query)(want_params, belief.map, jnp.asarray(proxies))
    seen = np.asarray(belief.map.seen_at) > 0
    assert 0 < seen.sum() < len(seen)
    want_opacity = np.where(seen & (np.asarray(prob) > 0.5), np.asarray(prob), 0.0)
    np.testing.assert_allclose(new_state.gaussians.opacity, want_opacity, atol=1e-5)
    # (c) the plan is the beam search over those Gaussians
    ref = beam_search(new_state.gaussians, CAM, state.pose, cfg.space, 3, 2, d_th=5.0, tolerance=0.5)
    np.testing.assert_array_equal(plan.actions, ref.actions)
    np.testing.assert_allclose(plan.value, ref.value, rtol=1e-5)
    # a second call with new inputs reuses the executable
    step(new_state, new_belief, jax.random.PRNGKey(2))
    assert step._cache_size() == 1


def test_without_training_the_query_still_sets_opacities():
    _, icfg, state, belief, proxies = setup()
    icfg = dataclasses.replace(icfg, online_lr=0.0)
    g, new_belief = jax.jit(lambda g, b: refresh(icfg, g, b, KEY))(state.gaussians, belief)
    prob = np.asarray(jax.jit(icfg.backend.query)(belief.params, belief.map, jnp.asarray(proxies)))
    seen = np.asarray(belief.map.seen_at) > 0
    np.testing.assert_allclose(g.opacity, np.where(seen & (prob > 0.5), prob, 0.0), atol=1e-6)
    assert float(new_belief.loss) == 0.0


def test_seen_proxies_are_those_inside_a_frustum_within_range():
    _, _, _, belief, proxies = setup()
    _, u, v, want = frustum_float64(proxies)
    margin = (np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3)  # pixel-edge ties
    got = np.asarray(belief.map.seen_at) > 0
    assert want.sum() > 20 and np.array_equal(got[~margin], want[~margin])


def test_occupancy_budget_refreshes_due_proxies_round_robin():
    """With a budget of M proxies per step, repeated refreshes (no new view) reach the full refresh, M new
    proxies at a time, and proxies never seen are never Gaussians."""
    _, icfg, state, belief, _ = setup()
    full_cfg = dataclasses.replace(icfg, online_lr=0.0)
    want = np.asarray(jax.jit(lambda g, b: refresh(full_cfg, g, b, KEY))(state.gaussians, belief)[0].opacity)
    seen = np.asarray(belief.map.seen_at) > 0
    m = 40
    part = dataclasses.replace(full_cfg, budget=m)
    step = jax.jit(lambda g, b: refresh(part, g, b, KEY))
    g, b = state.gaussians, belief
    for i in range(-(-int(seen.sum()) // m)):
        g, b = step(g, b)
        q = np.asarray(b.map.queried_at) > 0
        assert q.sum() == min(m * (i + 1), seen.sum()) and not (q & ~seen).any()  # only seen proxies, M more each time
        op = np.asarray(g.opacity)
        np.testing.assert_allclose(op[q], want[q], atol=1e-6)
        assert (op[~q] == 0).all()
    assert q.sum() == seen.sum()
    np.testing.assert_allclose(np.asarray(g.opacity), want, atol=1e-6)
    assert step._cache_size() == 1


def test_trust_carving_clears_what_the_sensor_saw_through():
    """A backend that calls every seen proxy occupied (0.9): with trust_carving the proxies in front of the
    observed wall (camera depth < 6 m - tolerance, inside the frustum; brute force in float64) get opacity 0,
    the wall layer and the proxies behind it keep 0.9, never-seen ones stay 0; same with a budget."""
    _, _, state, belief, proxies = setup()
    z, u, v, inside = frustum_float64(proxies)
    margin = (np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3) | (np.abs(z - 5.5) < 1e-3)
    carved = inside & (z < 6.0 - 0.5)
    want = np.where(inside & ~carved, 0.9, 0.0)
    assert carved.sum() > 5 and (inside & ~carved).sum() > 5
    for budget in (None, 64):
        c, b = with_oracle(belief, np.full(300, 0.9), budget=budget)
        g0, _ = refresh(c, state.gaussians, b, KEY)
        g, b1 = refresh(dataclasses.replace(c, trust_carving=True), state.gaussians, b, KEY)
        op, op0 = np.asarray(g.opacity), np.asarray(g0.opacity)
        q = np.asarray(b1.map.queried_at) > 0
        np.testing.assert_allclose(op[q & ~margin], want[q & ~margin], atol=1e-6)
        np.testing.assert_array_equal(op[~margin], np.where(carved, 0.0, op0)[~margin])  # nothing else changes
        assert (op0[carved & q & ~margin] == np.float32(0.9)).all()  # without it they were obstacles


def test_fog_covers_unknown_space_and_is_never_an_obstacle():
    """fog = 0.2 with trust_carving: never-seen proxies (outside the one view's frustum, float64 brute force)
    get 0.2, seen proxies behind the wall (no carving evidence) at least 0.2, carved-free ones 0 and the wall
    layer the backend's occupancy; with a budget, seen proxies not yet queried get 0 unless unknown. The fog
    blocks no move, and a view turned away from the seen wall renders only the fog, all of it novel."""
    _, _, state, belief, proxies = setup()
    prob = np.where(np.arange(300) % 2 == 0, 0.9, 0.3).astype(np.float32)
    z, u, v, inside = frustum_float64(proxies)
    clear = ~((np.abs(u - np.round(u)) < 1e-3) | (np.abs(v - np.round(v)) < 1e-3)
              | (np.abs(np.abs(z - 6.0) - 0.5) < 1e-3))
    free, hidden = inside & (z < 5.5), inside & (z > 6.5)
    surface = inside & ~free & ~hidden
    m = belief.map
    np.testing.assert_array_equal((np.asarray(m.n_free) > 0)[clear], free[clear])
    np.testing.assert_array_equal((np.asarray(m.n_surface) > 0)[clear], surface[clear])
    assert min(free[clear].sum(), hidden[clear].sum(), surface[clear].sum(), (~inside)[clear].sum()) >= 3
    occupied = np.where(prob > 0.5, prob, 0.0)
    for budget in (None, 64):
        c, b = with_oracle(belief, prob, budget=budget, trust_carving=True)
        g0, _ = refresh(c, state.gaussians, b, KEY)
        g, b1 = refresh(dataclasses.replace(c, fog=0.2), state.gaussians, b, KEY)
        q = np.asarray(b1.map.queried_at) > 0
        seen_op = np.where(free, 0.0, np.where(q, occupied, 0.0))
        want = np.where(~inside, 0.2, np.where(hidden, np.maximum(seen_op, 0.2), seen_op))
        np.testing.assert_allclose(np.asarray(g.opacity)[clear], want[clear], atol=1e-6)
        assert (hidden[clear] & (prob[clear] < 0.5)).sum() >= 2  # some hidden proxies do change
        # the fog is not an obstacle: the same moves are legal with and without it
        pose = state.pose
        np.testing.assert_array_equal(legal_moves(drone_grid(BOX[0], BOX[1], shape=(3, 3, 2)), pose, g, 3.0)[1],
                                      legal_moves(drone_grid(BOX[0], BOX[1], shape=(3, 3, 2)), pose, g0, 3.0)[1])
    # looking back (azimuth 180 deg) from the observing camera sees no seen proxy: only the fog is rendered,
    # novel (novelty 1) wherever it is, and under the gain's median-depth rule (4 m of box behind the camera
    # holds too little fog for T to fall to 0.5) it gains nothing here
    c, b = with_oracle(belief, np.full(300, 0.9))
    g0, _ = refresh(c, state.gaussians, b, KEY)
    g, _ = refresh(dataclasses.replace(c, fog=0.2), state.gaussians, b, KEY)
    back = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 180.0)
    r0, r1 = render(g0, CAM, back), render(g, CAM, back)
    assert float(r0.alpha.max()) == 0.0 and 0.0 < float(r1.alpha.max()) < 0.5
    np.testing.assert_allclose(r1.novelty, r1.alpha, atol=1e-6)
    assert float(coverage_gain(r1, 5.0)) == 0.0
    for bad in (-0.1, 0.6):
        with pytest.raises(ValueError, match="fog"):
            dataclasses.replace(c, fog=bad)


def test_observe_marks_against_the_rendered_and_sensor_depth_and_fades():
    """`observe` from one render: the authors' rule marks against the rendered median depth only; the
    default also marks against the sensor's depth and fades by visibility, each equal to composing the
    gain module's functions by hand."""
    _, _, state, belief, proxies = setup()
    c, b = with_oracle(belief, np.full(300, 0.9))
    g, _ = refresh(c, state.gaussians, b, KEY)  # opaque Gaussians where the wall was seen
    pose = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 10.0)
    depth = jnp.full((12, 16), 9.0).at[:, :8].set(0.0)  # the sensor sees 9 m deep in the right half only
    rendered = render(g, CAM, pose)
    by_render = mark_observed(g, CAM, pose, rendered.depth, 0.5)
    by_both = mark_observed(g.replace(novelty=by_render), CAM, pose, depth, 0.5)
    faded = by_both * (1.0 - visibility(g, CAM, pose))
    authors = ImagineConfig(backend=ORACLE, **imagine.AUTHORS)
    args = (CAM, pose, depth, 0.5, 30.0)
    got_a, bel_a = imagine.observe(authors, g, b, *args)
    got_d, _ = imagine.observe(ImagineConfig(backend=ORACLE), g, b, *args)
    np.testing.assert_array_equal(got_a.novelty, by_render)
    np.testing.assert_allclose(got_d.novelty, faded, atol=1e-6)
    assert (np.asarray(by_render) == 1).sum() > (np.asarray(by_both) == 1).sum()  # the sensor marks more
    assert 0 < float(jnp.sum(by_both - faded))  # and the fade removes more
    assert int(bel_a.map.camera_count) == int(b.map.camera_count) + 1


def test_keep_hidden_and_surface_gaussians_spare_what_the_sensor_could_not_see():
    """A thin fog (nothing opaque) and a sensor that sees a wall 4 m ahead over the whole view; proxies behind
    the wall from a float64 frustum. Without either rule the view takes their novelty (the rendered depth and
    visibility reach past the wall). ``keep_hidden`` leaves exactly those novel and the others as without it.
    `with_surface` is M Gaussians at evenly strided buffer slots (opaque where the slot is used, novelty 0, the
    proxies' median radius) after the N proxies; drawn in `observe`, they stand where the sensor saw the wall,
    so the proxies behind it keep most of their novelty."""
    _, _, state, belief, proxies = setup()
    c, b = with_oracle(belief, np.full(300, 0.2), fog=0.15)
    g, _ = refresh(c, state.gaussians, b, KEY)
    pose = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 0.0)
    depth = jnp.full((12, 16), 4.0)
    args = (CAM, pose, depth, 0.5, 30.0)
    z, _, _, inside = frustum_float64(proxies)
    behind = inside & (z > 4.5 + 1e-3)
    front = ~inside | (z < 4.5 - 1e-3)
    plain, _ = imagine.observe(c, g, b, *args)
    assert behind.sum() > 20 and float(np.asarray(plain.novelty)[behind].mean()) < 0.5  # the flaw
    kept, _ = imagine.observe(dataclasses.replace(c, keep_hidden=True), g, b, *args)
    np.testing.assert_array_equal(np.asarray(kept.novelty)[behind], np.asarray(g.novelty)[behind])
    np.testing.assert_array_equal(np.asarray(kept.novelty)[front], np.asarray(plain.novelty)[front])

    m = update_map(b.map, *args[:3], g.means, 0.5, 30.0)
    cs = dataclasses.replace(c, surface_gaussians=100)
    drawn = imagine.with_surface(cs, g, m)
    assert imagine.with_surface(c, g, m) is g
    cap, used = m.points.shape[0], int(min(int(m.point_count), m.points.shape[0]))
    slots = np.arange(100) * cap // 100
    np.testing.assert_array_equal(drawn.means[:300], g.means)
    np.testing.assert_array_equal(drawn.means[300:], np.asarray(m.points)[slots])
    np.testing.assert_array_equal(drawn.opacity[300:], (slots < used).astype(np.float32))
    assert 0 < (slots < used).sum() < 100  # both used and unused slots are exercised
    np.testing.assert_array_equal(drawn.novelty[300:], 0.0)
    np.testing.assert_allclose(drawn.radii[300:], np.median(np.asarray(g.radii)))
    walled, _ = imagine.observe(cs, g, b, *args)
    assert walled.novelty.shape == (300,)
    assert float(np.asarray(walled.novelty)[behind].mean()) > 0.9


def test_observe_renders_the_gaussians_once_per_real_view(monkeypatch):
    """Marking and fading share one render (`render`, or `render_contributions` when fading): counted while
    tracing, with the default and the authors' rules."""
    _, _, state, belief, _ = setup()
    calls = []

    def counting(fn):
        def counted(*a, **k):
            calls.append(fn.__name__)
            return fn(*a, **k)
        return counted

    import magijax.gain
    from magijax.splat import render_contributions

    monkeypatch.setattr(magijax.gain, "render_contributions", counting(render_contributions))
    monkeypatch.setattr(imagine, "render", counting(render))
    pose = c2w_from_angles(jnp.array([-6.0, 0.0, 5.0]), 0.0, 10.0)
    for cfg in (ImagineConfig(backend=ORACLE), ImagineConfig(backend=ORACLE, **imagine.AUTHORS)):
        calls.clear()
        jax.make_jaxpr(lambda g, b: imagine.observe(cfg, g, b, CAM, pose, jnp.full((12, 16), 6.0), 0.5, 30.0))(
            state.gaussians, belief)
        assert len(calls) == 1, (cfg, len(calls))


def test_explore_hands_every_rule_of_the_config_to_the_imagined_map():
    from magijax.config import resolve
    from magijax.explore import _setup
    from magijax.scene import load_scene

    cfg = resolve("tiny", occupancy="carving", occupancy_budget=77, trust_carving=False, fog=0.3,
                  fade_seen_through=False, mark_sensor_depth=False, online_samples=33, keep_hidden=True,
                  surface_share=0.125)
    rules = _setup(load_scene("castle_60m"), cfg, "magician", 0).statics.rules
    assert (rules.budget, rules.trust_carving, rules.fog, rules.fade_seen_through, rules.mark_sensor_depth,
            rules.online_samples, rules.online_lr, rules.backend.name, rules.keep_hidden,
            rules.surface_gaussians) == (77, False, 0.3, False, False, 33, 0.0, "carving", True, 256)
    # the learned backend's episode records which weights it ran (metrics.json "checkpoint")
    import json

    from magijax.occupancy.backends import default_checkpoint

    learned = _setup(load_scene("castle_60m"), resolve("tiny"), "random", 0)
    info = json.loads(default_checkpoint().with_suffix(".json").read_text())
    assert learned.checkpoint == {"path": str(default_checkpoint()), "weights_sha256": info["weights_sha256"]}
    assert learned.statics.rules.online_lr == resolve("tiny").online_lr


@dataclasses.dataclass(frozen=True)
class BoxesAlong(OccupancyBackend):
    """The learned backend (its proxy queries are the network's) whose `query_points` answers 1 inside cubes
    of half-width 0.05 m around ``boxes`` and 0 elsewhere: an analytic occupancy for `occupied_along`."""

    boxes: tuple = ()

    def query_points(self, params, map_state, points):
        c = jnp.asarray(self.boxes, jnp.float32).reshape(-1, 3)
        return jnp.any(jnp.all(jnp.abs(points[:, None] - c[None]) <= 0.05, -1), -1).astype(jnp.float32)


def test_occupied_along_asks_the_model_along_each_move_and_the_plan_keeps_clear():
    """`policies.occupied_along` against analytic occupancy: a move is stopped when one of its K = 3 points
    (1/3, 2/3 and the end of the move) is occupied, not for occupancy between them, beyond the end or at the
    start, never a rotation (all its points are the start), never a flown move; the planning step then
    starts with another move than the one it takes without the test, as the same search given the stopped
    moves as not allowed (`PlanState.first_ok`)."""
    from magijax.policies import occupied_along

    cfg, icfg, state, belief, _ = setup()
    space, pose = cfg.space, state.pose
    nxt, _ = space.successors(pose)
    p0, p1 = np.asarray(space.position(pose), np.float64), np.asarray(space.position(nxt), np.float64)
    moves = [int(a) for a in np.flatnonzero(np.any(p1 != p0, -1))]
    plain = dataclasses.replace(icfg, backend=BoxesAlong("learned", TINY, icfg.backend.graphdef))
    ref_step = jax.jit(make_plan_step(cfg, plain))
    _, _, free = ref_step(state, belief, KEY)
    best = int(free.actions[0])  # the first move without the test
    assert best in moves and len(moves) == 4
    mid, end, flown_move = [a for a in moves if a != best]
    at = lambda a, f: tuple(p0 + f * (p1[a] - p0))  # noqa: E731  the point at fraction f of move a
    boxes = (at(best, 2 / 3), at(mid, 0.5), at(mid, 1.3), at(end, 1.0), at(flown_move, 1.0), tuple(p0))
    along = dataclasses.replace(plain, backend=dataclasses.replace(plain.backend, boxes=boxes), along_moves=3)
    flown = np.full((3, 2, 3), np.nan, np.float32)
    flown[2] = [p0, p1[flown_move]]
    want = np.isin(np.arange(len(p1)), [best, end])
    np.testing.assert_array_equal(np.asarray(occupied_along(along, space, pose, belief, flown)), want)
    np.testing.assert_array_equal(np.asarray(occupied_along(along, space, pose, belief)),
                                  want | (np.arange(len(p1)) == flown_move))
    # the planning step (no flown moves here): as the same search with those moves not allowed
    _, _, plan = jax.jit(make_plan_step(cfg, along))(state, belief, KEY)
    want[flown_move] = True
    _, _, ref = ref_step(state.replace(first_ok=jnp.asarray(~want)), belief, KEY)
    np.testing.assert_array_equal(plan.actions, ref.actions)
    np.testing.assert_allclose(plan.value, ref.value, rtol=1e-6)
    assert not want[int(plan.actions[0])] and int(plan.actions[0]) != best
