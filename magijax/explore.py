"""The closed perception-planning-action loop of the paper (one episode).

Each step t = 0 .. steps:
1. capture exact depth at the current pose (`sensor.capture_depth`): once at the sensor resolution for the
   coverage metric, once at the planning resolution for the map;
2. back-project and update coverage (`metrics.CoverageTracker`) and the reconstruction;
3. update the on-device map (`occupancy.mapping.update_map`: surface buffer, camera history, carving of the
   proxies) and mark the Gaussians observed from the visited pose (`gain.mark_observed`, against the depth
   rendered from the Gaussians the planner saw, as the authors do, and against the real depth);
4. (t < steps) choose the next move with the policy: the beam-search policies call the jitted `plan_step`
   every N_f steps (occupancy refresh -> Gaussian opacities -> beam search) and execute its first N_f moves;
5. execute it. The simulator refuses a move whose segment meets the true mesh (`sensor.segment_hits_mesh`,
   with a margin of half the ground clearance): the agent stays, the step still counts, the refusal is
   counted, and a beam-search policy replans at once. Refused moves are invalid for every policy from then
   on, and moves the agent flew are valid from then on whatever the imagined map predicts beside them.

``coverage[t]`` is the coverage after the capture at step t, so an episode of ``steps`` moves has ``steps + 1``
values and its AUC (`metrics.auc`) is the trapezoid over them divided by ``steps``.

Everything on device (map update, occupancy, planning, random and frontier moves) is jitted once per
episode configuration; host work is the sensor, the coverage metric and bookkeeping.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from .actions import empty_moves, known_move, scene_action_space
from .camera import Camera
from .gain import mark_observed, visibility
from .gaussians import Gaussians, radii_from_knn, sample_proxies
from .metrics import CoverageTracker, auc as auc_of
from .occupancy.backends import load_backend
from .occupancy.mapping import MapState, init_map, update_map
from .occupancy.train import make_online_train_step
from .planner import PlannerConfig, PlanState, make_plan_step, refresh_occupancy
from .policies import NO_ACTION, check_policy, frontier_action, proxy_neighbours, random_action
from .scene import Scene, load_scene
from .splat import DEFAULT_MODE, render
from .sensor import DEFAULT_MAX_RANGE_FRACTION, backproject, capture_depth, segment_hits_mesh

OCCUPANCY_BACKENDS = ("learned", "carving", "oracle")
REFUSED_MEMORY = 256  # refused moves remembered per episode (a ring)
FLOWN_MEMORY = 256  # distinct flown moves remembered per episode (a ring)


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Settings of one episode; the presets are `PRESETS`. Lengths are scale-free where possible.

    Attributes:
      plan_height, plan_width: planning image (the renderer's size).
      sensor_height, sensor_width: the depth camera used for the coverage metric.
      fov_y_deg: vertical field of view of both.
      n_proxies: Imagined Gaussians (proxy points sampled in the scene box).
      n_beams, horizon, replan_every: N_b, N_d, N_f of the beam search (greedy forces 1, 1, 1).
      occupancy: "learned", "carving" or "oracle".
      tolerance_radii: mark_observed / carving tolerance, in median proxy radii.
      safety_radii: planner collision radius, in median proxy radii.
      surface_capacity, points_per_view: the map's surface buffer.
      n_samples: true-surface samples of the coverage metric.
      mode: renderer mode (None = `render`'s default).
      online_lr: AdamW learning rate of the one online step per planning step on carving labels (learned
        occupancy only; 0 disables online training).  online_samples: labelled proxies per online step.
      occupancy_budget: proxies whose occupancy is recomputed per step (None: all; see
        `planner.refresh_occupancy`).
      fade_seen_through: after each real view, multiply every Gaussian's novelty by ``1 - visibility``
        (`gain.visibility`: the share of its footprint the imagined view let through). Without it the
        Gaussians behind a semi-transparent imagined surface keep feeding the gain of the same poses
        although they can never be marked (they sit behind the median depth), and the agent can loop
        between two poses (docs/exploration.md).
      plan_fade: the beam search applies the same fade to each beam's novelty (`PlannerConfig.fade`).
      trust_carving: proxies carved free (and never seen as surface) are not obstacles nor Gaussians,
        whatever the occupancy model predicts (`PlannerConfig.trust_carving`). Without it the learned
        model's phantom occupancy in space the camera has seen through can cage the agent: every move
        blocked by imagined obstacles (docs/exploration.md).
      discount: gamma of the beam search (`PlannerConfig.discount`): look-ahead step t's gain counts
        gamma^t; 1 is the paper's plain sum.
      unseen_opacity: opacity of the never-seen proxies, a thin fog that is never an obstacle
        (`PlannerConfig.unseen_opacity`), so a move's gain counts the never-seen space it would look into.
        0 is the authors' rule (never-seen proxies are not Gaussians); then the imagined map holds only what
        the views covered, a 10-step plan is worth little more than its first 2-3 moves and magician starts
        slowly (docs/exploration.md).
      fog: "unseen" (the fog over never-seen proxies only) or "unknown" (also over seen proxies with no
        carving evidence that the model does not call occupied: space every view had behind a surface);
        `PlannerConfig.fog`.
    """

    plan_height: int = 64
    plan_width: int = 112
    sensor_height: int = 128
    sensor_width: int = 228
    fov_y_deg: float = 60.0
    n_proxies: int = 20_000
    n_beams: int = 10
    horizon: int = 10
    replan_every: int = 1
    occupancy: str = "learned"
    tolerance_radii: float = 2.0
    safety_radii: float = 2.0
    surface_capacity: int = 16_384
    points_per_view: int = 512
    n_samples: int = 100_000
    mode: str | None = None
    online_lr: float = 1e-4
    online_samples: int = 512
    occupancy_budget: int | None = None
    fade_seen_through: bool = True
    plan_fade: bool = False
    discount: float = 1.0
    trust_carving: bool = True
    unseen_opacity: float = 0.15
    fog: str = "unknown"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    "cpu": ExploreConfig(occupancy_budget=2048),
    "paper": ExploreConfig(plan_height=256, plan_width=456, sensor_height=256, sensor_width=456,
                           n_proxies=800_000, surface_capacity=65_536, points_per_view=2048),
    # small sizes for tests and smoke runs
    "tiny": ExploreConfig(plan_height=24, plan_width=40, sensor_height=24, sensor_width=40, n_proxies=2_000,
                          n_beams=3, horizon=3, surface_capacity=2048, points_per_view=128, n_samples=5_000),
}


@dataclasses.dataclass
class Episode:
    """What one episode did.

    Attributes:
      coverage: ``[steps + 1]`` coverage after each capture.  auc, final_coverage: floats.
      c2w: ``[steps + 1, 4, 4]`` executed poses.  actions: ``[steps]`` int (-1 = none valid).
      gains: ``[steps]`` imagined gain of each executed move as planned (0 for random / frontier).
      refused: ``[steps]`` bool, the simulator refused the move.  refusals: their count.
      step_s, plan_s: ``[steps + 1]`` wall seconds of each whole step and of its decision.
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
    points: np.ndarray = dataclasses.field(repr=False, default=None)

    def metrics(self) -> dict:
        """The metrics.json content."""
        return {"scene": self.scene, "policy": self.policy, "seed": self.seed, "start": self.start,
                "steps": self.steps, "final_coverage": self.final_coverage, "auc": self.auc,
                "coverage": self.coverage.tolist(), "c2w": self.c2w.tolist(), "actions": self.actions.tolist(),
                "gains": self.gains.tolist(), "refusals": self.refusals, "refused": self.refused.tolist(),
                "wall_s": self.wall_s, "compile_s": self.compile_s, "plan_s": self.plan_s.tolist(),
                "step_s": self.step_s.tolist(), "config": self.config}


@struct.dataclass
class Agent:
    """On-device state of the agent: its map, its Imagined Gaussians and its pose."""

    map: MapState
    gaussians: Gaussians
    pose: Any
    target: jax.Array     # frontier policy: index of the proxy it heads for (-1 = none)
    abandoned: jax.Array  # frontier policy: [N] targets given up
    params: Any = None     # occupancy parameters (learned: the network, trained online; oracle: its labels)
    opt_state: Any = None  # online optimizer state


def _build(scene: Scene, cfg: ExploreConfig, policy: str, seed: int):
    """Everything static of an episode: cameras, space, proxies, jitted functions."""
    cam_plan = Camera.from_fov(cfg.plan_height, cfg.plan_width, cfg.fov_y_deg)
    cam_sensor = Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    space = scene_action_space(scene)
    proxies = sample_proxies(scene.scene_box[0], scene.scene_box[1], cfg.n_proxies, seed=seed)
    radii = radii_from_knn(proxies)
    unit = float(np.median(radii))
    tolerance = cfg.tolerance_radii * unit
    safety = cfg.safety_radii * unit
    max_range = DEFAULT_MAX_RANGE_FRACTION * scene.scale
    d_th = scene.scale / 2.0
    nb, nh, nf = (1, 1, 1) if policy == "greedy" else (cfg.n_beams, cfg.horizon, cfg.replan_every)
    plan_cfg = PlannerConfig(cam=cam_plan, space=space, d_th=d_th, tolerance=tolerance, safety_radius=safety,
                             max_beams=nb, max_horizon=nh, mode=cfg.mode, fade=cfg.plan_fade,
                             discount=cfg.discount, trust_carving=cfg.trust_carving,
                             unseen_opacity=cfg.unseen_opacity, fog=cfg.fog)
    neighbours = jnp.asarray(proxy_neighbours(proxies))
    proxies_j = jnp.asarray(proxies)

    backend, params = load_backend(cfg.occupancy, scene=scene, proxies=proxies)
    online, opt_state = None, None
    if cfg.occupancy == "learned" and cfg.online_lr > 0:
        optimizer = optax.adamw(cfg.online_lr)
        online = make_online_train_step(backend.graphdef, backend.cfg, optimizer, n_samples=cfg.online_samples)
        opt_state = optimizer.init(params)
    plan_cfg = dataclasses.replace(plan_cfg, occupancy=backend, online_train=online,
                                   occupancy_budget=cfg.occupancy_budget)

    def plan_state(agent: Agent, refused, flown) -> PlanState:
        return PlanState.create(plan_cfg, agent.gaussians, agent.pose, refused=refused, flown=flown,
                                map=agent.map, params=agent.params, opt_state=agent.opt_state)

    def absorb(agent: Agent, st: PlanState) -> Agent:
        return agent.replace(gaussians=st.gaussians, map=st.map, params=st.params, opt_state=st.opt_state)

    @jax.jit
    def observe(agent: Agent, c2w, depth) -> Agent:
        m = update_map(agent.map, cam_plan, c2w, depth, proxies_j, tolerance, max_range)
        g = agent.gaussians
        # The authors mark Gaussians against the depth rendered from the visited pose, with the opacities the
        # planner used to choose it, so an imagined gain is consumed once it is collected; the real depth
        # also marks what the sensor saw in front of or on the true surface.
        rendered = render(g, cam_plan, c2w, mode=cfg.mode or DEFAULT_MODE)
        nov = mark_observed(g, cam_plan, c2w, rendered.depth, tolerance)
        nov = mark_observed(g.replace(novelty=nov), cam_plan, c2w, depth, tolerance)
        if cfg.fade_seen_through:
            # what the view looked through fades: novelty *= 1 - visibility (see ExploreConfig)
            nov = nov * (1.0 - visibility(g, cam_plan, c2w, mode=cfg.mode or DEFAULT_MODE))
        return agent.replace(map=m, gaussians=g.replace(novelty=nov))

    plan_step = make_plan_step(plan_cfg)

    @jax.jit
    def plan(agent: Agent, refused, flown, key):
        st, p = plan_step(plan_state(agent, refused, flown), key)
        return absorb(agent, st), p

    @jax.jit
    def act(agent: Agent, refused, flown, key):
        k_occ, k_act = jax.random.split(key)
        agent = absorb(agent, refresh_occupancy(plan_cfg, plan_state(agent, refused, flown), k_occ))
        g = agent.gaussians
        if policy == "random":
            a = random_action(space, agent.pose, g, safety, k_act, refused=refused, flown=flown)
        else:
            a, target, abandoned = frontier_action(space, agent.pose, g, safety, proxies_j, agent.map.n_free,
                                                   agent.map.n_surface, neighbours, agent.target,
                                                   agent.abandoned, k_act, refused=refused, flown=flown)
            agent = agent.replace(target=target, abandoned=abandoned)
        return agent, a

    agent = Agent(map=init_map(cfg.surface_capacity, 1024, cfg.n_proxies, scene.scene_box,
                               points_per_view=cfg.points_per_view, seed=seed),
                  gaussians=Gaussians.from_proxies(proxies, np.full(len(proxies), 0.5, np.float32), radii=radii),
                  pose=None, target=jnp.int32(-1), abandoned=jnp.zeros(cfg.n_proxies, bool), params=params,
                  opt_state=opt_state)
    return dict(cam_plan=cam_plan, cam_sensor=cam_sensor, space=space, agent=agent, observe=observe,
                plan=plan, act=act, n_f=nf, margin=0.5 * scene.ground_clearance)


def explore(scene: Scene | str, policy: str = "magician", steps: int = 100, seed: int = 0, *,
            start: int | None = None, preset: str = "cpu", config: ExploreConfig | None = None,
            n_beams: int | None = None, horizon: int | None = None, replan_every: int | None = None,
            occupancy: str | None = None, progress: bool = False, keep_frames: bool = False,
            **overrides) -> Episode:
    """Run one episode and return its `Episode`.

    Args:
      scene: a `Scene` or anything `load_scene` accepts.
      policy: "magician", "greedy", "random" or "frontier".
      steps: moves (the episode captures ``steps + 1`` views).
      seed: seeds proxies, the map's subsampling, random moves; the start pose is ``start`` or
        ``seed % len(scene.start_indices)``.
      preset: "cpu" (default), "paper" or "tiny"; ``config`` replaces it; n_beams, horizon, replan_every,
        occupancy and further ``ExploreConfig`` fields given as keywords override it.
      progress: show a progress bar.  keep_frames: keep shaded RGB + depth of the sensor in ``ep.frames``.
    """
    check_policy(policy)
    if isinstance(scene, (str, Path)):
        scene = load_scene(scene)
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if config is None:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        config = PRESETS[preset]
    for k, v in (("n_beams", n_beams), ("horizon", horizon), ("replan_every", replan_every),
                 ("occupancy", occupancy)):
        if v is not None:
            overrides[k] = v
    unknown = set(overrides) - {f.name for f in dataclasses.fields(ExploreConfig)}
    if unknown:
        raise ValueError(f"unknown explore settings {sorted(unknown)}")
    cfg = dataclasses.replace(config, **overrides)
    if cfg.occupancy not in OCCUPANCY_BACKENDS:
        raise ValueError(f"unknown occupancy backend {cfg.occupancy!r}; choose one of {OCCUPANCY_BACKENDS}")
    steps, seed = int(steps), int(seed)
    k_start = seed % len(scene.start_indices) if start is None else int(start)
    if not 0 <= k_start < len(scene.start_indices):
        raise ValueError(f"start must lie in [0, {len(scene.start_indices)}), got {start}")

    t_wall = time.perf_counter()
    b = _build(scene, cfg, policy, seed)
    space, observe, plan_fn, act_fn = b["space"], b["observe"], b["plan"], b["act"]
    agent = b["agent"].replace(pose=space.state(scene.start_indices[k_start]))
    tracker = CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=seed)
    key = jax.random.PRNGKey(seed)

    coverage = np.zeros(steps + 1)
    c2w_hist = np.zeros((steps + 1, 4, 4), np.float32)
    actions = np.full(steps, NO_ACTION, np.int64)
    gains = np.zeros(steps, np.float32)
    refused = np.zeros(steps, bool)
    step_s = np.zeros(steps + 1)
    plan_s = np.zeros(steps + 1)
    points, frames = [], []
    queue: list[tuple[int, float]] = []  # planned (action, gain) still to execute
    refused_mem = empty_moves(REFUSED_MEMORY)  # moves the simulator refused (a ring), never tried again
    flown_mem = empty_moves(FLOWN_MEMORY)  # moves the agent flew (a ring): it may always fly them again
    n_flown = 0
    compile_s = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps + 1, desc=f"{scene.name} {policy}", unit="step")

    for t in range(steps + 1):
        t0 = time.perf_counter()
        c2w = np.asarray(space.c2w(agent.pose))
        c2w_hist[t] = c2w
        if keep_frames:
            depth_s, rgb = capture_depth(scene, b["cam_sensor"], c2w, return_rgb=True)
            frames.append((rgb, depth_s))
        else:
            depth_s = capture_depth(scene, b["cam_sensor"], c2w)
        pts = backproject(b["cam_sensor"], c2w, depth_s)
        points.append(pts)
        coverage[t] = tracker.update(pts)
        depth_p = capture_depth(scene, b["cam_plan"], c2w)
        agent = observe(agent, jnp.asarray(c2w), jnp.asarray(depth_p))
        if t == steps:
            step_s[t] = time.perf_counter() - t0
            break
        key, k_act = jax.random.split(key)
        t_dec = time.perf_counter()
        if policy in ("magician", "greedy"):
            if not queue:
                agent, p = plan_fn(agent, jnp.asarray(refused_mem), jnp.asarray(flown_mem), k_act)
                n = int(p.n_steps)
                acts, gs = np.asarray(p.actions), np.asarray(p.gains)
                queue = [(int(acts[i]), float(gs[i])) for i in range(min(n, b["n_f"]))]
            action, gain = queue.pop(0) if queue else (NO_ACTION, 0.0)
        else:
            agent, a = act_fn(agent, jnp.asarray(refused_mem), jnp.asarray(flown_mem), k_act)
            action, gain = int(a), 0.0
        jax.block_until_ready(agent)
        plan_s[t] = time.perf_counter() - t_dec
        if t == 0:
            compile_s = plan_s[t]
        actions[t], gains[t] = action, gain
        if action != NO_ACTION:
            nxt, ok = space.step(agent.pose, action)
            p0, p1 = np.asarray(space.position(agent.pose)), np.asarray(space.position(nxt))
            if bool(ok) and not segment_hits_mesh(scene, p0, p1, b["margin"]):
                agent = agent.replace(pose=nxt)
                if np.any(p0 != p1) and not bool(known_move(p0, p1, jnp.asarray(flown_mem))):
                    # the agent has been along it, so it can always come back, whatever the imagined map
                    # comes to predict there later (surfaces seen beside a narrow passage)
                    flown_mem[n_flown % FLOWN_MEMORY] = (p0, p1)
                    n_flown += 1
            else:
                # the agent bumped: it stays, remembers the move (both ways) as impossible, and replans
                refused[t] = True
                refused_mem[int(refused.sum() - 1) % REFUSED_MEMORY] = (p0, p1)
                queue = []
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
                 wall_s=time.perf_counter() - t_wall, compile_s=compile_s, config=cfg.to_dict(),
                 points=np.concatenate(points))
    if keep_frames:
        ep.frames = frames
    return ep
