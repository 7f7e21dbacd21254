"""Beam search against brute force on tiny scenes (12 x 16 images, a few hundred Gaussians)."""

import dataclasses
import functools
import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from magijax import planner as P
from magijax.actions import NO_ACTION, ActionSpace, DronePose, drone_grid, legal_moves, wheeled
from magijax.camera import Camera
from magijax.gain import coverage_gain, mark_observed
from magijax.gaussians import Gaussians
from magijax.planner import PlannerConfig, PlanState, _search_jit, beam_search, make_plan_step
from magijax.splat import render

CAM = Camera.from_fov(12, 16, 60.0)
SPACE = drone_grid([-8.0, -8.0, 0.0], [8.0, 8.0, 4.0], shape=(4, 4, 2))
D_TH, TOL, SAFETY = 6.0, 0.5, 0.5
START = (1, 0, 0, 2, 2)  # x = -2, y = -6, z = 1, level, azimuth 72 deg (towards the blob)
# a small fragment budget for 12 x 16 views keeps the thousands of test renders cheap; the planner and the
# brute force use the same renderer settings, so their values stay comparable
RENDER = {"max_fragments": 8192}
N = 300


def make_gaussians(n=N, seed=0, novelty=None):
    """A random blob around the origin: about half of it opaque enough to be an obstacle."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([-3.0, -3.0, 0.0], [3.0, 3.0, 3.0], (n, 3))
    nov = np.ones(n) if novelty is None else novelty
    return Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.full((n,), 0.35, jnp.float32),
                     opacity=jnp.asarray(rng.uniform(0.2, 0.9, n), jnp.float32),
                     novelty=jnp.asarray(nov, jnp.float32))


G = make_gaussians()


def take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def search(g=G, start=START, space=SPACE, n_beams=1, horizon=1, safety=SAFETY, **kw):
    return beam_search(g, CAM, space.state(start) if isinstance(start, tuple) else start, space, n_beams,
                       horizon, d_th=D_TH, tolerance=TOL, safety_radius=safety, render_options=RENDER, **kw)


@jax.jit
def _rollout(g, start_index, seqs, safety):
    """Brute force over every action sequence ``seqs [S, H]`` from the start: stepping, testing validity,
    rendering and marking observed one move at a time. Returns value ``[S]`` (-inf when any move is
    invalid), gains ``[S, H]``, move validity ``[S, H]`` and poses ``[S, H, 5]``."""
    def run(seq):
        def step(carry, a):
            state, nov, value = carry
            nxt, valid = legal_moves(SPACE, state, g, safety)
            s1 = take(nxt, a)
            c2w = SPACE.c2w(s1)
            gn = g.replace(novelty=nov)
            r = render(gn, CAM, c2w, **RENDER)
            gain = coverage_gain(r, D_TH)
            value = jnp.where(valid[a], value + gain, -jnp.inf)
            nov = mark_observed(gn, CAM, c2w, r.depth, TOL)
            return (s1, nov, value), (gain, valid[a], s1.index)
        init = (DronePose(index=start_index), g.novelty, jnp.float32(0.0))
        (_, _, value), (gains, valid, poses) = jax.lax.scan(step, init, seq)
        return value, gains, valid, poses
    return jax.vmap(run)(seqs)


@functools.lru_cache(maxsize=None)
def brute_force(horizon=3):
    """All ``10^horizon`` sequences from START in G (computed once for the module)."""
    seqs = np.array(list(itertools.product(range(SPACE.n_actions), repeat=horizon)), np.int32)
    out = _rollout(G, jnp.asarray(START, jnp.int32), jnp.asarray(seqs), jnp.float32(SAFETY))
    return (seqs,) + tuple(np.asarray(x) for x in out)


def test_top_candidates_break_ties_towards_the_lower_index():
    v = jnp.array([1.0, 3.0, 3.0, -jnp.inf, jnp.nan, 3.0, 0.0, -0.0, -jnp.inf])
    np.testing.assert_array_equal(P.top_candidates(v, 9), [1, 2, 5, 0, 6, 7, 3, 4, 8])
    np.testing.assert_array_equal(P.top_candidates(jnp.full(6, -jnp.inf), 3), [0, 1, 2])


# the search's pieces, each compiled whole: an op-by-op run of them costs a compile per primitive and shape,
# most of these tests' time (the search runs them inside one jit anyway)
expand, select, direct_gains, cache_lookup, cache_insert, cached_gains, init_beams = (
    jax.jit(f) for f in (P.expand, P.select, P.direct_gains, P.cache_lookup, P.cache_insert, P.cached_gains,
                         P.init_beams))


def small_problem(n_beams=2, max_beams=3):
    return P.problem(G, CAM, SPACE, n_beams, 2, D_TH, TOL, SAFETY, max_beams=max_beams, max_horizon=2,
                     render_options=P._options(RENDER))


def test_cache_lookup_finds_hits_and_numbers_new_poses_by_first_appearance():
    """Slots 0-1 hold poses a, b (slot 2 holds a stale copy of c beyond ``size``): candidates
    [c, a, c, d, b, d(invalid), e] hit a and b, and c, d, e get slots 2, 3, 4 in order of first
    appearance, each rendered once (the first valid candidate with that pose)."""
    a, b, c, d, e = ([i, 0, 0] for i in range(5))
    cache = P.ViewCache(keys=jnp.array([a, b, c, [0, 0, 0]], jnp.int32), contrib=jnp.zeros((4, 1)),
                        depth=jnp.zeros((4, 1, 1)), size=jnp.int32(2))
    keys = jnp.array([c, a, c, d, b, d, e], jnp.int32)
    valid = jnp.array([True, True, True, True, True, False, True])
    entry, first, n_new = cache_lookup(cache, keys, valid)
    np.testing.assert_array_equal(entry, [2, 0, 2, 3, 1, 3, 4])
    np.testing.assert_array_equal(first, [True, False, False, True, False, False, True])
    assert int(n_new) == 3
    # an invalid candidate whose pose is new on its own is never rendered
    entry, first, n_new = cache_lookup(cache, jnp.array([e, a], jnp.int32), jnp.array([False, True]))
    assert not bool(first[0]) and int(n_new) == 0 and int(entry[1]) == 0


def test_select_keeps_the_best_with_ties_dead_slots_and_parent_novelty():
    """Three slots, run-time N_b = 2: the two best candidates by parent value + gain are kept (a tie goes to
    the lower flat index), the third slot is dead (-inf, gain 0), and each kept beam carries its parent's
    novelty marked with the depth of its own candidate (`mark_observed` from the new pose)."""
    p = small_problem(n_beams=2)
    n_act, n = SPACE.n_actions, G.novelty.shape[0]
    beams = init_beams(p, SPACE.state(START), G.novelty)
    beams = beams.replace(value=jnp.array([1.0, 0.5, -jnp.inf]),
                          novelty=jnp.stack([jnp.full(n, 0.1), jnp.full(n, 0.2), jnp.full(n, 0.3)]))
    nxt, valid = expand(p, beams, 1)
    assert not bool(valid[2 * n_act:].any())  # the dead beam expands to nothing
    gains = jnp.zeros(3 * n_act).at[n_act + 4].set(1.0).at[3].set(0.5).at[7].set(0.5)  # 1.5 (b1), 1.5, 1.5
    valid = valid.at[jnp.array([3, 7, n_act + 4])].set(True)
    depth = jnp.zeros((3 * n_act, 12, 16)).at[7].set(50.0)  # only candidate 7's view sees anything
    new, (parent, action, gain, pose, _) = select(p, beams, nxt, valid, gains, depth)
    np.testing.assert_array_equal(parent[:2], [0, 0])  # indices 3 and 7 beat n_act + 4 on the tie
    np.testing.assert_array_equal(action[:2], [3, 7])
    np.testing.assert_allclose(new.value, [1.5, 1.5, -np.inf])
    np.testing.assert_allclose(gain, [0.5, 0.5, 0.0])
    np.testing.assert_allclose(new.novelty[0], 0.1)  # candidate 3's view has no depth: nothing marked
    want = mark_observed(G.replace(novelty=jnp.full(n, 0.1)), CAM, SPACE.c2w(P._tree_take(pose, 1)), depth[7], TOL)
    np.testing.assert_array_equal(new.novelty[1], want)
    assert 0 < int(jnp.sum(want == 0)) < n  # and that depth does mark some


def test_expand_applies_first_ok_at_the_first_step_only():
    p = small_problem(n_beams=1)
    p = p.replace(first_ok=jnp.ones(SPACE.n_actions, bool).at[0].set(False).at[8].set(False))
    beams = init_beams(p, SPACE.state(START), G.novelty)
    _, v0 = expand(p, beams, 0)
    _, v1 = expand(p, beams, 1)
    _, ok = legal_moves(SPACE, SPACE.state(START), G, SAFETY)
    np.testing.assert_array_equal(v1[:SPACE.n_actions], ok)
    np.testing.assert_array_equal(v0[:SPACE.n_actions], np.asarray(ok) & np.asarray(p.first_ok))
    assert bool(ok[8]) and not bool(v0[8])


def test_cached_gains_equal_direct_renders_and_each_pose_renders_once():
    """cache_insert + cached_gains give every valid candidate the gain `direct_gains` renders for it (the
    gain is linear in novelty), with two beams of different novelty proposing the same poses."""
    p = small_problem(n_beams=2, max_beams=2)
    n = G.novelty.shape[0]
    beams = init_beams(p, SPACE.state(START), G.novelty)
    nov1 = np.ones(n, np.float32)
    nov1[::3] = 0.0
    beams = beams.replace(value=jnp.array([0.0, 0.0]), novelty=jnp.stack([G.novelty, jnp.asarray(nov1)]))
    nxt, valid = expand(p, beams, 1)
    direct, depth, n_direct = direct_gains(p, beams, nxt, valid)
    keys = P.pose_keys(nxt, p.n_cand)
    cache = P.init_cache(p, SPACE.state(START))
    entry, first, n_new = cache_lookup(cache, keys, valid)
    cache = cache_insert(p, cache, nxt, keys, first, n_new)
    assert int(n_new) == int(n_direct) // 2 and int(cache.size) == int(n_new)  # both beams share the poses
    np.testing.assert_allclose(cached_gains(cache, entry, beams.novelty, valid), direct, rtol=1e-4, atol=1e-3)
    safe = np.minimum(np.asarray(entry), cache.keys.shape[0] - 1)
    np.testing.assert_array_equal(np.asarray(cache.depth)[safe][np.asarray(valid)], np.asarray(depth)[np.asarray(valid)])
    assert float(jnp.max(direct)) > 0


def test_pose_keys_are_exact_and_map_compacted_visits_only_flagged_rows():
    poses = DronePose(index=jnp.array([[1, 0, 0, 2, 2], [1, 0, 0, 2, 3], [1, 0, 0, 2, 2]]))
    k = P.pose_keys(poses, 3)
    assert (k[0] == k[2]).all() and not (k[0] == k[1]).all()
    todo = jnp.array([False, True, False, True, True])
    write = lambda acc, k, base, out: acc.at[k].set(out, mode="drop")  # noqa: E731
    for per_batch in (1, 2, 4):
        got = P.map_compacted(lambda x: 10.0 * x, (jnp.arange(5.0),), todo, jnp.sum(todo), jnp.zeros(5), write,
                              per_batch)
        np.testing.assert_array_equal(got, [0.0, 10.0, 0.0, 30.0, 40.0])


def test_backtrack_follows_the_pointers_to_the_start():
    """Two steps, two slots: final slot 0 came from slot 1 at step 0, final slot 1 from slot 0."""
    parent = jnp.array([[0, 0], [1, 0]])
    action = jnp.array([[3, 5], [7, 9]])
    gain = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    pose = jnp.array([[10, 11], [20, 21]])
    actions, gains, poses, _ = P.backtrack((parent, action, gain, pose, jnp.zeros((2, 2, 4, 4))), jnp.arange(2))
    np.testing.assert_array_equal(actions, [[5, 7], [3, 9]])
    np.testing.assert_array_equal(gains, [[2.0, 3.0], [1.0, 4.0]])
    np.testing.assert_array_equal(poses, [[11, 20], [10, 21]])


def check_consistent(plan, space=SPACE):
    """Invariants of any plan: best beam first, gains add up to the value, c2w matches the states."""
    n = int(plan.n_steps)
    assert bool(plan.valid) == (n > 0)
    np.testing.assert_allclose(plan.value, np.sum(plan.gains[:n]), rtol=1e-5)
    np.testing.assert_array_equal(plan.actions, plan.beam_actions[0])
    np.testing.assert_array_equal(plan.value, plan.beam_values[0])
    bv = np.asarray(plan.beam_values)
    assert np.all(bv[:-1] >= bv[1:])
    np.testing.assert_allclose(plan.c2w, jax.vmap(space.c2w)(plan.states), atol=1e-6)
    assert np.all(np.asarray(plan.actions)[n:] == NO_ACTION)
    assert np.all(np.asarray(plan.gains)[n:] == 0.0)
    assert np.all(np.isfinite(plan.c2w)) and np.all(np.isfinite(plan.gains))


def test_one_beam_one_step_is_greedy_next_best_view():
    seqs, _, gains, valid, _ = brute_force(3)
    first = seqs[:, 1:].sum(1) == 0  # rows (a, 0, 0): the first move's gain and validity for every a
    gain1, valid1 = gains[first, 0], valid[first, 0]
    assert seqs[first, 0].tolist() == list(range(10))
    assert (~valid1).any() and valid1.sum() >= 3  # some moves blocked or out of the grid, several valid
    plan = search(n_beams=1, horizon=1)
    value1 = np.where(valid1, gain1, -np.inf)
    best = int(np.argmax(value1))  # first maximum: ties go to the lower action index
    assert int(plan.actions[0]) == best
    np.testing.assert_allclose(plan.value, value1[best], rtol=1e-5)
    np.testing.assert_allclose(plan.gains[0], gain1[best], rtol=1e-5)
    np.testing.assert_array_equal(plan.states.index[0], SPACE.step(SPACE.state(START), best)[0].index)
    check_consistent(plan)
    # validity matters here: some in-grid move is blocked by imagined occupancy, and an invalid move
    # (whose successor would be the unchanged pose) has a higher gain than the greedy pick
    in_grid = np.asarray(SPACE.successors(SPACE.state(START))[1])
    assert (in_grid & ~valid1).any()
    assert (gain1[~valid1] > gain1[best]).any()


@pytest.mark.parametrize("view_cache", [True, False])
def test_wide_beam_equals_exhaustive_search(view_cache):
    horizon = 3
    seqs, value, gains, valid, poses = brute_force(horizon)  # all 10^3 sequences
    best = value.max()
    assert np.isfinite(best) and np.isinf(value).any()
    plan = search(n_beams=100, horizon=horizon, view_cache=view_cache)  # 100 = A^(horizon - 1)
    np.testing.assert_allclose(plan.value, best, rtol=1e-5)
    # the plan's own actions achieve that value, step by step
    row = int(np.flatnonzero((seqs == np.asarray(plan.actions)).all(1))[0])
    np.testing.assert_allclose(value[row], best, rtol=1e-5)
    np.testing.assert_allclose(plan.gains, gains[row], rtol=1e-5, atol=1e-5)
    assert int(plan.n_steps) == horizon
    check_consistent(plan)
    # every live final beam is a real sequence whose brute-force value it reports; the 100 beams are the
    # 100 best of the 1000 sequences
    bv = np.asarray(plan.beam_values)
    live = np.isfinite(bv)
    for b in np.flatnonzero(live)[::9]:
        r = int(np.flatnonzero((seqs == np.asarray(plan.beam_actions[b])).all(1))[0])
        np.testing.assert_allclose(bv[b], value[r], rtol=1e-5)
    np.testing.assert_allclose(bv[live], np.sort(value)[::-1][:live.sum()], rtol=1e-5)
    # a narrow beam never beats exhaustive search (masked in the same executable: same plan as a
    # separate compile, see the masking test)
    narrow = search(n_beams=1, horizon=horizon, max_beams=100, max_horizon=horizon, view_cache=view_cache)
    assert float(narrow.value) <= best * (1 + 1e-5)
    check_consistent(narrow)
    # renders: every valid (beam, move) once without the cache, each distinct valid pose once with it
    # (all valid prefixes are beams here)
    prefix_ok = [valid[:, :t + 1].all(1) for t in range(horizon)]
    n_candidates = sum(int(prefix_ok[t].sum()) // 10 ** (horizon - 1 - t) for t in range(horizon))
    n_distinct = len({tuple(p) for t in range(horizon) for p in poses[prefix_ok[t], t]})
    assert int(plan.n_views) == (n_distinct if view_cache else n_candidates)
    assert n_distinct < n_candidates / 2


def test_masked_settings_match_separate_compiles():
    masked = lambda nb, nh: search(n_beams=nb, horizon=nh, max_beams=5, max_horizon=4)
    for nb, nh in ((3, 2), (1, 1)):
        ref, got = search(n_beams=nb, horizon=nh), masked(nb, nh)
        check_consistent(got)
        np.testing.assert_array_equal(got.actions[:nh], ref.actions)
        np.testing.assert_array_equal(got.gains[:nh], ref.gains)
        np.testing.assert_array_equal(got.value, ref.value)
        np.testing.assert_array_equal(got.states.index[:nh], ref.states.index)
        np.testing.assert_array_equal(got.beam_values[:nb], ref.beam_values)
        np.testing.assert_array_equal(got.beam_actions[:nb, :nh], ref.beam_actions)
        assert np.all(np.isneginf(got.beam_values[nb:]))
        # padding steps: no move, the last pose repeats
        assert np.all(np.asarray(got.actions[nh:]) == NO_ACTION)
        np.testing.assert_array_equal(got.c2w[nh:], np.broadcast_to(got.c2w[nh - 1], got.c2w[nh:].shape))

    # one vmapped program over a grid of (N_b, N_d)
    config = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, safety_radius=SAFETY,
                           max_beams=5, max_horizon=4, render_options=tuple(RENDER.items()))
    grid = [(3, 2), (1, 1), (5, 4)]
    state = PlanState.create(config, G, SPACE.state(START))
    batched = state.replace(n_beams=jnp.array([nb for nb, _ in grid], jnp.int32),
                            horizon=jnp.array([nh for _, nh in grid], jnp.int32))
    axes = PlanState(gaussians=None, pose=None, n_beams=0, horizon=0)
    plans = jax.jit(jax.vmap(make_plan_step(config), in_axes=(axes,)))(batched)
    for i, (nb, nh) in enumerate(grid):
        ref = search(n_beams=nb, horizon=nh)
        np.testing.assert_array_equal(plans.actions[i, :nh], ref.actions)
        np.testing.assert_allclose(plans.gains[i, :nh], ref.gains, rtol=1e-5)
        np.testing.assert_allclose(plans.value[i], ref.value, rtol=1e-5)
        assert np.all(np.asarray(plans.actions[i, nh:]) == NO_ACTION)


def test_plan_step_is_deterministic_and_compiles_once():
    config = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, safety_radius=SAFETY,
                           max_beams=5, max_horizon=4, render_options=tuple(RENDER.items()))
    step = jax.jit(chex.assert_max_traces(make_plan_step(config), n=1))  # a second trace raises
    s1 = PlanState.create(config, G, SPACE.state(START), n_beams=3, horizon=2)
    a = step(s1)
    b = step(s1)
    chex.assert_trees_all_equal(a, b)
    # another pose, novelty, N_b and N_d: the same executable
    nov = np.ones(G.novelty.shape[0], np.float32)
    nov[::2] = 0.0
    s2 = PlanState.create(config, G.replace(novelty=jnp.asarray(nov)), SPACE.state((2, 3, 1, 1, 7)),
                          n_beams=5, horizon=4)
    c = step(s2)
    assert step._cache_size() == 1
    check_consistent(a)
    check_consistent(c)
    # and it is the beam search: same plan as the public function with those settings
    ref = search(n_beams=3, horizon=2, max_beams=5, max_horizon=4)
    chex.assert_trees_all_equal(a, ref)
    # repeated public calls with new values but the same static settings do not recompile
    before = _search_jit._cache_size()
    search(g=G.replace(novelty=jnp.asarray(nov)), start=(0, 1, 1, 3, 5), n_beams=3, horizon=2, max_beams=5,
           max_horizon=4, safety=0.25)
    assert _search_jit._cache_size() == before


def test_a_reused_view_cache_gives_the_same_plan_bit_for_bit():
    """A plan step given a cache to reuse (donated): only the slots its own search wrote reach the plan, so
    a cache whose every slot holds a pose of this search with NaN contributions and depths, and a cache left
    by another search, give the plan of a fresh cache exactly."""
    config = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, safety_radius=SAFETY,
                           max_beams=5, max_horizon=4, render_options=tuple(RENDER.items()))
    state = PlanState.create(config, G, SPACE.state(START), n_beams=3, horizon=4)
    ref = jax.jit(make_plan_step(config))(state)
    assert ref.cache is None and int(ref.n_views) > 4
    step = jax.jit(make_plan_step(config), donate_argnums=1)
    empty = P.ViewCache.create(config, G, SPACE.state(START))
    cap = 10 * (1 + 3 * 5)  # A (1 + (max_horizon - 1) max_beams)
    assert empty.contrib.shape == (cap, N) and empty.depth.shape == (cap, 12, 16) and int(empty.size) == 0
    # poisoned: the poses this search visits, in every slot, with NaN views, all slots "in use"
    visited = P.pose_keys(ref.beam_states, 5 * 4)
    poisoned = empty.replace(keys=jnp.tile(visited, (-(-cap // visited.shape[0]), 1))[:cap],
                             contrib=jnp.full_like(empty.contrib, jnp.nan), depth=jnp.full_like(empty.depth, jnp.nan),
                             size=jnp.int32(cap))
    got = step(state, poisoned)
    chex.assert_trees_all_equal(got.replace(cache=None), ref)
    assert int(got.cache.size) == int(ref.n_views)
    # the cache another search left (another pose and novelty), then back
    nov = np.ones(N, np.float32)
    nov[::3] = 0.0
    other = PlanState.create(config, G.replace(novelty=jnp.asarray(nov)), SPACE.state((2, 3, 1, 1, 7)), n_beams=5,
                             horizon=4)
    ref_other = jax.jit(make_plan_step(config))(other)
    got_other = step(other, got.cache)
    chex.assert_trees_all_equal(got_other.replace(cache=None), ref_other)
    again = step(state, got_other.cache)
    chex.assert_trees_all_equal(again.replace(cache=None), ref)
    assert step._cache_size() == 1
    # a cache of another config is refused, as is one for a search without the view cache
    small = P.ViewCache.create(dataclasses.replace(config, max_beams=2), G, SPACE.state(START))
    with pytest.raises(ValueError, match="do not fit"):
        make_plan_step(config)(state, small)
    with pytest.raises(ValueError, match="view_cache=True"):
        make_plan_step(dataclasses.replace(config, view_cache=False))(state, empty)


def wall_scene():
    """An opaque wall in the plane x = 0 (between the cells at x = -2 and x = +2), already observed
    (novelty 0), and novel Gaussians only beyond it, so the far side is worth crossing to. N Gaussians in
    all, like G, so the searches below reuse the masking test's executable."""
    # rows 0.5 apart in z and 0.8 apart in y: every crossing of x = 0 passes within 0.47 of a centre
    yz = np.stack(np.meshgrid(np.arange(-8, 8.01, 0.8), np.arange(0, 4.01, 0.5), indexing="ij"), -1).reshape(-1, 2)
    wall = np.concatenate([np.zeros((len(yz), 1)), yz], 1)
    n_far = N - len(wall)
    rng = np.random.default_rng(1)
    far = rng.uniform([3.0, -8.0, 0.0], [8.0, 8.0, 4.0], (n_far, 3))
    means = np.concatenate([wall, far])
    n_wall = len(wall)
    return Gaussians(means=jnp.asarray(means, jnp.float32),
                     radii=jnp.asarray(np.r_[np.full(n_wall, 0.5), np.full(n_far, 0.3)], jnp.float32),
                     opacity=jnp.asarray(np.r_[np.full(n_wall, 0.9), np.full(n_far, 0.3)], jnp.float32),
                     novelty=jnp.asarray(np.r_[np.zeros(n_wall), np.ones(n_far)], jnp.float32))


def test_wall_blocks_the_plan_and_the_plan_stays_in_the_box():
    g = wall_scene()
    start = (1, 1, 0, 2, 0)  # x = -2, looking along +x at the wall
    free = search(g=g, start=start, n_beams=3, horizon=3, safety=0.0, max_beams=5, max_horizon=4)
    assert int(free.states.index[:3, 0].max()) >= 2  # without the collision test it crosses
    plan = search(g=g, start=start, n_beams=3, horizon=3, safety=SAFETY, max_beams=5, max_horizon=4)
    check_consistent(plan)
    assert int(plan.n_steps) == 3
    assert int(plan.beam_states.index[:3, :3, 0].max()) <= 1  # no beam ever crosses x = 0
    pos = np.asarray(SPACE.position(plan.beam_states))
    assert np.all(pos >= np.asarray(SPACE.box_min)) and np.all(pos <= np.asarray(SPACE.box_max))

    # wheeled robot at the box edge facing out: the plan stays inside the camera box
    w = wheeled([-8.0, -8.0, 0.0], [-7.9, 8.0, 4.0], height=1.0)
    wp = search(g=g, start=w.state((-7.95, 0.0), azimuth_deg=0.0), space=w, n_beams=3, horizon=6)
    check_consistent(wp, w)
    xy = np.asarray(wp.beam_states.xy)[np.isfinite(wp.beam_values)]
    assert np.all(xy[..., 0] >= -8.0) and np.all(xy[..., 0] <= -7.9)
    assert np.all(np.asarray(wp.c2w)[:, 2, 3] == np.float32(1.0))


@struct.dataclass
class Corridor(ActionSpace):
    """Test space: cells 0..length-1 on the x axis, one action (+1 cell); a dead end at the last cell."""

    length: int = struct.field(pytree_node=False, default=2)
    n_actions = 1
    action_names = ("+x",)

    def state(self, i):
        return jnp.asarray(i, jnp.int32)

    def step(self, state, action):
        ok = state + 1 < self.length
        return jnp.where(ok, state + 1, state), ok

    def contains(self, state):
        return (state >= 0) & (state < self.length)

    def position(self, state):
        x = state.astype(jnp.float32) * 2.0 - 8.0
        return jnp.stack([x, jnp.full_like(x, -6.0), jnp.full_like(x, 1.0)], -1)

    def c2w(self, state):
        z = jnp.zeros_like(state)
        return SPACE.c2w(DronePose(index=jnp.stack([state, z, z, z + 2, z + 2], -1)))


def test_dead_ends_give_the_best_valid_prefix_and_no_move_is_reported():
    sp = Corridor(length=3)
    plan = search(start=sp.state(0), space=sp, n_beams=2, horizon=4)
    assert int(plan.n_steps) == 2 and bool(plan.valid)
    np.testing.assert_array_equal(plan.actions, [0, 0, NO_ACTION, NO_ACTION])
    np.testing.assert_array_equal(plan.states, [1, 2, 2, 2])
    assert float(plan.gains[0]) > 0 and np.isfinite(plan.value)
    check_consistent(plan, sp)
    stuck = search(start=sp.state(2), space=sp, n_beams=2, horizon=4)
    assert int(stuck.n_steps) == 0 and not bool(stuck.valid) and np.isneginf(stuck.value)
    np.testing.assert_array_equal(stuck.actions, NO_ACTION)
    np.testing.assert_array_equal(stuck.states, 2)
    assert np.all(np.isfinite(stuck.c2w)) and np.all(np.asarray(stuck.gains) == 0.0)


def test_user_errors_raise_value_error():
    st = SPACE.state(START)
    for kw, match in (({"n_beams": 0}, "n_beams"), ({"horizon": 0}, "horizon"),
                      ({"n_beams": 6, "max_beams": 5}, "n_beams"), ({"render_batch": 0}, "render_batch")):
        with pytest.raises(ValueError, match=match):
            beam_search(G, CAM, st, SPACE, **{"n_beams": 2, "horizon": 2, **kw}, d_th=D_TH, tolerance=TOL)
    with pytest.raises(ValueError, match="d_th"):
        beam_search(G, CAM, st, SPACE, 2, 2, d_th=0.0, tolerance=TOL)
    with pytest.raises(ValueError, match="safety_radius"):
        beam_search(G, CAM, st, SPACE, 2, 2, d_th=D_TH, tolerance=TOL, safety_radius=-1.0)
    with pytest.raises(ValueError, match="outside"):
        beam_search(G, CAM, DronePose(index=jnp.array([9, 0, 0, 2, 0])), SPACE, 2, 2, d_th=D_TH, tolerance=TOL)
    with pytest.raises(ValueError, match="outside the grid"):
        SPACE.state((0, 0, 9, 2, 0))
    with pytest.raises(ValueError, match="means"):
        beam_search(G.replace(novelty=G.novelty[:5]), CAM, st, SPACE, 2, 2, d_th=D_TH, tolerance=TOL)
    config = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, max_beams=2, max_horizon=2)
    with pytest.raises(ValueError, match="horizon"):
        PlanState.create(config, G, st, horizon=3)


def test_refused_moves_are_invalid_at_every_step_in_both_directions():
    """With the moves the simulator refused, the search equals exhaustive search over the sequences that
    avoid them (n_beams = A = 10, horizon 2), a refused segment counting in either direction."""
    seqs, values, gains, valid, poses = brute_force(2)
    best = int(np.argmax(values))
    p_start = np.asarray(SPACE.position(SPACE.state(START)))
    pos = np.asarray(SPACE.position(DronePose(index=jnp.asarray(poses))))  # [S, 2, 3]
    path = np.concatenate([np.broadcast_to(p_start, (len(seqs), 1, 3)), pos], 1)  # [S, 3, 3]
    moves = [k for k in range(2) if np.linalg.norm(path[best, k + 1] - path[best, k]) > 0]
    assert moves, "the best sequence should translate at least once"
    k = moves[-1]
    seg = np.stack([path[best, k + 1], path[best, k]])  # reversed on purpose
    refused = np.full((4, 2, 3), np.nan, np.float32)
    refused[1] = seg

    def uses(i):
        for j in range(2):
            a, b = path[i, j], path[i, j + 1]
            fwd = np.allclose(a, seg[0]) and np.allclose(b, seg[1])
            if fwd or (np.allclose(a, seg[1]) and np.allclose(b, seg[0])):
                return True
        return False

    allowed = np.array([not uses(i) for i in range(len(seqs))])
    want = np.where(allowed, values, -np.inf)
    i_want = int(np.argmax(want))
    config = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, safety_radius=SAFETY,
                           max_beams=10, max_horizon=2, render_options=tuple(RENDER.items()))
    plan = jax.jit(make_plan_step(config))(PlanState.create(config, G, SPACE.state(START), refused=refused))
    assert i_want != best
    np.testing.assert_array_equal(np.asarray(plan.actions), seqs[i_want])
    np.testing.assert_allclose(float(plan.value), want[i_want], rtol=1e-4)


def test_known_move_matches_either_direction_only():
    from magijax.actions import empty_moves, known_move

    mem = empty_moves(3)
    mem[0] = [[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]]
    p0 = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], np.float32)
    p1 = np.array([[2.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 2.0, 1.0], [2.001, 0.0, 1.0]], np.float32)
    got = np.asarray(known_move(jnp.asarray(p0), jnp.asarray(p1), jnp.asarray(mem)))
    np.testing.assert_array_equal(got, [True, True, False, True])  # 1e-3 m is within 1e-3 of the 2 m move
    assert not np.asarray(known_move(jnp.asarray(p0), jnp.asarray(p1), jnp.asarray(empty_moves(2)))).any()
