import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from conftest import free_depth64, moves_clear_of, write_mesh
from magijax.actions import drone_grid
from magijax.cli import main
from magijax.config import resolve
from magijax.explore import (RUN_TIME_FIELDS, compiled_programs, explore, explore_batch, rule_on, safety_radius,
                             shadow_stop)
from magijax.gaussians import Gaussians
from magijax.metrics import CoverageTracker, surface_samples
from magijax.policies import frontier_action, occupied_along, random_action
from magijax.report import METRICS_KEYS
from magijax.scene import load_scene
from magijax.sensor import DEFAULT_MAX_RANGE_FRACTION, capture_depth, segment_hits_mesh


# the random policy's draw compiled whole, as the episode step runs it (an op-by-op run costs a compile per
# primitive and shape, and the tests below draw hundreds of times)
draw = jax.jit(random_action)


@pytest.fixture(scope="module")
def wall_scene(tmp_path_factory):
    """A 2 m thick wall across x = 0; the agent starts at x = -2.5 looking away from it (-x)."""
    tmp = tmp_path_factory.mktemp("wall")
    wall = trimesh.creation.box(extents=[2.0, 20.0, 10.0])
    wall.apply_translation([0.0, 0.0, 5.0])
    ground = trimesh.creation.box(extents=[20.0, 20.0, 0.2])
    mesh = trimesh.util.concatenate([wall, ground])
    settings = {"kind": "outdoor", "scene_box": {"min": [-10, -10, -0.1], "max": [10, 10, 10]},
                "camera_box": {"min": [-10, -10, 1], "max": [10, 10, 9]}, "pose_grid": [4, 4, 2],
                "start_poses": [[1, 1, 0, 2, 5]], "ground_clearance": 1.0}
    return load_scene(write_mesh(tmp, mesh, "wall", settings=settings))


def test_greedy_forced_into_a_wall_is_refused_and_never_ends_inside(wall_scene):
    # carving occupancy knows nothing of the unseen wall and every gain is 0, so greedy takes action 0 (+x,
    # through the wall); the simulator refuses it, the agent stays and then picks another move
    ep = explore(wall_scene, "greedy", steps=6, seed=0, preset="tiny", occupancy="carving")
    assert ep.refused[0] and ep.actions[0] == 0 and ep.refusals >= 1
    np.testing.assert_array_equal(ep.c2w[1], ep.c2w[0])  # stayed
    assert ep.actions[1] != 0  # the refused move is not tried again from the same pose
    pos = ep.c2w[:, :3, 3].astype(np.float64)
    assert not np.any(segment_hits_mesh(wall_scene, pos[:-1], pos[1:]))  # no executed move crosses the mesh
    assert np.all(np.abs(pos[:, 0]) > 1.0)  # never inside the wall
    assert np.all(np.diff(ep.coverage) >= 0)


# (N_b, N_d) = (2, 3) with the oracle backend: the program of test_ablate's (2, 3) cell, which the
# persistent compilation cache serves to whichever of the two files runs it second
def test_episode_is_deterministic_for_a_seed():
    scene = load_scene("castle_60m")
    a = explore(scene, "magician", steps=4, seed=3, preset="tiny", occupancy="oracle", n_beams=2, horizon=3)
    b = explore(scene, "magician", steps=4, seed=3, preset="tiny", occupancy="oracle", n_beams=2, horizon=3)
    np.testing.assert_array_equal(a.c2w, b.c2w)
    np.testing.assert_array_equal(a.coverage, b.coverage)
    np.testing.assert_array_equal(a.gains, b.gains)
    assert a.start == 3 and np.all(a.gains[a.actions >= 0] > 0)
    # compile once: another seed, start and scene with the same config and shapes trace nothing new
    traces = {k: f._cache_size() for k, f in compiled_programs().items()}
    c = explore("vizdoom_my_way_home", "magician", steps=2, seed=4, start=1, preset="tiny", occupancy="oracle",
                n_beams=2, horizon=3)
    assert {k: f._cache_size() for k, f in compiled_programs().items()} == traces
    assert c.compile_s < a.compile_s and c.start == 1


def test_looking_before_moving_keeps_every_move_clear_of_space_never_seen():
    """``look_first`` (on in indoor scenes by default): every move the agent tries passes farther than the
    safety radius from every proxy no view had seen when it decided (float64 distances to the segment), unless
    it had flown that move before; with ``look_first_seen = "evidence"`` (the default) also from every proxy with
    no carving evidence; with ``frustum`` or ``never`` the same compiled program runs (run-time settings). With
    ``surface_obstacles`` (the default) every tried move also passes farther than the safety radius from every
    surface point of the map's buffer."""
    spec = dict(scene="vizdoom_my_way_home", policy="magician", seed=4, start=1, occupancy="oracle", n_beams=2,
                horizon=3)

    def clear_of(rule_spec, evidence):
        log = []

        def probe(t, setups, agents, tasks):
            a = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], agents))
            assert bool(jax.device_get(tasks.look_first)[0])  # the rule is on for the drone in this indoor scene
            m = a.belief.map
            blocks = (np.asarray(m.seen_at) == 0) | (evidence & (np.asarray(m.n_free) == 0)
                                                     & (np.asarray(m.n_surface) == 0))
            surface = np.asarray(m.points, np.float64)[np.asarray(m.valid)]  # the buffer's filled slots
            means = np.concatenate([np.asarray(a.gaussians.means, np.float64)[blocks], surface])
            log.append((bool(a.moving), np.asarray(a.move, np.float64), means, float(jax.device_get(tasks.safety)[0])))

        ep = explore_batch([rule_spec], 8, "tiny", probe=probe)[0]
        flown = []

        def flown_before(t, p0, p1):  # a move flown before is valid whatever lies beside it
            if any(np.allclose(m, (p0, p1)) or np.allclose(m, (p1, p0)) for m in flown):
                return True
            if not ep.refused[t]:
                flown.append((p0, p1))
            return False

        return ep, len(moves_clear_of(log[:-1], flown_before))

    ev, tried_ev = clear_of(spec, True)
    traces = {k: f._cache_size() for k, f in compiled_programs().items()}
    assert tried_ev > 0 and ev.config["look_first"] == "indoor" and ev.config["look_first_seen"] == "evidence"
    assert ev.config["surface_obstacles"]
    ep, tried = clear_of(dict(spec, look_first_seen="frustum"), False)
    assert tried > 0 and ep.config["look_first_seen"] == "frustum"
    never = explore_batch([dict(spec, look_first="never")], 8, "tiny")[0]
    assert never.config["look_first"] == "never"
    assert {k: f._cache_size() for k, f in compiled_programs().items()} == traces
    # where the rule applies: the drone indoors by default, never the wheeled robot unless "always"
    indoor, outdoor = load_scene("vizdoom_my_way_home"), load_scene("castle_60m")
    rule = [rule_on("look_first", resolve("tiny", look_first=lf, agent=ag), sc) for lf in ("indoor", "always", "never")
            for ag in ("drone", "wheeled") for sc in (indoor, outdoor)]
    assert rule == [True, False, False, False, True, True, True, True] + [False] * 4


def test_blocking_is_never_seen_or_without_carving_evidence_by_the_rule():
    """`explore.blocking` on four proxies (never seen; seen, no evidence; carved free; seen as surface): off
    blocks none, ``frustum`` the never-seen one, ``evidence`` also the one seen only behind a surface."""
    from types import SimpleNamespace

    from magijax.explore import blocking
    m = SimpleNamespace(seen_at=jnp.array([0, 3, 3, 3]), n_free=jnp.array([0, 0, 2, 0]),
                        n_surface=jnp.array([0, 0, 0, 1]))
    agent = SimpleNamespace(belief=SimpleNamespace(map=m))
    got = {(lf, ev): np.asarray(blocking(agent, SimpleNamespace(look_first=jnp.asarray(lf), look_evidence=jnp.asarray(ev))))
           for lf in (False, True) for ev in (False, True)}
    np.testing.assert_array_equal(got[False, False], [False] * 4)
    np.testing.assert_array_equal(got[False, True], [False] * 4)
    np.testing.assert_array_equal(got[True, False], [True, False, False, False])
    np.testing.assert_array_equal(got[True, True], [True, True, False, False])


def test_safety_radius_is_the_proxy_rule_or_the_body_margin_plus_the_label_shell():
    """`explore.safety_radius`: ``safety_radii`` median proxy radii; with ``safety_floor`` at least half the
    ground clearance plus 1.5 % of S (a 40 m scene with 1 m clearance: 0.5 + 0.6 = 1.1 m)."""
    from types import SimpleNamespace

    scene = SimpleNamespace(ground_clearance=1.0, scale=40.0)
    plain, floor = resolve(), resolve(safety_floor=True)
    assert safety_radius(plain, scene, 0.3) == pytest.approx(0.6)
    assert safety_radius(floor, scene, 0.3) == pytest.approx(1.1)
    assert safety_radius(floor, scene, 0.8) == pytest.approx(1.6)  # the proxy rule when it is the larger
    assert safety_radius(resolve(safety_radii=0.0, safety_floor=True), scene, 0.3) == 0.0  # 0: no test


def test_random_and_frontier_treat_blocking_proxies_as_obstacles():
    """`random_action` / `frontier_action` with ``blocking``: a transparent wall of blocking proxies across +x
    makes +x invalid for both, exactly like the same wall made opaque; so does the same wall given as
    obstacle points (``obstacles``, the surface buffer of ``surface_obstacles``), NaN rows left empty."""
    space = drone_grid([-8.0, -8.0, 0.0], [8.0, 8.0, 4.0], shape=(4, 4, 2))
    yz = np.stack(np.meshgrid(np.arange(-8, 8.01, 0.5), np.arange(0, 4.01, 0.5), indexing="ij"), -1).reshape(-1, 2)
    wall = np.concatenate([np.zeros((len(yz), 1)), yz], 1).astype(np.float32)
    pose = space.state((1, 1, 0, 2, 0))  # x = -2: +x crosses the wall
    clear = Gaussians.from_proxies(wall, np.full(len(wall), 0.15, np.float32), radii=np.full(len(wall), 0.3, np.float32))
    block = np.ones(len(wall), bool)
    only_x = np.zeros(10, bool)
    only_x[0] = True  # of the moves, only +x is allowed by `allowed`
    obs = np.concatenate([wall, np.full((7, 3), np.nan, np.float32)])  # the wall as obstacle points
    empty = np.full_like(obs, np.nan)  # the same shape, every row empty
    head = jax.jit(frontier_action)  # compiled whole, as the episode step runs it, like `draw`
    for k in range(5):
        key = jax.random.PRNGKey(k)
        assert int(draw(space, pose, clear, 0.5, key, allowed=only_x)) == 0
        assert int(draw(space, pose, clear, 0.5, key, allowed=only_x, blocking=block)) == -1
    key = jax.random.PRNGKey(0)
    assert int(draw(space, pose, clear, 0.5, key, allowed=only_x, obstacles=obs)) == -1
    assert int(draw(space, pose, clear, 0.5, key, allowed=only_x, obstacles=empty)) == 0
    n = len(wall)
    free = np.zeros(n, np.int32)
    args = (space, pose, clear, 0.5, jnp.asarray(wall), jnp.asarray(free), jnp.asarray(free),
            jnp.zeros((n, 1), jnp.int32), jnp.int32(-1), jnp.zeros(n, bool), jax.random.PRNGKey(0))
    a, _, _ = head(*args, allowed=only_x)
    b, _, _ = head(*args, allowed=only_x, blocking=block)
    c, _, _ = head(*args, allowed=only_x, obstacles=obs)
    assert int(a) == 0 and int(b) == -1 and int(c) == -1


def test_random_policy_takes_no_move_the_model_along_it_stops():
    """With ``along_moves`` the random policy never takes a move `occupied_along` stops, recomputed at every
    step from the map, weights and flown moves it decided with (the episode's learned model; ``look_first``
    off so that translations are open); some moves were stopped, and some translations taken."""
    log = []
    along = jax.jit(occupied_along, static_argnums=0)  # one compile, not an op-by-op run at every step

    def probe(t, setups, agents, tasks):
        a = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], agents))
        task = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], tasks))
        log.append(np.asarray(along(setups[0].statics.rules, task.space, a.pose, a.belief, a.flown)))

    ep = explore_batch([dict(scene="vizdoom_my_way_home", policy="random", seed=0, along_moves=4,
                             look_first="never")], 10, "tiny", probe=probe)[0]
    taken = [int(a) for a in ep.actions]
    assert all(a < 0 or not stop[a] for a, stop in zip(taken, log)), (taken, log)
    assert sum(stop.sum() for stop in log) > 0 and any(0 <= a < 6 for a in taken)


# the programs of two tests above (random with the model along its moves; greedy on carving, as into the
# wall), which this test's batches of two run again (the shadow rule is a run-time setting); greedy on carving
# from castle's start 0 with seed 5 takes a move the rule stops at step 6 (with seeds 0-3 at none of 12)
SHARED = {"random": dict(seed=0, along_moves=4), "greedy": dict(seed=5, occupancy="carving")}


def test_no_policy_takes_a_move_into_the_shadow_of_what_it_saw():
    """With ``avoid_shadow`` the agent keeps every real view's depth image (its free depth equals the true
    mesh's depth at the view's pose, cast again on the host, with no hit read as the range), and neither the
    random policy nor greedy (the planning step's first move) takes a move `shadow_stop` stops, recomputed
    at every step from the views and flown moves it decided with. The same episodes without the rule, in the
    same call, take moves the rule would have stopped."""
    scene = load_scene("castle_60m")
    log = {}
    stop_of = jax.jit(shadow_stop, static_argnums=0)  # one compile per policy, not an op-by-op run per lane and step

    def probe(t, setups, agents, tasks):
        for lane, setup in enumerate(setups):
            a = jax.device_get(jax.tree_util.tree_map(lambda x: x[lane], agents))
            task = jax.device_get(jax.tree_util.tree_map(lambda x: x[lane], tasks))
            assert int(a.views.count) == t + 1 and a.views.pool == 1 and float(task.body_margin) == np.float32(setup.margin)
            depth = capture_depth(scene, setup.statics.cam, np.asarray(a.views.c2w[t]))
            want = free_depth64(depth, DEFAULT_MAX_RANGE_FRACTION * scene.scale)
            np.testing.assert_allclose(np.asarray(a.views.reach[t]), want, rtol=1e-6)
            stop = stop_of(setup.statics, a, task.replace(avoid_shadow=np.bool_(True)))
            log.setdefault((setup.policy, setup.cfg.avoid_shadow), []).append(np.asarray(stop))

    specs = [dict(scene=scene, policy=p, avoid_shadow=v, look_first="never", **SHARED[p])
             for p in ("random", "greedy") for v in ("always", "never")]
    eps = explore_batch(specs, 12, "tiny", probe=probe)
    for spec, ep in zip(specs, eps):
        stops = log[(spec["policy"], spec["avoid_shadow"])]
        stopped = [t for t, (a, stop) in enumerate(zip(ep.actions, stops)) if a >= 0 and stop[a]]
        assert (stopped == []) == (spec["avoid_shadow"] == "always"), (spec, stopped)
        assert any(0 <= a < 6 for a in ep.actions)
    indoor = load_scene("vizdoom_my_way_home")
    assert rule_on("avoid_shadow", resolve("tiny", avoid_shadow="indoor"), indoor)
    assert not rule_on("avoid_shadow", resolve("tiny", avoid_shadow="indoor"), scene)
    assert rule_on("avoid_shadow", resolve("tiny", avoid_shadow="always"), scene)
    assert not rule_on("avoid_shadow", resolve("tiny", avoid_shadow="indoor", agent="wheeled"), indoor)
    assert not rule_on("avoid_shadow", resolve("tiny", avoid_shadow="never"), indoor)
    # vertical_seen: the same switch, and the same run-time path (shadow_stop reads Task.vertical_seen)
    assert rule_on("vertical_seen", resolve("tiny", vertical_seen="indoor"), indoor)
    assert not rule_on("vertical_seen", resolve("tiny"), indoor)  # off by default
    assert "vertical_seen" in RUN_TIME_FIELDS


def test_cli_episode_outputs_and_coverage_from_reconstruction(tmp_path):
    out = tmp_path / "ep"
    assert main(["explore", "--preset", "tiny", "--steps", "5", "--policy", "random", "--occupancy", "carving",
                 "--seed", "1", "--quiet", "--out", str(out), "--export", "nerfstudio", "--rules", "authors",
                 "--fog", "0.05"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRICS_KEYS) <= set(m)
    assert m["steps"] == 5 and len(m["coverage"]) == 6 and len(m["c2w"]) == 6 and m["policy"] == "random"
    from magijax.config import resolve

    assert m["preset"] == "tiny" and m["rules"] == "authors"
    # the full resolved config: the preset, then the rule set, then the flags
    assert m["config"] == resolve("tiny", "authors", occupancy="carving", fog=0.05).to_dict()
    assert m["config"]["fog"] == 0.05 and m["config"]["trust_carving"] is False
    cov = np.asarray(m["coverage"])
    assert np.all(np.diff(cov) >= 0) and m["final_coverage"] == cov[-1]
    scene = load_scene("castle_60m")
    cloud = np.asarray(trimesh.load(out / "reconstruction.ply").vertices)
    tracker = CoverageTracker(surface_samples(scene, m["config"]["n_samples"], seed=1), 0.0136 * scene.scale)
    assert tracker.update(cloud) == pytest.approx(m["final_coverage"], abs=0)
    for name in ("coverage.png", "trajectory.png"):
        assert (out / name).stat().st_size > 1000
    tf = json.loads((out / "nerfstudio" / "transforms.json").read_text())
    assert len(tf["frames"]) == 6 and tf["w"] == m["config"]["sensor_width"]
    # nerfstudio matrices are OpenGL: camera z points backwards, so -z is our viewing direction
    gl = np.asarray(tf["frames"][2]["transform_matrix"])
    np.testing.assert_allclose(-gl[:3, 2], np.asarray(m["c2w"][2])[:3, 2], atol=1e-6)
    depth = np.load(out / "nerfstudio" / tf["frames"][2]["depth_file_path"])
    assert depth.shape == (tf["h"], tf["w"]) and depth.max() > 1000  # millimetres


def _space_and_gaussians():
    space = drone_grid([0.0, 0.0, 0.0], [50.0, 10.0, 10.0], shape=(5, 1, 1))
    means = np.array([[45.0, 5.0, 5.0], [47.0, 5.0, 5.0], [15.0, 5.0, 5.0]], np.float32)
    g = Gaussians(means=jnp.asarray(means), radii=jnp.ones(3), opacity=jnp.zeros(3), novelty=jnp.ones(3))
    return space, g, means


def test_frontier_heads_for_the_frontier():
    space, g, means = _space_and_gaussians()
    pose = space.state((0, 0, 0, 2, 0))  # x = 5 m, level, looking along +x
    n_free = jnp.array([1, 0, 1])  # proxy 0 carved free, its neighbour 1 unknown: 0 is a frontier
    n_surface = jnp.zeros(3, jnp.int32)
    neighbours = jnp.array([[1], [0], [0]])
    act, target, abandoned = frontier_action(space, pose, g, 0.0, jnp.asarray(means), n_free, n_surface,
                                             neighbours, jnp.int32(-1), jnp.zeros(3, bool), jax.random.PRNGKey(0))
    assert int(target) == 0 and int(act) == 0  # "+x", towards x = 45
    # at the target's cell and facing it, nothing improves: the target is abandoned, no frontier is left
    pose = space.state((4, 0, 0, 2, 0))
    act, target, abandoned = frontier_action(space, pose, g, 0.0, jnp.asarray(means), n_free, n_surface,
                                             neighbours, jnp.int32(0), jnp.zeros(3, bool),
                                             jax.random.PRNGKey(0))
    assert bool(abandoned[0]) and int(target) == -1


def test_random_action_draws_only_allowed_valid_moves():
    space, g, _ = _space_and_gaussians()
    pose = space.state((0, 0, 0, 2, 0))  # at the -x end: "-x" is illegal, y and z have one cell only
    allowed = jnp.ones(10, bool).at[6].set(False)
    drawn = {int(draw(space, pose, g, 0.0, k, allowed)) for k in jax.random.split(jax.random.PRNGKey(0), 200)}
    assert drawn == {0, 7, 8, 9}  # +x, -elev, +azim, -azim


def test_frontier_mask_skips_free_proxies_touching_an_observed_surface():
    from magijax.policies import frontier_mask

    # 6 proxies on a line, neighbours = the adjacent ones: free free free surface unknown | free unknown
    n_free = jnp.array([1, 1, 1, 0, 0, 1, 0])
    n_surface = jnp.array([0, 0, 0, 2, 0, 0, 0])
    nb = jnp.array([[1, 1], [0, 2], [1, 3], [2, 4], [3, 3], [6, 6], [5, 5]])
    got = np.asarray(frontier_mask(n_free, n_surface, nb))
    # 2 touches the surface 3 (a surface, not the unexplored); 5 touches unknown 6 only: a frontier
    np.testing.assert_array_equal(got, [False, False, False, False, False, True, False])
