"""The imagined map: what the agent believes about the scene, as Imagined Gaussians (the paper, "Imagined
Gaussians"; the pipeline map -> occupancy -> Gaussians).

Two pure functions, both inside the episode's compiled programs:

- `observe`: a real view arrives. The map (`occupancy.update_map`: surface buffer, camera history, carving
  counts) takes the sensor's depth, and the Gaussians seen from the pose lose their novelty
  (`gain.mark_observed`): against the median depth rendered from the Gaussians the planner used (the
  authors' rule, so an imagined gain is consumed once collected), and with ``mark_sensor_depth`` also
  against the sensor's depth. With ``fade_seen_through`` every Gaussian's novelty is also multiplied by
  ``1 - visibility`` of the view (`gain.observe_view`, from the same single render): what the view looked
  through fades. With ``keep_hidden`` the Gaussians the sensor could not have seen (behind the sensed
  surface, `gain.hidden_from`) keep their novelty whatever the render says. With ``surface_gaussians = M``
  the render also draws M opaque, never-novel Gaussians at seen surface points (`with_surface`), as does
  every render of the beam search.
- `refresh`: the map becomes opacities. (a) With online training, one optimizer step of the learned model
  on the map's carving labels. (b) The occupancy backend is queried and ``opacity = occupancy`` where it
  exceeds `gaussians.OCCUPIED` (0.5), else 0 (`gaussians.opacity_from_occupancy`). Proxies never inside a
  view frustum (``map.seen_at == 0``) have no occupancy: they stay at 0.5, not Gaussians (the authors'
  code), unless the backend ``answers_unseen`` (``oracle_everywhere``, the perfect-imagination bound). With a ``budget`` only that many proxies are queried per step: those seen since their last query
  first (stalest first), then the stalest others; the rest keep their opacity. (c) With ``trust_carving``
  the proxies carved free and never seen as surface get opacity 0, whatever the backend predicts. (d) With
  ``fog = a > 0`` every proxy with no carving evidence (never carved free, never seen as surface: never
  seen, or always behind a surface) gets opacity at least ``a`` (a fog, never an obstacle: ``a <= 0.5``), so
  a move's gain counts the unknown space it would reveal; seen proxies not yet queried get 0. With
  ``unknown_from_model`` False they get exactly ``a``: the backend's answer counts only where the map has
  carving evidence.

`ImagineConfig` holds these rules; `AUTHORS` is the paper's map and novelty rules exactly (no fog, no
trust_carving, no fading, marking against the rendered depth only). Every policy sees the same imagined
map: the beam-search policies refresh it inside their planning step (`policies.make_plan_step`), random
and frontier before choosing their move.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from .camera import Camera
from .gain import hidden_from, mark_observed, observe_view
from .gaussians import OCCUPIED, Gaussians, opacity_from_occupancy
from .occupancy.backends import OccupancyBackend
from .occupancy.mapping import MapState, carving_evidence, update_map
from .occupancy.train import make_online_train_step
from .splat import DEFAULT_MODE, render


@dataclasses.dataclass(frozen=True)
class ImagineConfig:
    """Static rules of the imagined map (hashable: a static argument of the compiled programs).

    Attributes:
      backend: an `occupancy.OccupancyBackend` (None: opacities stay as they are; `refresh` is the identity).
      online_lr: AdamW learning rate of the one online training step per refresh (learned backend; 0: none).
      online_samples: labelled proxies per online step.
      online_parts: the online step's samples go through in this many equal parts, whose gradients are
        added in order (`occupancy.train.make_online_train_step`); an episode alone on several host devices
        shares the parts out among them. The parts, not the devices, fix the arithmetic.
      budget: proxies whose occupancy is recomputed per refresh (None: all).
      trust_carving: carved-free proxies never seen as surface get opacity 0.
      fog: opacity in [0, 0.5] of the proxies with no carving evidence (0: none).
      unknown_from_model: with a fog, the backend's answer still counts for the proxies with no carving
        evidence (their opacity is the larger of the two); False: they get the fog alone.
      fade_seen_through: `observe` multiplies novelty by ``1 - visibility`` of each real view.
      mark_sensor_depth: `observe` also marks against the sensor's depth, not only the rendered one.
      keep_hidden: `observe` takes no novelty from the Gaussians the sensor could not have seen (behind the
        sensed surface at their pixel, `gain.hidden_from`), whatever the rendered depth and visibility say.
      surface_gaussians: M > 0: every render of `observe` and of the beam search also draws M Gaussians at
        points of the map's surface buffer (`with_surface`: opaque, novelty 0, the proxies' median radius),
        so what the sensor has seen occludes what lies behind it (0: none).
      surface_obstacles: every point of the map's surface buffer is an obstacle to the moves of the search
        and of the random and frontier policies
        (`surface_obstacles`; the surface Gaussians are a strided subset of it, sparser than the safety
        radius on large maps), so a move may not pass within the safety radius of any surface seen.
      along_moves: K > 0: before each decision the learned occupancy model is asked at K points evenly
        along every move of the current pose (`policies.occupied_along`), and a move through a point it
        calls occupied is not taken (flown moves excepted; other backends: no test). 0: none.
    """

    backend: OccupancyBackend | None = None
    online_lr: float = 0.0
    online_samples: int = 512
    online_parts: int = 2
    budget: int | None = None
    trust_carving: bool = True
    fog: float = 0.15
    unknown_from_model: bool = True
    fade_seen_through: bool = True
    mark_sensor_depth: bool = True
    keep_hidden: bool = False
    surface_gaussians: int = 0
    surface_obstacles: bool = False
    along_moves: int = 0

    def __post_init__(self):
        check_rules(self.fog, self.budget, self.online_lr, self.online_samples)
        if int(self.along_moves) < 0:
            raise ValueError(f"along_moves must be >= 0, got {self.along_moves}")
        if int(self.online_parts) < 1:
            raise ValueError(f"online_parts must be >= 1, got {self.online_parts}")
        if int(self.surface_gaussians) < 0:
            raise ValueError(f"surface_gaussians must be >= 0, got {self.surface_gaussians}")
        if self.online_lr > 0 and getattr(self.backend, "name", None) != "learned":
            raise ValueError("online training (online_lr > 0) needs the learned occupancy backend")


def check_rules(fog, budget, online_lr, online_samples) -> None:
    """The ranges of the imagined map's numeric rules (`ImagineConfig`; `config.ExploreConfig` checks its
    fields with this too): ValueError naming the setting."""
    if not 0.0 <= float(fog) <= OCCUPIED:
        raise ValueError(f"fog must lie in [0, {OCCUPIED}] (above it the fog would be an obstacle), got {fog}")
    if budget is not None and int(budget) < 1:
        raise ValueError(f"occupancy_budget must be >= 1 or None (all), got {budget}")
    if not (math.isfinite(float(online_lr)) and online_lr >= 0):
        raise ValueError(f"online_lr must be a finite number >= 0, got {online_lr}")
    if int(online_samples) < 1:
        raise ValueError(f"online_samples must be >= 1, got {online_samples}")


# The paper's own map and novelty rules (authors' code): what `ImagineConfig` turns off to match them.
AUTHORS = dict(trust_carving=False, fog=0.0, unknown_from_model=True, fade_seen_through=False,
               mark_sensor_depth=False, keep_hidden=False, surface_gaussians=0, surface_obstacles=False,
               along_moves=0)


@struct.dataclass
class Belief:
    """The non-Gaussian part of the imagined map, on device.

    Attributes:
      map: `occupancy.MapState` (surface buffer, camera history, carving counts, seen_at / queried_at).
      params: occupancy parameters (learned: the network, trained online; oracle: its labels; carving: None).
      opt_state: the online optimizer's state (None without online training).
      loss: float32, the last online training loss (0 without training).
    """

    map: MapState
    params: Any = None
    opt_state: Any = None
    loss: jax.Array = None


def optimizer(cfg: ImagineConfig) -> optax.GradientTransformation:
    """The online optimizer (AdamW at ``cfg.online_lr``)."""
    return optax.adamw(cfg.online_lr)


def init_belief(cfg: ImagineConfig, map_state: MapState, params=None) -> Belief:
    """A `Belief` with the online optimizer's state initialised when ``cfg`` trains online."""
    opt_state = optimizer(cfg).init(params) if cfg.online_lr > 0 else None
    return Belief(map=map_state, params=params, opt_state=opt_state, loss=jnp.float32(0.0))


def observe(cfg: ImagineConfig, g: Gaussians, belief: Belief, cam: Camera, c2w, depth, tolerance, max_range,
            mode: str | None = None) -> tuple[Gaussians, Belief]:
    """A real view: the map takes the sensor's ``depth [H, W]`` at ``c2w [4, 4]`` and the Gaussians lose
    the novelty the view observed (module docstring). The map's carving points are the Gaussians' means;
    ``tolerance`` and ``max_range`` are metres. One render of the Gaussians."""
    mode = mode or DEFAULT_MODE
    m = update_map(belief.map, cam, c2w, depth, g.means, tolerance, max_range)
    n = g.means.shape[0]
    drawn = with_surface(cfg, g, m)  # this view's own surface occludes too
    if cfg.fade_seen_through:
        rendered, vis = observe_view(drawn, cam, c2w, mode=mode)
        vis = vis[:n]
    else:
        rendered, vis = render(drawn, cam, c2w, mode=mode), None
    nov = mark_observed(g, cam, c2w, rendered.depth, tolerance)  # per Gaussian: the proxies' rows of `drawn`'s
    if cfg.mark_sensor_depth:
        nov = mark_observed(g.replace(novelty=nov), cam, c2w, depth, tolerance)
    if vis is not None:
        nov = nov * (1.0 - vis)
    if cfg.keep_hidden:
        nov = jnp.where(hidden_from(g, cam, c2w, depth, tolerance, max_range), g.novelty, nov)
    return g.replace(novelty=nov), belief.replace(map=m)


def with_surface(cfg: ImagineConfig, g: Gaussians, m: MapState) -> Gaussians:
    """The Gaussians a render draws: ``g`` (the proxies' ``[N]``) followed by ``cfg.surface_gaussians`` = M
    Gaussians at evenly strided slots of the map's surface buffer (a uniform sample of every surface point seen:
    the buffer is a reservoir), opacity 1 (0 for unused slots), novelty 0, radius the proxies' median.
    Their novelty stays 0, so they add no gain; they occlude what the sensor saw behind them and are obstacles
    to the search. ``g`` itself when M = 0. Slice ``[:N]`` to get back to the proxies."""
    k = int(cfg.surface_gaussians)
    if k == 0:
        return g
    cap = m.points.shape[0]
    slots = (jnp.arange(k) * cap) // k
    used = slots < jnp.minimum(m.point_count, cap)
    radius = jnp.median(g.radii)
    extra = Gaussians(means=m.points[slots], radii=jnp.full((k,), radius, g.radii.dtype),
                      opacity=jnp.where(used, 1.0, 0.0).astype(g.opacity.dtype),
                      novelty=jnp.zeros((k,), g.novelty.dtype))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), g, extra)


def surface_obstacles(cfg: ImagineConfig, m: MapState) -> jax.Array | None:
    """``[C, 3]`` the map's surface buffer as obstacle points of the search (`actions.legal_moves`), unused
    slots NaN; None without ``cfg.surface_obstacles``."""
    if not cfg.surface_obstacles:
        return None
    return jnp.where(m.valid[:, None], m.points, jnp.nan)


def refresh(cfg: ImagineConfig, g: Gaussians, belief: Belief, key) -> tuple[Gaussians, Belief]:
    """The map becomes opacities (module docstring): the Gaussians with new opacities and the belief with
    the updated parameters, optimizer state, loss and ``map.queried_at``. Pure and jit-able."""
    params, opt_state, loss = belief.params, belief.opt_state, jnp.float32(0.0)
    m = belief.map
    if cfg.backend is None:
        return g, belief
    if cfg.online_lr > 0:
        step = make_online_train_step(cfg.backend.graphdef, cfg.backend.cfg, optimizer(cfg),
                                      n_samples=cfg.online_samples, parts=cfg.online_parts,
                                      axis=cfg.backend.share_axis)
        params, opt_state, loss = step(params, opt_state, m, g.means, key)
    n = g.means.shape[0]
    seen = m.seen_at > 0
    if cfg.backend.answers_unseen:  # the perfect-imagination bound: the answer holds for unseen space too
        seen = jnp.ones_like(seen)
    budget = n if cfg.budget is None else min(int(cfg.budget), n)
    if budget == n:
        prob = jnp.where(seen, cfg.backend.query(params, m, g.means), OCCUPIED)  # never seen: exactly 0.5
        g = g.with_occupancy(prob)
        m = m.replace(queried_at=jnp.where(seen, m.camera_count, m.queried_at))
    else:
        age = (m.camera_count - m.queried_at).astype(jnp.float32)
        due = m.seen_at > m.queried_at
        # due proxies first (stalest first), then the other seen ones (stalest first), never-seen last
        score = jnp.where(seen, age + jnp.where(due, 1e6, 0.0), -1.0)
        _, rows = jax.lax.top_k(score, budget)
        prob = jnp.where(seen[rows], cfg.backend.query_rows(params, m, g.means, rows), OCCUPIED)
        g = g.replace(opacity=g.opacity.at[rows].set(opacity_from_occupancy(prob)))
        m = m.replace(queried_at=m.queried_at.at[rows].set(jnp.where(seen[rows], m.camera_count,
                                                                    m.queried_at[rows])))
    free, _, unknown = carving_evidence(m.n_free, m.n_surface)
    if cfg.trust_carving:  # what the sensor saw through is empty, whatever the backend says
        g = g.replace(opacity=jnp.where(free, 0.0, g.opacity))
    if cfg.fog:  # seen but not yet queried: no Gaussian; unknown space: at least the fog
        a = jnp.float32(cfg.fog)
        op = jnp.where(seen, jnp.where(m.queried_at > 0, g.opacity, 0.0), a)
        g = g.replace(opacity=jnp.where(unknown, jnp.maximum(op, a) if cfg.unknown_from_model else a, op))
    return g, belief.replace(map=m, params=params, opt_state=opt_state, loss=loss)
