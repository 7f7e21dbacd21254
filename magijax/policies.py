"""Exploration policies. All share the action space, the imagined map, the sensor, the step budget and the
metrics of `explore`, so they compare fairly; only the choice of the next move differs.

- ``magician``: beam search over whole trajectories (N_b beams, N_d look-ahead), execute N_f moves, replan.
- ``greedy``: the same gain with N_b = N_d = N_f = 1: MACARONS / SCONE-style next-best-view.
- ``random``: a uniformly random valid move each step (valid = the planner's own validity test).
- ``frontier``: classic frontier-based exploration (Yamauchi 1997) on the carving map: frontier proxies are
  observed-free proxies with a never-observed neighbour; head for the nearest one, and turn to face it once
  moving brings it no closer.

Every policy first refreshes the imagined map (`imagine.refresh`), so all see the same map, and all test
their moves against the same obstacles (`actions.legal_moves`: imagined-occupied Gaussians, with
``look_first`` the proxies no view has seen, with ``surface_obstacles`` the map's surface buffer; with
``along_moves`` no move through a point the learned model calls occupied, `occupied_along`; with
``avoid_shadow`` none through space the agent's depth images saw only behind a surface, `explore.shadow_stop`). The
beam-search policies' planning step (`make_plan_step`: refresh, then `planner` search) and `random_action` /
`frontier_action` are pure JAX and run inside the episode's compiled programs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .actions import NO_ACTION, known_move, legal_moves
from .gaussians import OCCUPIED
from .imagine import Belief, ImagineConfig, refresh, surface_obstacles, with_surface
from .occupancy.mapping import carving_evidence
from .planner import PlannerConfig, PlanState
from .planner import make_plan_step as make_search_step

POLICIES = ("magician", "greedy", "random", "frontier")
PLANNING_POLICIES = ("magician", "greedy")  # the beam-search policies (greedy: N_b = N_d = N_f = 1)
FRONTIER_NEIGHBOURS = 8      # proxies that count as neighbours of a proxy when looking for frontiers
FRONTIER_FACING_WEIGHT = 0.5  # metres of approach worth one unit of cosine towards the target, per cell


def check_policy(policy: str) -> str:
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
    return policy


def make_plan_step(config: PlannerConfig, imagine: ImagineConfig):
    """The planning step of the beam-search policies, one pure function for ``jax.jit``: ``plan_step(state:
    PlanState, belief: imagine.Belief, key, cache=None) -> (state, belief, Plan)``: the imagined map is
    refreshed (`imagine.refresh`: online training step, occupancy query, opacities), then the beam search runs
    on the new Gaussians (`planner.make_plan_step`), with every point of the map's surface buffer an obstacle
    under ``imagine.surface_obstacles`` and the first moves `occupied_along` stops not taken. Returned state
    and belief carry the new Gaussians, parameters, optimizer state and loss. ``cache``: a `planner.ViewCache`
    for the search to reuse (`planner.make_plan_step`; sized for the searched Gaussians, the map's surface
    Gaussians included), returned as ``Plan.cache``."""
    search = make_search_step(config)

    def plan_step(state: PlanState, belief: Belief, key, cache=None):
        g, belief = refresh(imagine, state.gaussians, belief, key)
        stop = occupied_along(imagine, config.space, state.pose, belief, state.flown)
        if stop is not None:
            state = state.replace(first_ok=~stop if state.first_ok is None else state.first_ok & ~stop)
        drawn = with_surface(imagine, g, belief.map)
        block = state.blocking
        if block is not None and block.shape[0] < drawn.opacity.shape[0]:  # the surface Gaussians: as they are
            block = jnp.concatenate([block, jnp.zeros(drawn.opacity.shape[0] - block.shape[0], bool)])
        obstacles = surface_obstacles(imagine, belief.map)
        if obstacles is None:
            obstacles = state.obstacles
        elif state.obstacles is not None:
            obstacles = jnp.concatenate([state.obstacles, obstacles])
        plan = search(state.replace(gaussians=drawn, blocking=block, obstacles=obstacles), cache)
        return state.replace(gaussians=g), belief, plan

    return plan_step


def occupied_along(imagine: ImagineConfig, space, pose, belief: Belief, flown=None) -> jax.Array | None:
    """``[A]`` bool: the moves of ``pose`` that pass through a point the learned occupancy model calls
    occupied (probability > 0.5), asked at ``imagine.along_moves`` points evenly along each translation (its end
    included, its start not) with the belief's parameters and map, without carving evidence
    (`OccupancyBackend.query_points`). Rotations and flown moves (``flown: [M, 2, 3]``, `actions.known_move`)
    are never stopped. None when ``along_moves`` is 0 or the backend is not the learned model.

    The proxies' collision test sees a wall only through a proxy within the safety radius of the move; the
    model answers at the points of the move itself, so it can see a wall between the proxies."""
    k = int(imagine.along_moves)
    if k == 0 or imagine.backend is None or imagine.backend.name != "learned":
        return None
    nxt, _ = space.successors(pose)
    p0, p1 = space.position(pose), space.position(nxt)  # [3], [A, 3]
    frac = jnp.arange(1, k + 1, dtype=jnp.float32) / k
    points = p0 + frac[:, None, None] * (p1 - p0)  # [K, A, 3]
    prob = imagine.backend.query_points(belief.params, belief.map, points.reshape(-1, 3))
    stop = (jnp.max(prob.reshape(k, -1), axis=0) > OCCUPIED) & jnp.any(p1 != p0, axis=-1)
    if flown is not None:
        stop = stop & ~known_move(p0, p1, jnp.asarray(flown, jnp.float32))
    return stop


def random_action(space, pose, g, safety_radius, key, allowed=None, refused=None, flown=None,
                  blocking=None, obstacles=None) -> jax.Array:
    """A uniformly drawn valid action (int32), or ``NO_ACTION`` when no move is valid.
    ``allowed: [A]`` bool further restricts the moves (e.g. not those refused at this pose); ``refused:
    [M, 2, 3]`` moves the simulator refused before, ``flown: [M, 2, 3]`` moves the agent has flown,
    ``blocking: [N]`` Gaussians that are obstacles whatever their opacity, ``obstacles: [K, 3]`` further
    obstacle points, NaN rows empty (the map's surface buffer, `imagine.surface_obstacles`; `legal_moves`)."""
    _, ok = legal_moves(space, pose, g, safety_radius, refused, flown, blocking, obstacles)
    ok = ok if allowed is None else ok & allowed
    score = jnp.where(ok, jax.random.uniform(key, ok.shape), -1.0)
    return jnp.where(jnp.any(ok), jnp.argmax(score), NO_ACTION).astype(jnp.int32)


def proxy_neighbours(proxies: np.ndarray, k: int = FRONTIER_NEIGHBOURS) -> np.ndarray:
    """``[N, k]`` int32 indices of each proxy's k nearest other proxies (host, built once per episode)."""
    from scipy.spatial import cKDTree

    proxies = np.asarray(proxies, np.float64)
    k = min(k, len(proxies) - 1)
    if k < 1:
        return np.zeros((len(proxies), 1), np.int32)
    _, idx = cKDTree(proxies).query(proxies, k=k + 1)
    return idx[:, 1:].astype(np.int32)


def frontier_mask(n_free, n_surface, neighbours) -> jax.Array:
    """``[N]`` bool: observed free (carved, never seen as surface) with at least one unknown neighbour and
    no observed-surface neighbour. The last condition drops the pseudo-frontiers in front of every observed
    surface: the proxy layer on a surface is thin, so free proxies there touch unknown proxies hidden
    *behind* it (occluded, not unexplored), and without it the nearest frontier was almost always the
    surface the agent was already looking at."""
    free, surface, unknown = carving_evidence(n_free, n_surface)
    return free & jnp.any(unknown[neighbours], axis=-1) & ~jnp.any(surface[neighbours], axis=-1)


def frontier_action(space, pose, g, safety_radius, proxies, n_free, n_surface, neighbours, target, abandoned,
                    fallback_key, allowed=None, refused=None, flown=None,
                    blocking=None, obstacles=None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Next move towards a frontier proxy: (action int32 or ``NO_ACTION``, target index, abandoned ``[N]``).

    Each move maximises ``score(p') = -|p' - target| + w * cell * cos(view', target - p')`` over the valid
    moves: approach first, then turn to face the target. The agent keeps its target (``target``, -1 = none)
    while it is a frontier and some move still scores better than the current pose; a target it can no longer
    improve on is abandoned (``abandoned``, never chosen again) and the nearest other frontier proxy at least
    one cell away becomes the target. With no frontier left, a random valid move. ``allowed``, ``refused``,
    ``flown``, ``blocking`` and ``obstacles`` as in `random_action`.
    """
    nxt, ok = legal_moves(space, pose, g, safety_radius, refused, flown, blocking, obstacles)
    ok = ok if allowed is None else ok & allowed
    here = space.position(pose)
    cell = jnp.min(getattr(space, "cell_size", jnp.ones(3)))
    pos = jnp.concatenate([here[None], space.position(nxt)])  # [1 + A, 3]: stay, then the moves
    fwd = jnp.concatenate([space.c2w(pose)[None, :3, 2], jax.vmap(space.c2w)(nxt)[:, :3, 2]])
    front = frontier_mask(n_free, n_surface, neighbours) & ~abandoned
    dist = jnp.linalg.norm(proxies - here, axis=-1)

    def scores(t):
        to_t = proxies[jnp.maximum(t, 0)] - pos
        d = jnp.linalg.norm(to_t, axis=-1)
        return -d + FRONTIER_FACING_WEIGHT * cell * jnp.sum(fwd * to_t, axis=-1) / jnp.maximum(d, 1e-6)

    def nearest(mask):
        far = mask & (dist >= cell)
        mask = jnp.where(jnp.any(far), far, mask)
        return jnp.where(jnp.any(mask), jnp.argmin(jnp.where(mask, dist, jnp.inf)), -1).astype(jnp.int32)

    t_old = jnp.where((target >= 0) & front[jnp.maximum(target, 0)], target, -1)
    s_old = scores(t_old)
    stuck = (t_old >= 0) & ~jnp.any(ok & (s_old[1:] > s_old[0] + 1e-6))
    abandoned = abandoned.at[jnp.maximum(t_old, 0)].set(abandoned[jnp.maximum(t_old, 0)] | stuck)
    t_new = jnp.where((t_old >= 0) & ~stuck, t_old, nearest(front & ~abandoned))
    s = jnp.where(ok, scores(t_new)[1:], -jnp.inf)
    act = jnp.where(jnp.any(ok), jnp.argmax(s), NO_ACTION).astype(jnp.int32)
    rand = random_action(space, pose, g, safety_radius, fallback_key, allowed, refused, flown, blocking, obstacles)
    return jnp.where(t_new >= 0, act, rand), t_new, abandoned
