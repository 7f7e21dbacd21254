"""The closed perception-planning-action loop of the paper: one episode, or many in lockstep.

Each step t = 0 .. steps:
1. capture exact depth at the current pose (`sensor.capture_depth`): once at the sensor resolution for the
   coverage metric, once at the planning resolution for the map;
2. back-project and update coverage (`metrics.CoverageTracker`) and the reconstruction;
3. the imagined map takes the view (`imagine.observe`: the map's surface buffer, camera history and carving,
   and the novelty of the Gaussians observed from the visited pose); the agent keeps the view's depth image
   (`actions.ViewMemory`, for ``avoid_shadow``);
4. (t < steps) choose the next move with the policy: the beam-search policies run the planning step
   (`policies.make_plan_step`: imagined-map refresh -> Gaussian opacities -> beam search) when their N_f
   planned moves are used up and execute its first N_f moves; with ``avoid_shadow`` no first move goes through
   space the kept depth images saw only behind a surface, and with ``vertical_seen`` no vertical first move
   through space they did not see free (`shadow_stop`);
5. execute it. The simulator refuses a move whose segment meets the true mesh (`sensor.segment_hits_mesh`,
   with a margin of half the ground clearance): the agent stays, the step still counts, the refusal is
   counted, and a beam-search policy replans at once. Refused moves are invalid for every policy from then
   on, and moves the agent flew are valid from then on whatever the imagined map predicts beside them.

``coverage[t]`` is the coverage after the capture at step t, so an episode of ``steps`` moves has ``steps + 1``
values and its AUC (`metrics.auc`) is the trapezoid over them divided by ``steps``.

Batches (`explore_batch`; `explore` is a batch of one): episodes that can share a compiled step advance in
lockstep, one device call of `_step` per step for the whole batch: settle the last move, observe, decide (a
beam-search policy replans when its queue of planned moves is empty), propose the next move. Inside the
call each device runs the episode step over its episodes one after another (a `lax.scan` that hands the
search's view cache on, bit-identical to one episode alone on a CPU); the batch axis is sharded over the
local devices (`jax.shard_map`, a 'batch' mesh axis). The static arguments are only the sizes, the
decision kind, the rules and the batch's N_b / N_d maxima; scenes, thresholds, seeds and (N_b, N_d, N_f)
are run-time batch arrays, so one compile serves many batches. Host work is the sensor, the coverage metric
and the simulator's collision test, batched per scene (docs/batching.md).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import imagine
from .actions import NO_ACTION, ViewMemory, empty_moves, known_move, moves_in_shadow, scene_action_space
from .camera import Camera, angles_from_c2w
from .config import ExploreConfig, resolve, rules_name
from .gaussians import Gaussians, radii_from_knn, sample_proxies
from .metrics import CoverageTracker, auc as auc_of, completeness
from .occupancy.backends import default_checkpoint, load_backend
from .occupancy.model import read_checkpoint_info
from .occupancy.mapping import carving_evidence, init_map
from .planner import PlannerConfig, PlanState, ViewCache
from .policies import (PLANNING_POLICIES, check_policy, frontier_action, make_plan_step, occupied_along,
                       proxy_neighbours, random_action)
from .scene import Scene, clear_of_geometry, floor_below, load_scene
from .sensor import (DEFAULT_MAX_RANGE_FRACTION, backproject_each, capture_depth, capture_depths,
                     segment_hits_mesh)
from .truth import SHELL_FRACTION

REFUSED_MEMORY = 256  # refused moves remembered per episode (a ring)
FLOWN_MEMORY = 256  # distinct flown moves remembered per episode (a ring)
CAMERA_HISTORY = 1024  # camera slots of the map
BATCH_AXIS = "batch"  # the mesh axis episodes are sharded over
VIEW_AXIS = "views"   # the mesh axis whose devices share out one episode's renders (`view_lanes`)


@dataclasses.dataclass
class Episode:
    """What one episode did.

    Attributes:
      coverage: ``[steps + 1]`` coverage after each capture.  auc, final_coverage: floats.
      c2w: ``[steps + 1, 4, 4]`` executed poses.  actions: ``[steps]`` int (-1 = none valid).
      gains: ``[steps]`` imagined gain of each executed move as planned (0 for random / frontier).
      refused: ``[steps]`` bool, the simulator refused the move.  refusals: their count.
      step_s, plan_s: ``[steps + 1]`` wall seconds of each whole step and of its device call (observation
        and decision; in a batch, the batch's step and the batch's call).
      compile_s: the first device call's wall time (compiles included, or cache loads).
      wall_s: the episode's wall time from its first step (in a batch, the batch's), setup excluded.
      batch: episodes of its lockstep batch.  devices: JAX devices the batch was sharded over.
      config: the full resolved `ExploreConfig` (``preset`` and ``rules`` name where it came from).
      checkpoint: the learned backend's checkpoint (``path``, ``weights_sha256``); None for other backends.
      comp_pct, comp_cm: indoor scenes only (None outdoors): the MP3D-style completeness of the reconstruction
        against the coverage metric's true-surface samples (`metrics.completeness`, 5 cm).
      points: ``[M, 3]`` the reconstruction (every back-projected sensor point).
    """

    scene: str
    policy: str
    seed: int
    start: int
    steps: int
    coverage: np.ndarray
    auc: float
    final_coverage: float
    c2w: np.ndarray
    actions: np.ndarray
    gains: np.ndarray
    refused: np.ndarray
    refusals: int
    step_s: np.ndarray
    plan_s: np.ndarray
    wall_s: float
    compile_s: float
    config: dict
    preset: str = "cpu"
    rules: str = "default"
    checkpoint: dict | None = None
    batch: int = 1
    devices: int = 1
    comp_pct: float | None = None
    comp_cm: float | None = None
    points: np.ndarray = dataclasses.field(repr=False, default=None)

    def metrics(self) -> dict:
        """The metrics.json content."""
        return {"scene": self.scene, "policy": self.policy, "seed": self.seed, "start": self.start,
                "steps": self.steps, "final_coverage": self.final_coverage, "auc": self.auc,
                "coverage": self.coverage.tolist(), "c2w": self.c2w.tolist(), "actions": self.actions.tolist(),
                "gains": self.gains.tolist(), "refusals": self.refusals, "refused": self.refused.tolist(),
                "wall_s": self.wall_s, "compile_s": self.compile_s, "plan_s": self.plan_s.tolist(),
                "step_s": self.step_s.tolist(), "batch": self.batch, "devices": self.devices,
                "preset": self.preset, "rules": self.rules, "comp_pct": self.comp_pct, "comp_cm": self.comp_cm,
                "config": self.config, "checkpoint": self.checkpoint}


# ------------------------------------------------------------------------------------------ device side


@struct.dataclass
class Agent:
    """On-device state of one episode's agent: its Imagined Gaussians, the rest of its imagined map, its pose,
    the simulator's move memories, the planned moves still to execute, and its random key."""

    gaussians: Gaussians
    belief: imagine.Belief
    pose: Any
    key: jax.Array        # PRNG key, split once per decision
    target: jax.Array     # frontier policy: index of the proxy it heads for (-1 = none)
    abandoned: jax.Array  # frontier policy: [N] targets given up
    refused: jax.Array    # [REFUSED_MEMORY, 2, 3] moves the simulator refused (a ring; NaN rows empty)
    n_refused: jax.Array
    flown: jax.Array      # [FLOWN_MEMORY, 2, 3] distinct moves flown (a ring; NaN rows empty)
    n_flown: jax.Array
    queue: jax.Array      # [max_horizon] planned actions; queue[queue_pos:queue_len] still to execute
    queue_gain: jax.Array  # [max_horizon] their imagined gains
    queue_len: jax.Array
    queue_pos: jax.Array
    pending: Any          # the pose the last chosen move leads to (the simulator decides whether it is reached)
    moving: jax.Array     # bool: a move is pending (the last decision chose one)
    move: jax.Array       # [2, 3] its start and end positions
    views: ViewMemory     # its last depth images (planning resolution), for the avoid_shadow test


@struct.dataclass
class Task:
    """Run-time (traced) settings of an episode: one compiled program serves every scene and every
    (N_b, N_d, N_f) of the same sizes. Lengths in metres."""

    space: Any            # the scene's action space (its grid's cell counts are run-time too)
    d_th: jax.Array       # gain depth threshold, S / 2
    tolerance: jax.Array  # mark_observed / carving tolerance
    safety: jax.Array     # planner collision radius
    max_range: jax.Array  # sensor range for carving through pixels without depth
    neighbours: jax.Array  # [N, k] proxy neighbours (frontier; [N, 1] zeros otherwise)
    n_beams: jax.Array    # N_b (greedy 1)
    horizon: jax.Array    # N_d (greedy 1)
    n_f: jax.Array        # N_f: planned moves executed before the next plan (greedy 1)
    look_first: jax.Array  # bool: the proxies no view has seen are obstacles (config look_first)
    look_evidence: jax.Array  # bool: with look_first, so are those with no carving evidence (look_first_seen)
    avoid_shadow: jax.Array  # bool: no translation through space seen only behind a surface (config avoid_shadow)
    vertical_seen: jax.Array  # bool: no vertical translation through space not seen free (config vertical_seen)
    body_margin: jax.Array  # the simulator's body margin (half the ground clearance)
    active: jax.Array     # False for the padding episodes of a batch (they compute nothing)


# ExploreConfig fields that are run-time values of a batch (in `Task`) or host-only (the coverage samples):
# episodes that differ only in these can share a lockstep batch
RUN_TIME_FIELDS = ("n_beams", "horizon", "replan_every", "safety_radii", "safety_floor", "tolerance_radii",
                   "n_samples", "wheel_forward", "look_first", "look_first_seen", "avoid_shadow",
                   "vertical_seen")


def safety_radius(cfg: ExploreConfig, scene: Scene, unit: float) -> float:
    """The planner's collision radius, metres: ``safety_radii`` median proxy radii (``unit``), and with
    ``safety_floor`` at least the simulator's body margin (half the ground clearance, `sensor.segment_hits_mesh`'s
    margin) plus the shell of the occupancy labels (`truth.SHELL_FRACTION` x S): surface may lie anywhere within
    the shell of an imagined-occupied proxy. ``safety_radii = 0`` turns the collision test off either way."""
    r = float(cfg.safety_radii) * float(unit)
    if cfg.safety_floor and r > 0:
        r = max(r, 0.5 * float(scene.ground_clearance) + SHELL_FRACTION * float(scene.scale))
    return r


def decision_kind(policy: str) -> str:
    """The compiled decision a policy runs: "plan" (magician and greedy share it), "random" or "frontier"."""
    return "plan" if policy in PLANNING_POLICIES else policy


def batch_key(policy: str, config: dict) -> tuple:
    """Episodes (policy, resolved config as a dict) with equal keys can share a lockstep batch: the same
    decision kind and every setting but `RUN_TIME_FIELDS` (a cheap test before `_setup`; `explore_batch`
    groups set-up episodes by the shapes they actually have)."""
    return (decision_kind(policy),) + tuple(sorted((k, repr(v)) for k, v in config.items()
                                                   if k not in RUN_TIME_FIELDS))


@dataclasses.dataclass(frozen=True)
class _Statics:
    """What the compiled step is specialised on (hashable): the decision kind ("plan" for magician and
    greedy, "random", "frontier"), planning camera, imagined-map rules, static search sizes (the batch's
    N_b / N_d maxima), renderer mode, and the mesh axis the search shares its renders over (None: none)."""

    kind: str
    cam: Camera
    rules: imagine.ImagineConfig
    max_beams: int
    max_horizon: int
    mode: str | None
    view_axis: str | None = None


def _settle(agent: Agent, bumped) -> Agent:
    """The simulator's verdict on the pending move: reached (remembered as flown, when it translates and is
    new) or refused (``bumped``: the agent stays, the move is remembered as impossible both ways and the
    planned moves are dropped, so a beam-search policy replans at once)."""
    p0, p1 = agent.move[0], agent.move[1]
    reach = agent.moving & ~bumped
    refuse = agent.moving & bumped
    new_flight = reach & jnp.any(p0 != p1) & ~known_move(p0, p1, agent.flown)
    # the agent has been along a flown move, so it can always come back, whatever the imagined map comes to
    # predict there later (surfaces seen beside a narrow passage)
    flown = jnp.where(new_flight, agent.flown.at[agent.n_flown % FLOWN_MEMORY].set(agent.move), agent.flown)
    refused = jnp.where(refuse, agent.refused.at[agent.n_refused % REFUSED_MEMORY].set(agent.move), agent.refused)
    pose = jax.tree_util.tree_map(lambda a, b: jnp.where(reach, a, b), agent.pending, agent.pose)
    return agent.replace(pose=pose, flown=flown, n_flown=agent.n_flown + new_flight.astype(jnp.int32),
                         refused=refused, n_refused=agent.n_refused + refuse.astype(jnp.int32),
                         queue_pos=jnp.where(refuse, agent.queue_len, agent.queue_pos),
                         moving=jnp.zeros((), bool))


def observe_view(st: _Statics, agent: Agent, task: Task, c2w, depth) -> Agent:
    """The imagined map takes the real view ``depth [H, W]`` (planning resolution) at ``c2w [4, 4]``."""
    g, belief = imagine.observe(st.rules, agent.gaussians, agent.belief, st.cam, c2w, depth, task.tolerance,
                                task.max_range, st.mode)
    return agent.replace(gaussians=g, belief=belief, views=agent.views.remember(c2w, depth, task.max_range))


def blocking(agent: Agent, task: Task) -> jax.Array:
    """``[N]`` bool: the proxies that are obstacles whatever their opacity: with ``task.look_first`` those no
    view has seen (``map.seen_at == 0``), so the agent moves only through space it has looked at, and with
    ``task.look_evidence`` also those with no carving evidence (seen only behind a surface); none otherwise."""
    m = agent.belief.map
    _, _, unknown = carving_evidence(m.n_free, m.n_surface)
    return task.look_first & ((m.seen_at == 0) | (task.look_evidence & unknown))


def shadow_stop(st: _Statics, agent: Agent, task: Task) -> jax.Array:
    """``[A]`` bool: the moves of the current pose the ``avoid_shadow`` and ``vertical_seen`` rules stop
    (`actions.moves_in_shadow` on the agent's kept views: through space they saw only behind a surface; vertical
    moves they did not see free all along); none when both rules are off."""
    return moves_in_shadow(task.space, agent.pose, agent.views, st.cam, task.body_margin, agent.flown,
                           shadow=task.avoid_shadow, vertical=task.vertical_seen)


def _plan_config(st: _Statics, task: Task) -> PlannerConfig:
    return PlannerConfig(cam=st.cam, space=task.space, d_th=task.d_th, tolerance=task.tolerance,
                         safety_radius=task.safety, max_beams=st.max_beams, max_horizon=st.max_horizon, mode=st.mode,
                         view_axis=st.view_axis)


def plan(st: _Statics, agent: Agent, task: Task, key, cache: ViewCache | None = None):
    """The beam-search policies' planning step (`policies.make_plan_step`: refresh, then search) with the
    episode's run-time N_b / N_d: (agent with the refreshed map, `planner.Plan`). ``cache``: the view cache
    for the search to reuse (`empty_view_cache`), returned as ``Plan.cache``."""
    config = _plan_config(st, task)
    state = PlanState.create(config, agent.gaussians, agent.pose, n_beams=task.n_beams, horizon=task.horizon,
                             first_ok=~shadow_stop(st, agent, task), refused=agent.refused, flown=agent.flown,
                             blocking=blocking(agent, task))
    state, belief, p = make_plan_step(config, st.rules)(state, agent.belief, key, cache)
    return agent.replace(gaussians=state.gaussians, belief=belief), p


def empty_view_cache(st: _Statics, agent: Agent, task: Task) -> ViewCache | None:
    """An empty `planner.ViewCache` for `plan` (the searched Gaussians: the proxies and the map's surface
    Gaussians), or None for the policies that do not search. A batch step carries one per device from search
    to search (`_batch_step`), so no search allocates and zeroes its own."""
    if st.kind != "plan":
        return None
    drawn = jax.eval_shape(lambda a: imagine.with_surface(st.rules, a.gaussians, a.belief.map), agent)
    return ViewCache.create(_plan_config(st, task), drawn, agent.pose)


def _decide(st: _Statics, agent: Agent, task: Task, cache: ViewCache | None = None):
    """The policy's next move: (agent, action or ``NO_ACTION``, its imagined gain, ``cache``). A beam-search
    policy plans when no planned move is left and keeps the plan's first N_f moves; random / frontier decide
    every step. ``cache``: the search's view cache (`empty_view_cache`), passed on."""
    key, k_act = jax.random.split(agent.key)
    agent = agent.replace(key=key)
    if st.kind == "plan":
        def replan(agent, cache):
            agent, p = plan(st, agent, task, k_act, cache)
            return agent.replace(queue=p.actions, queue_gain=p.gains, queue_pos=jnp.int32(0),
                                 queue_len=jnp.minimum(p.n_steps, task.n_f).astype(jnp.int32)), p.cache

        agent, cache = jax.lax.cond(agent.queue_pos >= agent.queue_len, replan, lambda a, c: (a, c), agent, cache)
        left = agent.queue_pos < agent.queue_len
        i = jnp.minimum(agent.queue_pos, agent.queue.shape[0] - 1)
        action = jnp.where(left, agent.queue[i], NO_ACTION).astype(jnp.int32)
        gain = jnp.where(left, agent.queue_gain[i], 0.0).astype(jnp.float32)
        return agent.replace(queue_pos=agent.queue_pos + left.astype(jnp.int32)), action, gain, cache
    k_occ, k_act = jax.random.split(k_act)
    g, belief = imagine.refresh(st.rules, agent.gaussians, agent.belief, k_occ)
    agent = agent.replace(gaussians=g, belief=belief)
    obstacles = imagine.surface_obstacles(st.rules, belief.map)  # the search's obstacle points, for every policy
    stop = shadow_stop(st, agent, task)  # and the tests along the moves
    along = occupied_along(st.rules, task.space, agent.pose, belief, agent.flown)
    allowed = ~stop if along is None else ~(stop | along)
    if st.kind == "random":
        a = random_action(task.space, agent.pose, g, task.safety, k_act, allowed=allowed, refused=agent.refused,
                          flown=agent.flown, blocking=blocking(agent, task), obstacles=obstacles)
    else:
        m = belief.map
        a, target, abandoned = frontier_action(task.space, agent.pose, g, task.safety, g.means, m.n_free,
                                               m.n_surface, task.neighbours, agent.target, agent.abandoned,
                                               k_act, allowed=allowed, refused=agent.refused, flown=agent.flown,
                                               blocking=blocking(agent, task), obstacles=obstacles)
        agent = agent.replace(target=target, abandoned=abandoned)
    return agent, a, jnp.float32(0.0), cache


def _episode_step(st: _Statics, decide, agent: Agent, task: Task, c2w, depth, bumped,
                  cache: ViewCache | None = None):
    """One step of one episode on device: settle the pending move, take the view, decide (when ``decide``),
    and propose the move. Returns (agent, (action, gain, legal, move [2, 3], c2w of the pending pose), the
    search's view ``cache`` after the step)."""

    def run(agent, cache):
        agent = _settle(agent, bumped)
        agent = observe_view(st, agent, task, c2w, depth)
        agent, action, gain, cache = jax.lax.cond(
            decide, lambda a, c: _decide(st, a, task, c),
            lambda a, c: (a, jnp.int32(NO_ACTION), jnp.float32(0.0), c), agent, cache)
        nxt, ok = task.space.step(agent.pose, jnp.maximum(action, 0))
        moving = action != NO_ACTION
        move = jnp.stack([task.space.position(agent.pose), task.space.position(nxt)])
        agent = agent.replace(pending=nxt, moving=moving, move=move)
        return agent, (action, gain, ok & moving, move, task.space.c2w(nxt)), cache

    def idle(agent, cache):  # a padding episode
        return agent, (jnp.int32(NO_ACTION), jnp.float32(0.0), jnp.zeros((), bool), agent.move,
                       task.space.c2w(agent.pose)), cache

    return jax.lax.cond(task.active, run, idle, agent, cache)


def _batch_step(st: _Statics, mesh, decide, agents: Agent, tasks: Task, c2w, depth, bumped, caches=None):
    """One device call for the whole batch: the episodes of each device's shard one after another inside the
    program (a `lax.scan`: bit-identical to one episode alone on a CPU, where a `vmap` over episodes is
    neither exact nor faster; docs/notes/2026-12-16-batching-probe.md), the shards in parallel over the
    'batch' mesh axis (`jax.shard_map`). Over the 'views' axis (`view_lanes`) the step runs replicated, and
    the search shares out its renders among that axis' devices (`planner.map_compacted`). ``caches``: one
    `empty_view_cache` per batch shard (leading axis sharded over 'batch'; None for the policies that do not
    search), carried from episode to episode and returned for the next step: (agents, outputs, caches)."""

    def local(decide, agents, tasks, c2w, depth, bumped, caches):
        def one(cache, x):
            agent, out, cache = _episode_step(st, decide, *x, cache)
            return cache, (agent, out)

        cache = jax.tree_util.tree_map(lambda x: x[0], caches)
        cache, (agents, out) = jax.lax.scan(one, cache, (agents, tasks, c2w, depth, bumped))
        return agents, out, jax.tree_util.tree_map(lambda x: x[None], cache)

    spec, rep = jax.sharding.PartitionSpec(BATCH_AXIS), jax.sharding.PartitionSpec()
    return jax.shard_map(local, mesh=mesh, in_specs=(rep,) + (spec,) * 6, out_specs=spec, check_vma=False)(
        decide, agents, tasks, c2w, depth, bumped, caches)


_step = jax.jit(_batch_step, static_argnames=("st", "mesh"), donate_argnames=("agents", "caches"))
_start_c2w = jax.jit(jax.vmap(lambda task, agent: task.space.c2w(agent.pose)))


def compiled_programs() -> dict:
    """The episode's compiled programs by name (for cache-size checks: one compile serves many episodes)."""
    return {"step": _step}


# ------------------------------------------------------------------------------------------ host side


@dataclasses.dataclass
class _Setup:
    """One episode before its first step."""

    scene: Scene
    policy: str
    seed: int
    start: int
    cfg: ExploreConfig
    preset: str
    checkpoint: dict | None
    statics: _Statics     # with this episode's own N_b / N_d as the maxima
    task: Task
    agent: Agent
    cam_sensor: Camera
    margin: float
    tracker: CoverageTracker

    def group_key(self):
        """Episodes with equal keys share one lockstep batch (one compiled step)."""
        st = dataclasses.replace(self.statics, max_beams=0, max_horizon=0)
        agent = self.agent.replace(queue=None, queue_gain=None)  # sized by the batch's largest horizon
        leaves, tree = jax.tree_util.tree_flatten((agent, self.task))
        shapes = tuple((np.shape(x), np.result_type(x).str) for x in leaves)
        return st, tree, shapes, self.cam_sensor


def _learned_backend() -> tuple:
    """(backend, params, checkpoint record) of the shipped learned model, loaded and verified once."""
    path = default_checkpoint()
    backend, params = load_backend("learned", path)
    return backend, params, {"path": str(path), "weights_sha256": read_checkpoint_info(path)["weights_sha256"]}


def _setup(scene: Scene, cfg: ExploreConfig, policy: str, seed: int, start: int | None = None,
           preset: str = "cpu", learned: tuple | None = None) -> _Setup:
    """Everything an episode needs before its first step: cameras, proxies, backend, initial agent.
    ``learned``: `_learned_backend` when the caller has loaded it already (one load per batch)."""
    check_policy(policy)
    seed = int(seed)
    if not 0 <= seed < 2**31:
        raise ValueError(f"seed must lie in [0, 2^31), got {seed}")
    k_start = seed % len(scene.start_indices) if start is None else int(start)
    if not 0 <= k_start < len(scene.start_indices):
        raise ValueError(f"start must lie in [0, {len(scene.start_indices)}), got {start}")
    cam_plan = Camera.from_fov(cfg.plan_height, cfg.plan_width, cfg.fov_y_deg)
    cam_sensor = Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    proxies = sample_proxies(scene.scene_box[0], scene.scene_box[1], cfg.n_proxies, seed=seed)
    radii = radii_from_knn(proxies)
    unit = float(np.median(radii))
    planning = policy in PLANNING_POLICIES
    nb, nh, nf = (1, 1, 1) if policy == "greedy" else (cfg.n_beams, cfg.horizon, cfg.replan_every)
    checkpoint = None
    if cfg.occupancy == "learned":
        backend, params, checkpoint = learned or _learned_backend()
    else:
        backend, params = load_backend(cfg.occupancy, scene=scene, proxies=proxies)
    rules = imagine.ImagineConfig(backend=backend, online_lr=cfg.online_lr if cfg.occupancy == "learned" else 0.0,
                                  online_samples=cfg.online_samples, budget=cfg.occupancy_budget,
                                  trust_carving=cfg.trust_carving, fog=cfg.fog,
                                  unknown_from_model=cfg.unknown_from_model,
                                  fade_seen_through=cfg.fade_seen_through, mark_sensor_depth=cfg.mark_sensor_depth,
                                  keep_hidden=cfg.keep_hidden,
                                  surface_gaussians=surface_gaussians(cfg), surface_obstacles=cfg.surface_obstacles,
                                  along_moves=cfg.along_moves)
    statics = _Statics(kind=decision_kind(policy), cam=cam_plan, rules=rules,
                       max_beams=nb if planning else 1, max_horizon=nh if planning else 1, mode=cfg.mode)
    neighbours = proxy_neighbours(proxies) if policy == "frontier" else np.zeros((len(proxies), 1), np.int32)
    if cfg.agent == "wheeled":  # on the floor below the start pose, at the heading nearest to its azimuth
        start_c2w = scene.pose_c2w(scene.start_indices[k_start])
        space = scene_action_space(scene, "wheeled", cfg.wheel_forward, floor_below(scene, start_c2w[:3, 3]))
        pose = space.state(start_c2w[:3, 3], float(angles_from_c2w(start_c2w)[1]))
        where = np.asarray(space.position(pose), np.float64)[None]
        if not clear_of_geometry((scene.mesh, scene.intersector, scene.kind), where, 0.5 * scene.ground_clearance)[0]:
            raise ValueError(f"{scene.name}: the wheeled robot's start {k_start} (camera at {where[0].round(2).tolist()}, "
                             f"1.25 m above the floor below the drone start) is inside or against geometry; pick "
                             f"another start")
    else:
        space = scene_action_space(scene)
        pose = space.state(scene.start_indices[k_start])
    margin = 0.5 * float(scene.ground_clearance)  # the simulator's body margin (`sensor.segment_hits_mesh`)
    task = Task(space=space, d_th=jnp.float32(scene.scale / 2.0), tolerance=jnp.float32(cfg.tolerance_radii * unit),
                safety=jnp.float32(safety_radius(cfg, scene, unit)),
                max_range=jnp.float32(DEFAULT_MAX_RANGE_FRACTION * scene.scale), neighbours=jnp.asarray(neighbours),
                n_beams=jnp.int32(nb), horizon=jnp.int32(nh), n_f=jnp.int32(nf),
                look_first=jnp.asarray(rule_on("look_first", cfg, scene)),
                look_evidence=jnp.asarray(cfg.look_first_seen == "evidence"),
                avoid_shadow=jnp.asarray(rule_on("avoid_shadow", cfg, scene)),
                vertical_seen=jnp.asarray(rule_on("vertical_seen", cfg, scene)), body_margin=jnp.float32(margin),
                active=jnp.ones((), bool))
    map0 = init_map(cfg.surface_capacity, CAMERA_HISTORY, cfg.n_proxies, scene.scene_box,
                    points_per_view=cfg.points_per_view, seed=seed)
    agent = Agent(gaussians=Gaussians.from_proxies(proxies, np.full(len(proxies), 0.5, np.float32), radii=radii),
                  belief=imagine.init_belief(rules, map0, params), pose=pose, key=jax.random.PRNGKey(seed),
                  target=jnp.int32(-1), abandoned=jnp.zeros(cfg.n_proxies, bool),
                  refused=jnp.asarray(empty_moves(REFUSED_MEMORY)), n_refused=jnp.int32(0),
                  flown=jnp.asarray(empty_moves(FLOWN_MEMORY)), n_flown=jnp.int32(0),
                  queue=jnp.zeros(nh if planning else 1, jnp.int32), queue_gain=jnp.zeros(nh if planning else 1),
                  queue_len=jnp.int32(0), queue_pos=jnp.int32(0), pending=pose, moving=jnp.zeros((), bool),
                  move=jnp.zeros((2, 3), jnp.float32), views=ViewMemory.empty(cam_plan.height, cam_plan.width))
    tracker = CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=seed)
    return _Setup(scene=scene, policy=policy, seed=seed, start=k_start, cfg=cfg, preset=preset,
                  checkpoint=checkpoint, statics=statics, task=task, agent=agent, cam_sensor=cam_sensor,
                  margin=margin, tracker=tracker)


def rule_on(name: str, cfg: ExploreConfig, scene: Scene) -> bool:
    """Whether the rule ``name`` ("look_first": move only through space some view has seen; "avoid_shadow": no
    move into the shadow of what the depth images saw; "vertical_seen": no vertical move they did not see
    free) applies to an episode: its value "always", or
    "indoor" for the drone in an indoor scene (the wheeled robot's level camera never looks at the space
    above and below it, so only "always" turns a rule on for it), never for "never"."""
    value = getattr(cfg, name)
    return value == "always" or (value == "indoor" and scene.kind == "indoor" and cfg.agent == "drone")


def surface_gaussians(cfg: ExploreConfig) -> int:
    """The number of surface Gaussians of an episode (`imagine.with_surface`): ``surface_share`` of the
    surface buffer's slots."""
    return int(round(cfg.surface_share * cfg.surface_capacity))


def _pad_queue(agent: Agent, t: int) -> Agent:
    """The agent with its plan queue sized for a batch whose largest horizon is ``t``."""
    n = t - agent.queue.shape[0]
    return agent.replace(queue=jnp.pad(agent.queue, (0, n)), queue_gain=jnp.pad(agent.queue_gain, (0, n)))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def batch_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-axis ('batch') mesh over ``devices`` (default: every local device)."""
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("batch_mesh needs at least one device")
    return jax.sharding.Mesh(np.array(devices), (BATCH_AXIS,))


def view_lanes(b: int, n_devices: int, platform: str | None = None) -> int:
    """Devices that share out the renders and query chunks of each episode of a batch of ``b`` on
    ``n_devices`` (the 'views' axis of `episode_mesh`): on a CPU, the largest divisor of ``n_devices`` not
    above ``n_devices // b`` (1 once ``b >= n_devices``), so an episode alone uses every core of a CPU split
    into host devices and a batch keeps one episode per device. On other platforms (``platform``, default
    the default backend) always 1: there a view batch is one vmapped call, and the replicas' float
    scatter-adds need not agree bit for bit, which the replicated step relies on."""
    if (platform or jax.default_backend()) != "cpu":
        return 1
    cap = max(1, n_devices // max(int(b), 1))
    return max(d for d in range(1, cap + 1) if n_devices % d == 0)


def episode_mesh(devices, b: int) -> jax.sharding.Mesh:
    """The ('batch', 'views') mesh of a batch of ``b`` episodes over ``devices`` (`view_lanes`)."""
    devices = list(np.asarray(devices).flat)
    lanes = view_lanes(b, len(devices))
    return jax.sharding.Mesh(np.array(devices).reshape(-1, lanes), (BATCH_AXIS, VIEW_AXIS))


def batch_rows(b: int, n_pad: int, shards: int) -> list[int]:
    """The row of each of ``b`` episodes in a padded batch of ``n_pad`` rows cut into ``shards`` equal
    blocks (one per device of the 'batch' axis): episode i goes to block ``i % shards``, so every device
    gets a real episode before any gets a second one, and the padding sits at the end of each block."""
    per = n_pad // shards
    return [(i % shards) * per + i // shards for i in range(b)]


def padded_size(b: int, n_devices: int) -> int:
    """Episodes a batch of ``b`` runs as on ``n_devices`` batch shards (the 'batch' axis of the mesh): a
    multiple of their count, at least two per shard (a one-trip loop lets XLA inline the episode step and
    compile it differently, changing last bits)."""
    return n_devices * max(2, -(-b // n_devices))


class _Record:
    """What one episode did, filled step by step on the host."""

    def __init__(self, steps: int, keep_frames: bool):
        self.coverage = np.zeros(steps + 1)
        self.c2w = np.zeros((steps + 1, 4, 4), np.float32)
        self.actions = np.full(steps, NO_ACTION, np.int64)
        self.gains = np.zeros(steps, np.float32)
        self.refused = np.zeros(steps, bool)
        self.step_s, self.plan_s = np.zeros(steps + 1), np.zeros(steps + 1)
        self.points: list[np.ndarray] = []
        self.frames: list | None = [] if keep_frames else None


def _run_group(setups: list[_Setup], steps: int, mesh, keep_frames: bool, bar,
               max_sizes: tuple[int, int] | None = None, probe=None) -> list[Episode]:
    """Episodes of one group (equal `_Setup.group_key`) in lockstep; one device call per step.
    ``probe(t, setups, agents, tasks)``: called after each step's device call (`explore_batch`)."""
    t_wall = time.perf_counter()
    b = len(setups)
    floor = (1, 1) if max_sizes is None or setups[0].statics.kind != "plan" else tuple(int(x) for x in max_sizes)
    mesh = episode_mesh(mesh.devices, b)
    lanes = mesh.shape[VIEW_AXIS]
    st = dataclasses.replace(setups[0].statics, max_beams=max([floor[0]] + [s.statics.max_beams for s in setups]),
                             max_horizon=max([floor[1]] + [s.statics.max_horizon for s in setups]),
                             view_axis=VIEW_AXIS if lanes > 1 else None)
    if lanes > 1 and st.rules.backend is not None and st.rules.backend.name == "learned":  # the query's chunks too
        st = dataclasses.replace(st, rules=dataclasses.replace(
            st.rules, backend=dataclasses.replace(st.rules.backend, share_axis=VIEW_AXIS)))
    n_pad = padded_size(b, mesh.shape[BATCH_AXIS])
    row = batch_rows(b, n_pad, mesh.shape[BATCH_AXIS])  # episode i's row in the padded batch
    at = {r: i for i, r in enumerate(row)}
    agents = _stack([_pad_queue(setups[at.get(r, 0)].agent, st.max_horizon) for r in range(n_pad)])
    tasks = _stack([setups[at[r]].task if r in at else setups[0].task.replace(active=jnp.zeros((), bool))
                    for r in range(n_pad)])
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(BATCH_AXIS))
    agents, tasks = jax.device_put((agents, tasks), sharding)
    # the start poses' c2w, computed by the program that computes every later one
    c2w = np.asarray(_start_c2w(tasks, agents))
    # one search view cache per batch shard, handed from step to step (donated)
    cache = jax.eval_shape(lambda: empty_view_cache(st, setups[0].agent, setups[0].task))
    caches = None if cache is None else jax.device_put(jax.tree_util.tree_map(
        lambda x: np.zeros((mesh.shape[BATCH_AXIS],) + x.shape, x.dtype), cache), sharding)
    bumped = np.zeros(n_pad, bool)
    recs = [_Record(steps, keep_frames) for _ in setups]
    scenes: dict[int, list[int]] = {}  # the rows of each scene's episodes
    for i, s in enumerate(setups):
        scenes.setdefault(id(s.scene), []).append(row[i])
    depth_p = np.zeros((n_pad, st.cam.height, st.cam.width), np.float32)

    for t in range(steps + 1):
        t0 = time.perf_counter()
        for idx in scenes.values():  # the host side: one embree call for all views of a scene
            scene, cam_s = setups[at[idx[0]]].scene, setups[at[idx[0]]].cam_sensor
            if keep_frames:
                depth_s, rgb = capture_depth(scene, cam_s, c2w[idx], return_rgb=True)
                depth_p[idx] = capture_depth(scene, st.cam, c2w[idx])
            else:
                (depth_s, depth_p[idx]), rgb = capture_depths(scene, (cam_s, st.cam), c2w[idx]), None
            for k, (r, pts) in enumerate(zip(idx, backproject_each(cam_s, c2w[idx], depth_s))):
                i = at[r]
                recs[i].c2w[t] = c2w[r]
                recs[i].points.append(pts)
                recs[i].coverage[t] = setups[i].tracker.update(pts)
                if keep_frames:
                    recs[i].frames.append((rgb[k], depth_s[k]))
        t_dec = time.perf_counter()
        agents, out, caches = _step(st, mesh, jnp.asarray(t < steps), agents, tasks, jnp.asarray(c2w),
                                    jnp.asarray(depth_p), jnp.asarray(bumped), caches)
        action, gain, legal, move, c2w_next = (np.asarray(x) for x in out)
        dt = time.perf_counter() - t_dec
        if probe is not None:  # the episodes' rows, in the order of setups, on the host
            probe(t, setups, *jax.tree_util.tree_map(lambda x: np.asarray(x)[np.asarray(row)], (agents, tasks)))
        if t == steps:
            for r in recs:
                r.step_s[t] = time.perf_counter() - t0
            break
        bumped = np.zeros(n_pad, bool)
        for idx in scenes.values():  # the simulator: one ray cast for the moves of all episodes of a scene
            s0 = setups[at[idx[0]]]
            idx = np.asarray(idx)
            try_ = idx[legal[idx]]
            bumped[idx] = action[idx] != NO_ACTION
            if len(try_):
                bumped[try_] = segment_hits_mesh(s0.scene, move[try_, 0], move[try_, 1], s0.margin)
        c2w = np.where(bumped[:, None, None] | (action == NO_ACTION)[:, None, None], c2w, c2w_next)
        for i, r in enumerate(recs):
            k = row[i]
            r.actions[t], r.gains[t], r.refused[t], r.plan_s[t] = action[k], gain[k], bumped[k], dt
            r.step_s[t] = time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
            bar.set_postfix(coverage=f"{np.mean([r.coverage[t] for r in recs]):.3f}")
    if bar is not None:
        bar.update(1)
    wall = time.perf_counter() - t_wall
    eps = []
    for s, r in zip(setups, recs):
        points = np.concatenate(r.points)
        if len(points) == 0:
            import warnings

            from .scene import SceneWarning

            warnings.warn(f"{s.scene.name}: no view of the episode hit the mesh within the sensor's range "
                          f"({DEFAULT_MAX_RANGE_FRACTION:g} S): coverage 0 and an empty reconstruction; check the "
                          "camera box and start poses against the mesh", SceneWarning, stacklevel=2)
        comp = completeness(s.tracker.samples, points) if s.scene.kind == "indoor" else (None, None)
        ep = Episode(scene=s.scene.name, policy=s.policy, seed=s.seed, start=s.start, steps=steps,
                     coverage=r.coverage, auc=auc_of(r.coverage), final_coverage=float(r.coverage[-1]), c2w=r.c2w,
                     actions=r.actions, gains=r.gains, refused=r.refused, refusals=int(r.refused.sum()),
                     step_s=r.step_s, plan_s=r.plan_s, wall_s=wall, compile_s=float(r.plan_s[0]),
                     config=s.cfg.to_dict(), preset=s.preset, rules=rules_name(s.cfg), checkpoint=s.checkpoint,
                     points=points, batch=b, devices=int(mesh.devices.size), comp_pct=comp[0], comp_cm=comp[1])
        if keep_frames:
            ep.frames = r.frames
        eps.append(ep)
    return eps


SPEC_KEYS = ("scene", "policy", "seed", "start", "preset", "rules", "config")


def episode_config(spec: dict, preset: str = "cpu", rules: str | None = None,
                   config: ExploreConfig | None = None) -> tuple[ExploreConfig, str]:
    """(resolved config, preset label) of one episode spec (`explore_batch`): the spec's own ``preset`` /
    ``rules`` / ``config`` where it gives them, else the batch's, then its `ExploreConfig` fields."""
    if not isinstance(spec, dict):
        raise ValueError(f"an episode spec must be a dict (scene=, policy=, seed=, ...), got {type(spec).__name__}")
    fields = {k: v for k, v in spec.items() if k not in SPEC_KEYS}
    config = spec.get("config", config)
    preset = spec.get("preset", preset)
    cfg = resolve(preset, spec.get("rules", rules), config, **fields)
    return cfg, (preset if config is None else "custom")


def explore_batch(specs: list[dict], steps: int = 100, preset: str = "cpu", *, rules: str | None = None,
                  config: ExploreConfig | None = None, devices=None, progress: bool = False,
                  keep_frames: bool = False, max_sizes: tuple[int, int] | None = None,
                  probe=None) -> list[Episode]:
    """Run many episodes in lockstep and return their `Episode` s, in the order of ``specs``.

    Each spec is a dict: ``scene`` (a `Scene` or anything `load_scene` accepts; default castle_60m),
    ``policy`` (default magician), ``seed`` (default 0), ``start`` (default ``seed % len(start poses)``),
    optionally its own ``preset`` / ``rules`` / ``config``, and any `ExploreConfig` field (``n_beams``,
    ``horizon``, ``replan_every``, ...) as in `explore`. Episode i equals ``explore(**specs[i], steps=,
    preset=)`` (bit-identical coverage, poses, actions and gains on a CPU; tested), wall times aside.

    Episodes that can share a compiled step (same decision kind: magician and greedy plan, random and
    frontier each their own; same sizes, rules, renderer mode and space kind) form one batch; one batch
    may mix scenes, starts, seeds and (N_b, N_d, N_f), which are run-time values. Each step of a batch is
    one device call (map update, imagined-map refresh and beam search, for every episode), compiled once
    per batch shape (the batch's N_b / N_d maxima, the padded size); the episodes' host work of a step is
    batched too (one embree call for all views of a scene, both cameras, one for their moves). The batch axis
    is sharded over ``devices`` (default: all local devices) on the 'batch' axis of an ('batch', 'views')
    mesh (`episode_mesh`: on a CPU, an episode alone shares its search and query over the 'views' axis) and
    padded to at least two episodes per batch shard with masked episodes (`padded_size`, `batch_rows`).

    ``progress``: one bar per batch.  ``keep_frames``: keep the sensor's RGB + depth in ``ep.frames``.
    ``max_sizes``: (N_b, N_d) floors of the static search sizes of the beam-search batches, so that batches
    of a grid with smaller cells compile the same program (the run-time sizes are masked, bit-identically).
    ``probe(t, setups, agents, tasks)``: a diagnostic called on the host after the device call of step t of
    each batch (`experiments/imagination.py`), with the batch's set-up episodes and the `Agent` and `Task`
    rows of its episodes, on the host (row i is ``setups[i]``; ``agents`` holds the map and plan the
    decision of step t used). It must not change the episodes.
    """
    if max_sizes is not None:
        if len(max_sizes) != 2 or min(int(x) for x in max_sizes) < 1:
            raise ValueError(f"max_sizes must be (N_b, N_d) with both >= 1, got {max_sizes!r}")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    steps = int(steps)
    if not specs:
        return []
    mesh = batch_mesh(devices)
    loaded: dict = {}
    setups = []
    learned = None
    for spec in specs:
        cfg, label = episode_config(spec, preset, rules, config)
        if cfg.occupancy == "learned" and learned is None:
            learned = _learned_backend()
        scene = spec.get("scene", "castle_60m")
        if not isinstance(scene, Scene):
            key = str(scene)
            if key not in loaded:
                loaded[key] = load_scene(scene)
            scene = loaded[key]
        setups.append(_setup(scene, cfg, spec.get("policy", "magician"), spec.get("seed", 0), spec.get("start"),
                             label, learned))
    groups: dict = {}
    for i, s in enumerate(setups):
        groups.setdefault(s.group_key(), []).append(i)
    out: list = [None] * len(setups)
    for idx in groups.values():
        bar = None
        if progress:
            from tqdm import tqdm

            names = sorted({setups[i].scene.name for i in idx})
            desc = f"{len(idx)} episodes" if len(idx) > 1 else f"{names[0]} {setups[idx[0]].policy}"
            bar = tqdm(total=steps + 1, desc=desc, unit="step")
        eps = _run_group([setups[i] for i in idx], steps, mesh, keep_frames, bar, max_sizes, probe)
        if bar is not None:
            bar.close()
        for i, ep in zip(idx, eps):
            out[i] = ep
    return out


def explore(scene: Scene | str, policy: str = "magician", steps: int = 100, seed: int = 0, *,
            start: int | None = None, preset: str = "cpu", rules: str | None = None,
            config: ExploreConfig | None = None, progress: bool = False, keep_frames: bool = False,
            **overrides) -> Episode:
    """Run one episode and return its `Episode` (`explore_batch` of one episode).

    Args:
      scene: a `Scene` or anything `load_scene` accepts.
      policy: "magician", "greedy", "random" or "frontier" (`policies.POLICIES`).
      steps: moves (the episode captures ``steps + 1`` views).
      seed: seeds proxies, the map's subsampling, random moves; the start pose is ``start`` or
        ``seed % len(scene.start_indices)``.
      preset: size preset, "cpu" (default), "paper" or "tiny"; rules: "default" or "authors" (`config.RULES`;
        None: "default" on a preset, ``config``'s own rules with ``config``); ``config`` replaces the preset;
        ``ExploreConfig`` fields given as keywords (n_beams=, horizon=, replan_every=, occupancy=, ...)
        override both (`config.resolve`).
      progress: show a progress bar.  keep_frames: keep shaded RGB + depth of the sensor in ``ep.frames``.
    """
    spec = dict(scene=scene, policy=policy, seed=seed, start=start, **overrides)
    return explore_batch([spec], steps, preset, rules=rules, config=config, progress=progress,
                         keep_frames=keep_frames)[0]
