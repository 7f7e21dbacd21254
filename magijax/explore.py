"""The closed perception-planning-action loop of the paper (one episode).

Each step t = 0 .. steps:
1. capture exact depth at the current pose (`sensor.capture_depth`): once at the sensor resolution for the
   coverage metric, once at the planning resolution for the map;
2. back-project and update coverage (`metrics.CoverageTracker`) and the reconstruction;
3. the imagined map takes the view (`imagine.observe`: the map's surface buffer, camera history and carving,
   and the novelty of the Gaussians observed from the visited pose);
4. (t < steps) choose the next move with the policy: the beam-search policies run the planning step
   (`policies.make_plan_step`: imagined-map refresh -> Gaussian opacities -> beam search) every N_f steps
   and execute its first N_f moves;
5. execute it. The simulator refuses a move whose segment meets the true mesh (`sensor.segment_hits_mesh`,
   with a margin of half the ground clearance): the agent stays, the step still counts, the refusal is
   counted, and a beam-search policy replans at once. Refused moves are invalid for every policy from then
   on, and moves the agent flew are valid from then on whatever the imagined map predicts beside them.

``coverage[t]`` is the coverage after the capture at step t, so an episode of ``steps`` moves has ``steps + 1``
values and its AUC (`metrics.auc`) is the trapezoid over them divided by ``steps``.

Everything on device (map update, occupancy, planning, random and frontier moves) runs in three compiled
programs (`_observe`, `_plan`, `_act`) whose static arguments are only the sizes and rules (`_Statics`);
the scene's action space, thresholds and the episode's seed are run-time arguments, so episodes with the
same config and shapes reuse the compiled programs (and, with `config.enable_compilation_cache`, so does a
second process). Host work is the sensor, the coverage metric and bookkeeping.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import imagine
from .actions import NO_ACTION, empty_moves, known_move, scene_action_space
from .camera import Camera
from .config import ExploreConfig, resolve, rules_name
from .gaussians import Gaussians, radii_from_knn, sample_proxies
from .metrics import CoverageTracker, auc as auc_of
from .occupancy.backends import default_checkpoint, load_backend
from .occupancy.model import read_checkpoint_info
from .occupancy.mapping import init_map
from .planner import PlannerConfig, PlanState
from .policies import (PLANNING_POLICIES, check_policy, frontier_action, make_plan_step, proxy_neighbours,
                       random_action)
from .scene import Scene, load_scene
from .sensor import DEFAULT_MAX_RANGE_FRACTION, backproject, capture_depth, segment_hits_mesh

REFUSED_MEMORY = 256  # refused moves remembered per episode (a ring)
FLOWN_MEMORY = 256  # distinct flown moves remembered per episode (a ring)
CAMERA_HISTORY = 1024  # camera slots of the map


@dataclasses.dataclass
class Episode:
    """What one episode did.

    Attributes:
      coverage: ``[steps + 1]`` coverage after each capture.  auc, final_coverage: floats.
      c2w: ``[steps + 1, 4, 4]`` executed poses.  actions: ``[steps]`` int (-1 = none valid).
      gains: ``[steps]`` imagined gain of each executed move as planned (0 for random / frontier).
      refused: ``[steps]`` bool, the simulator refused the move.  refusals: their count.
      step_s, plan_s: ``[steps + 1]`` wall seconds of each whole step and of its decision.
      compile_s: the first decision's wall time (compiles included, or cache loads).
      config: the full resolved `ExploreConfig` (``preset`` and ``rules`` name where it came from).
      checkpoint: the learned backend's checkpoint (``path``, ``weights_sha256``); None for other backends.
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
    points: np.ndarray = dataclasses.field(repr=False, default=None)

    def metrics(self) -> dict:
        """The metrics.json content."""
        return {"scene": self.scene, "policy": self.policy, "seed": self.seed, "start": self.start,
                "steps": self.steps, "final_coverage": self.final_coverage, "auc": self.auc,
                "coverage": self.coverage.tolist(), "c2w": self.c2w.tolist(), "actions": self.actions.tolist(),
                "gains": self.gains.tolist(), "refusals": self.refusals, "refused": self.refused.tolist(),
                "wall_s": self.wall_s, "compile_s": self.compile_s, "plan_s": self.plan_s.tolist(),
                "step_s": self.step_s.tolist(), "preset": self.preset, "rules": self.rules,
                "config": self.config, "checkpoint": self.checkpoint}


# ------------------------------------------------------------------------------------------ device side


@struct.dataclass
class Agent:
    """On-device state of the agent: its Imagined Gaussians, the rest of its imagined map and its pose."""

    gaussians: Gaussians
    belief: imagine.Belief
    pose: Any
    target: jax.Array     # frontier policy: index of the proxy it heads for (-1 = none)
    abandoned: jax.Array  # frontier policy: [N] targets given up


@struct.dataclass
class Task:
    """Run-time (traced) settings of an episode's scene: one compiled program serves every scene of the same
    sizes. Lengths in metres."""

    space: Any            # the scene's action space (its grid shape is static)
    d_th: jax.Array       # gain depth threshold, S / 2
    tolerance: jax.Array  # mark_observed / carving tolerance
    safety: jax.Array     # planner collision radius
    max_range: jax.Array  # sensor range for carving through pixels without depth
    neighbours: jax.Array  # [N, k] proxy neighbours (frontier; [N, 1] zeros otherwise)


@dataclasses.dataclass(frozen=True)
class _Statics:
    """What the compiled programs are specialised on (hashable): policy, planning camera, imagined-map
    rules, static search sizes, renderer mode."""

    policy: str
    cam: Camera
    rules: imagine.ImagineConfig
    max_beams: int
    max_horizon: int
    mode: str | None


@functools.partial(jax.jit, static_argnames=("cam", "rules", "mode"))
def _observe(cam: Camera, rules: imagine.ImagineConfig, mode: str | None, agent: Agent, task: Task, c2w,
             depth) -> Agent:
    # static: only what the observation depends on, so every policy shares one compiled program
    g, belief = imagine.observe(rules, agent.gaussians, agent.belief, cam, c2w, depth, task.tolerance,
                                task.max_range, mode)
    return agent.replace(gaussians=g, belief=belief)


@functools.partial(jax.jit, static_argnames="st")
def _plan(st: _Statics, agent: Agent, task: Task, refused, flown, key):
    config = PlannerConfig(cam=st.cam, space=task.space, d_th=task.d_th, tolerance=task.tolerance,
                           safety_radius=task.safety, max_beams=st.max_beams, max_horizon=st.max_horizon,
                           mode=st.mode)
    state = PlanState.create(config, agent.gaussians, agent.pose, refused=refused, flown=flown)
    state, belief, plan = make_plan_step(config, st.rules)(state, agent.belief, key)
    return agent.replace(gaussians=state.gaussians, belief=belief), plan


@functools.partial(jax.jit, static_argnames="st")
def _act(st: _Statics, agent: Agent, task: Task, refused, flown, key):
    k_occ, k_act = jax.random.split(key)
    g, belief = imagine.refresh(st.rules, agent.gaussians, agent.belief, k_occ)
    agent = agent.replace(gaussians=g, belief=belief)
    if st.policy == "random":
        a = random_action(task.space, agent.pose, g, task.safety, k_act, refused=refused, flown=flown)
    else:
        m = belief.map
        a, target, abandoned = frontier_action(task.space, agent.pose, g, task.safety, g.means, m.n_free,
                                               m.n_surface, task.neighbours, agent.target, agent.abandoned,
                                               k_act, refused=refused, flown=flown)
        agent = agent.replace(target=target, abandoned=abandoned)
    return agent, a


def compiled_programs() -> dict:
    """The episode's compiled programs by name (for cache-size checks: one compile serves many episodes)."""
    return {"observe": _observe, "plan": _plan, "act": _act}


# ------------------------------------------------------------------------------------------ host side


@dataclasses.dataclass
class _Setup:
    checkpoint: dict | None
    statics: _Statics
    task: Task
    agent: Agent
    cam_sensor: Camera
    n_f: int
    margin: float


def _setup(scene: Scene, cfg: ExploreConfig, policy: str, seed: int) -> _Setup:
    """Everything an episode needs before its first step: cameras, proxies, backend, initial agent."""
    cam_plan = Camera.from_fov(cfg.plan_height, cfg.plan_width, cfg.fov_y_deg)
    cam_sensor = Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    proxies = sample_proxies(scene.scene_box[0], scene.scene_box[1], cfg.n_proxies, seed=seed)
    radii = radii_from_knn(proxies)
    unit = float(np.median(radii))
    planning = policy in PLANNING_POLICIES
    nb, nh, nf = (1, 1, 1) if policy == "greedy" else (cfg.n_beams, cfg.horizon, cfg.replan_every)
    backend, params = load_backend(cfg.occupancy, scene=scene, proxies=proxies)
    rules = imagine.ImagineConfig(backend=backend, online_lr=cfg.online_lr if cfg.occupancy == "learned" else 0.0,
                                  online_samples=cfg.online_samples, budget=cfg.occupancy_budget,
                                  trust_carving=cfg.trust_carving, fog=cfg.fog,
                                  fade_seen_through=cfg.fade_seen_through, mark_sensor_depth=cfg.mark_sensor_depth)
    statics = _Statics(policy=policy, cam=cam_plan, rules=rules, max_beams=nb if planning else 1,
                       max_horizon=nh if planning else 1, mode=cfg.mode)
    neighbours = proxy_neighbours(proxies) if policy == "frontier" else np.zeros((len(proxies), 1), np.int32)
    task = Task(space=scene_action_space(scene), d_th=jnp.float32(scene.scale / 2.0),
                tolerance=jnp.float32(cfg.tolerance_radii * unit), safety=jnp.float32(cfg.safety_radii * unit),
                max_range=jnp.float32(DEFAULT_MAX_RANGE_FRACTION * scene.scale), neighbours=jnp.asarray(neighbours))
    map0 = init_map(cfg.surface_capacity, CAMERA_HISTORY, cfg.n_proxies, scene.scene_box,
                    points_per_view=cfg.points_per_view, seed=seed)
    agent = Agent(gaussians=Gaussians.from_proxies(proxies, np.full(len(proxies), 0.5, np.float32), radii=radii),
                  belief=imagine.init_belief(rules, map0, params), pose=None, target=jnp.int32(-1),
                  abandoned=jnp.zeros(cfg.n_proxies, bool))
    checkpoint = None
    if cfg.occupancy == "learned":
        path = default_checkpoint()
        checkpoint = {"path": str(path), "weights_sha256": read_checkpoint_info(path)["weights_sha256"]}
    return _Setup(checkpoint=checkpoint, statics=statics, task=task, agent=agent, cam_sensor=cam_sensor, n_f=nf,
                  margin=0.5 * scene.ground_clearance)


@dataclasses.dataclass
class _Moves:
    """The simulator's move memories: refused moves (never tried again) and flown moves (always allowed)."""

    refused: np.ndarray = dataclasses.field(default_factory=lambda: empty_moves(REFUSED_MEMORY))
    flown: np.ndarray = dataclasses.field(default_factory=lambda: empty_moves(FLOWN_MEMORY))
    n_refused: int = 0
    n_flown: int = 0

    def refuse(self, p0, p1):
        self.refused[self.n_refused % REFUSED_MEMORY] = (p0, p1)
        self.n_refused += 1

    def fly(self, p0, p1):
        # the agent has been along it, so it can always come back, whatever the imagined map comes to
        # predict there later (surfaces seen beside a narrow passage)
        if np.any(p0 != p1) and not bool(known_move(p0, p1, jnp.asarray(self.flown))):
            self.flown[self.n_flown % FLOWN_MEMORY] = (p0, p1)
            self.n_flown += 1


def _execute(scene: Scene, space, pose, action: int, margin: float, moves: _Moves):
    """The simulator: the new pose and whether the move was refused (its segment meets the true mesh)."""
    nxt, ok = space.step(pose, action)
    p0, p1 = np.asarray(space.position(pose)), np.asarray(space.position(nxt))
    if bool(ok) and not segment_hits_mesh(scene, p0, p1, margin):
        moves.fly(p0, p1)
        return nxt, False
    moves.refuse(p0, p1)  # the agent bumped: it stays, remembers the move (both ways) as impossible
    return pose, True


def _decide(s: _Setup, agent: Agent, queue: list, moves: _Moves, key) -> tuple[Agent, int, float]:
    """The policy's next move (action, its imagined gain). A beam-search policy plans when ``queue`` (its
    planned moves still to execute, consumed here) is empty and queues the plan's first N_f moves."""
    st, refused, flown = s.statics, jnp.asarray(moves.refused), jnp.asarray(moves.flown)
    if st.policy in PLANNING_POLICIES:
        if not queue:
            agent, p = _plan(st, agent, s.task, refused, flown, key)
            acts, gs = np.asarray(p.actions), np.asarray(p.gains)
            queue.extend((int(acts[i]), float(gs[i])) for i in range(min(int(p.n_steps), s.n_f)))
        action, gain = queue.pop(0) if queue else (NO_ACTION, 0.0)
    else:
        agent, a = _act(st, agent, s.task, refused, flown, key)
        action, gain = int(a), 0.0
    jax.block_until_ready(agent)
    return agent, action, gain


def explore(scene: Scene | str, policy: str = "magician", steps: int = 100, seed: int = 0, *,
            start: int | None = None, preset: str = "cpu", rules: str | None = None,
            config: ExploreConfig | None = None, progress: bool = False, keep_frames: bool = False,
            **overrides) -> Episode:
    """Run one episode and return its `Episode`.

    Args:
      scene: a `Scene` or anything `load_scene` accepts.
      policy: "magician", "greedy", "random" or "frontier" (`policies.POLICIES`).
      steps: moves (the episode captures ``steps + 1`` views).
      seed: seeds proxies, the map's subsampling, random moves; the start pose is ``start`` or
        ``seed % len(scene.start_indices)``.
      preset: size preset, "cpu" (default), "paper" or "tiny"; rules: "default" or "authors" (`config.RULES`;
        None: "default" on a preset, ``config``'s own rules with ``config``); ``config`` replaces the preset; ``ExploreConfig`` fields given as keywords (n_beams=, horizon=,
        replan_every=, occupancy=, ...) override both (`config.resolve`).
      progress: show a progress bar.  keep_frames: keep shaded RGB + depth of the sensor in ``ep.frames``.
    """
    check_policy(policy)
    if isinstance(scene, (str, Path)):
        scene = load_scene(scene)
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    cfg = resolve(preset, rules, config, **overrides)
    steps, seed = int(steps), int(seed)
    if not 0 <= seed < 2**31:
        raise ValueError(f"seed must lie in [0, 2^31), got {seed}")
    k_start = seed % len(scene.start_indices) if start is None else int(start)
    if not 0 <= k_start < len(scene.start_indices):
        raise ValueError(f"start must lie in [0, {len(scene.start_indices)}), got {start}")

    t_wall = time.perf_counter()
    s = _setup(scene, cfg, policy, seed)
    space, st, task = s.task.space, s.statics, s.task
    agent = s.agent.replace(pose=space.state(scene.start_indices[k_start]))
    tracker = CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=seed)
    key = jax.random.PRNGKey(seed)

    coverage = np.zeros(steps + 1)
    c2w_hist = np.zeros((steps + 1, 4, 4), np.float32)
    actions = np.full(steps, NO_ACTION, np.int64)
    gains = np.zeros(steps, np.float32)
    refused = np.zeros(steps, bool)
    step_s, plan_s = np.zeros(steps + 1), np.zeros(steps + 1)
    points, frames = [], []
    queue: list[tuple[int, float]] = []  # planned (action, gain) still to execute
    moves = _Moves()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps + 1, desc=f"{scene.name} {policy}", unit="step")

    for t in range(steps + 1):
        t0 = time.perf_counter()
        c2w = np.asarray(space.c2w(agent.pose))
        c2w_hist[t] = c2w
        if keep_frames:
            depth_s, rgb = capture_depth(scene, s.cam_sensor, c2w, return_rgb=True)
            frames.append((rgb, depth_s))
        else:
            depth_s = capture_depth(scene, s.cam_sensor, c2w)
        pts = backproject(s.cam_sensor, c2w, depth_s)
        points.append(pts)
        coverage[t] = tracker.update(pts)
        depth_p = capture_depth(scene, st.cam, c2w)
        agent = _observe(st.cam, st.rules, st.mode, agent, task, jnp.asarray(c2w), jnp.asarray(depth_p))
        if t == steps:
            step_s[t] = time.perf_counter() - t0
            break
        key, k_act = jax.random.split(key)
        t_dec = time.perf_counter()
        agent, action, gain = _decide(s, agent, queue, moves, k_act)
        plan_s[t] = time.perf_counter() - t_dec
        actions[t], gains[t] = action, gain
        if action != NO_ACTION:
            pose, refused[t] = _execute(scene, space, agent.pose, action, s.margin, moves)
            agent = agent.replace(pose=pose)
            if refused[t]:
                queue.clear()  # replan at once
        step_s[t] = time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
            bar.set_postfix(coverage=f"{coverage[t]:.3f}")
    if bar is not None:
        bar.update(1)
        bar.close()

    ep = Episode(scene=scene.name, policy=policy, seed=seed, start=k_start, steps=steps, coverage=coverage,
                 auc=auc_of(coverage), final_coverage=float(coverage[-1]), c2w=c2w_hist, actions=actions,
                 gains=gains, refused=refused, refusals=int(refused.sum()), step_s=step_s, plan_s=plan_s,
                 wall_s=time.perf_counter() - t_wall, compile_s=float(plan_s[0]), config=cfg.to_dict(),
                 preset=preset if config is None else "custom", rules=rules_name(cfg), checkpoint=s.checkpoint,
                 points=np.concatenate(points))
    if keep_frames:
        ep.frames = frames
    return ep
