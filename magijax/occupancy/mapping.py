"""The agent's map: a fixed-capacity surface buffer, the camera history and per-proxy carving counts.

`MapState` is a pytree with static shapes, so one compiled planning step serves a whole episode.
`init_map` / `update_map` are pure and jit-able.

Surface buffer (``points [C, 3]``, world metres): each `update_map` draws ``points_per_view`` pixels at random
among the valid ones (depth > 0) of the new depth map and back-projects them. ``point_count`` counts every
valid point ever offered. Until the buffer is full, point n goes to slot n. When it is full the buffer is a
*reservoir sample* (Vitter's algorithm R): point n replaces a uniformly drawn slot with probability C / (n + 1),
so the buffer always holds a uniform random sample of everything observed (early surfaces are not
forgotten, unlike a ring buffer, which would let the planner see through walls it saw long ago). Two new
points of one view drawing the same slot: one of them is kept (XLA scatter order).

Camera history (``cameras [K, 3]``, camera centres): a ring; when more than K views have been taken the oldest
centre is overwritten. Size K for the episode (K >= steps keeps them all).

Carving (per proxy, ``n_free`` / ``n_surface`` int32 counts over views): proxy x, projected to its nearest pixel
p of a new view (in front of the camera, inside the image), with camera z-depth z and observed depth d(p):
- free when d > 0 and z < d - tolerance (the ray passed through it), or when d = 0 (nothing within the sensor
  range) and z < max_range (only if ``max_range`` is given: the sensor's range, 3 S for `capture_depth`);
- surface when d > 0 and |z - d| <= tolerance;
- otherwise (behind the surface, outside the frustum) no evidence.
`carving_probability` turns the counts into the `carving` backend's occupancy (observed surface 1, carved
free 0, unknown 0.5).

Randomness (pixel choice, reservoir slots) comes from ``key``; by default ``fold_in(PRNGKey(seed), n_views)``
with the map's ``seed``, so a map is a deterministic function of its inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ..camera import Camera, depth_to_points, nearest_pixel
from . import features as F


@struct.dataclass
class MapState:
    """What the agent knows (all arrays; ``points_per_view`` is static).

    Attributes:
      points: ``[C, 3]`` surface buffer, world metres; slots ``>= min(point_count, C)`` are unused.
      point_count: int32, valid points offered so far (may exceed C).
      cameras: ``[K, 3]`` past camera centres (ring).  camera_count: int32 views so far.
      n_free, n_surface: ``[N]`` int32 carving counts of the proxies.
      seen_at: ``[N]`` int32, the view count just after the last view whose frustum (within the sensor range)
        held the proxy, occluded or not; 0 = never seen. Never-seen proxies have no occupancy (the authors'
        code keeps them at exactly 0.5, so they never become Gaussians).
      queried_at: ``[N]`` int32, the view count when the proxy's occupancy was last computed (0 = never);
        `imagine.refresh` with an occupancy budget refreshes the proxies seen since first.
      centre: ``[3]`` and radius ``[]``: the scene-box frame of the occupancy model (`features.frame_from_box`).
      seed: int32, seed of the default keys (an array, so maps of every seed share one compiled program).
      points_per_view: static pixels drawn per view.
    """

    points: jax.Array
    point_count: jax.Array
    cameras: jax.Array
    camera_count: jax.Array
    n_free: jax.Array
    n_surface: jax.Array
    centre: jax.Array
    radius: jax.Array
    seen_at: jax.Array
    queried_at: jax.Array
    seed: jax.Array
    points_per_view: int = struct.field(pytree_node=False, default=512)

    @property
    def capacity(self) -> int:
        return self.points.shape[0]

    @property
    def valid(self) -> jax.Array:
        """``[C]`` bool: slots holding a point."""
        return jnp.arange(self.capacity) < jnp.minimum(self.point_count, self.capacity)

    @property
    def camera_valid(self) -> jax.Array:
        """``[K]`` bool: slots holding a camera centre."""
        k = self.cameras.shape[0]
        return jnp.arange(k) < jnp.minimum(self.camera_count, k)

    @property
    def n_proxies(self) -> int:
        return self.n_free.shape[0]


def init_map(capacity: int, history: int, n_proxies: int, scene_box, points_per_view: int = 512,
             seed: int = 0) -> MapState:
    """An empty map.

    Args:
      capacity: C, surface buffer slots.  history: K, camera slots.  n_proxies: N, carving counters.
      scene_box: ``[2, 3]`` min / max corners, metres; fixes the model's frame (centre, S / 2).
      points_per_view: pixels back-projected per view (static).  seed: seed of the default keys.
    """
    for v, what in ((capacity, "capacity"), (history, "history"), (points_per_view, "points_per_view")):
        if int(v) < 1:
            raise ValueError(f"{what} must be >= 1, got {v}")
    if int(n_proxies) < 0:
        raise ValueError(f"n_proxies must be >= 0, got {n_proxies}")
    centre, radius = F.frame_from_box(scene_box)
    return MapState(points=jnp.zeros((int(capacity), 3), jnp.float32), point_count=jnp.int32(0),
                    cameras=jnp.zeros((int(history), 3), jnp.float32), camera_count=jnp.int32(0),
                    n_free=jnp.zeros((int(n_proxies),), jnp.int32), n_surface=jnp.zeros((int(n_proxies),), jnp.int32),
                    centre=centre, radius=radius, seen_at=jnp.zeros((int(n_proxies),), jnp.int32),
                    queried_at=jnp.zeros((int(n_proxies),), jnp.int32), points_per_view=int(points_per_view),
                    seed=jnp.int32(int(seed)))


def carve(cam: Camera, c2w, depth, proxies, tolerance, max_range=None, return_seen: bool = False):
    """Carving evidence of one view: (free ``[N]`` bool, surface ``[N]`` bool); see the module docstring.
    With ``return_seen`` also ``seen [N]`` bool: inside the frustum (and nearer than ``max_range`` if given).

    Args:
      c2w: ``[4, 4]``; depth: ``[H, W]`` z-depth, 0 = no hit; proxies: ``[N, 3]`` world; tolerance: metres;
      max_range: metres or None (then pixels without depth carve nothing).
    """
    depth = jnp.asarray(depth, jnp.float32)
    i, j, z, inside = nearest_pixel(cam, c2w, proxies)
    d = depth[i, j]
    hit = d > 0
    free = inside & hit & (z < d - tolerance)
    if max_range is not None:
        free |= inside & ~hit & (z < max_range)
    surface = inside & hit & (jnp.abs(z - d) <= tolerance)
    if return_seen:
        seen = inside if max_range is None else inside & (z < max_range)
        return free, surface, seen
    return free, surface


def update_map(state: MapState, cam: Camera, c2w, depth, proxies, tolerance, max_range=None,
               key=None) -> MapState:
    """Add one observation: back-projected points, the camera centre, carving of the proxies.

    Args:
      state: the map.  cam: intrinsics of ``depth``.  c2w: ``[4, 4]`` pose.  depth: ``[H, W]`` z-depth
      (metres, 0 = no hit).  proxies: ``[N, 3]`` world points (the same set every call; N = state.n_proxies).
      tolerance: carving tolerance, metres.  max_range: sensor range in metres for carving through pixels
      without depth (None: they carve nothing).  key: PRNG key (default: derived from seed and view count).
    Returns the new state; pure and jit-able (``points_per_view`` is static through the state).
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    if key is None:
        key = jax.random.fold_in(jax.random.PRNGKey(state.seed), state.camera_count)
    k_pix, k_slot = jax.random.split(key)
    pts, valid = depth_to_points(cam, c2w, depth)
    n_pix = pts.shape[0]
    p = min(state.points_per_view, n_pix)
    # random valid pixels first: valid pixels score in [1, 2), invalid in [0, 1)
    score = jax.random.uniform(k_pix, (n_pix,)) + valid.astype(jnp.float32)
    _, pick = jax.lax.top_k(score, p)
    new_pts, new_valid = pts[pick], valid[pick]
    cap = state.capacity
    n = state.point_count + jnp.cumsum(new_valid.astype(jnp.int32)) - 1  # global index of each new point
    draw = jax.random.randint(k_slot, (p,), 0, jnp.maximum(n + 1, 1))  # reservoir: uniform in [0, n]
    slot = jnp.where(n < cap, n, jnp.where(draw < cap, draw, cap))
    slot = jnp.where(new_valid, slot, cap)  # cap = out of range: dropped
    points = state.points.at[slot].set(new_pts, mode="drop")
    k_hist = state.cameras.shape[0]
    cameras = state.cameras.at[state.camera_count % k_hist].set(c2w[:3, 3])
    n_free, n_surface, seen_at = state.n_free, state.n_surface, state.seen_at
    if state.n_proxies:
        free, surface, seen = carve(cam, c2w, depth, proxies, tolerance, max_range, return_seen=True)
        n_free = n_free + free.astype(jnp.int32)
        n_surface = n_surface + surface.astype(jnp.int32)
        seen_at = jnp.where(seen, state.camera_count + 1, seen_at)
    return state.replace(points=points, point_count=state.point_count + jnp.sum(new_valid, dtype=jnp.int32),
                         cameras=cameras, camera_count=state.camera_count + 1, n_free=n_free, n_surface=n_surface,
                         seen_at=seen_at)


CARVING_RULES = ("surface_wins", "free_wins")


def carving_evidence(n_free, n_surface, rule: str = "surface_wins") -> tuple[jax.Array, jax.Array, jax.Array]:
    """The carving classes of proxies from their counts: (free, surface, unknown), ``[N]`` bool each and
    mutually exclusive. Unknown: never carved free and never seen as surface. ``rule`` settles proxies with
    both kinds of evidence: ``surface_wins`` (any surface observation makes it surface; free evidence near
    a surface usually comes from grazing views) or ``free_wins``."""
    if rule not in CARVING_RULES:
        raise ValueError(f"unknown carving rule {rule!r}; choose one of {CARVING_RULES}")
    surf, free = jnp.asarray(n_surface) > 0, jnp.asarray(n_free) > 0
    if rule == "surface_wins":
        free = free & ~surf
    else:
        surf = surf & ~free
    return free, surf, ~(free | surf)


EVIDENCE_CLASSES = ("never_seen", "occluded", "carved_free", "surface")


def evidence_class(seen_at, n_free, n_surface, rule: str = "surface_wins") -> jax.Array:
    """``[N]`` int32 index into `EVIDENCE_CLASSES` of what the map knows of each proxy: 0 never inside a view
    frustum (``seen_at == 0``), 1 occluded (inside one, no carving evidence), 2 carved free, 3 seen as surface
    (`carving_evidence`'s classes, split by ``seen_at``)."""
    free, surf, _ = carving_evidence(n_free, n_surface, rule)
    seen = jnp.asarray(seen_at) > 0
    return jnp.where(~seen, 0, jnp.where(surf, 3, jnp.where(free, 2, 1))).astype(jnp.int32)


def carving_probability(n_free, n_surface, rule: str = "surface_wins") -> jax.Array:
    """``[N]`` occupancy from carving counts: observed surface 1, carved free 0, never observed 0.5
    (`carving_evidence` classes)."""
    free, surf, _ = carving_evidence(n_free, n_surface, rule)
    return jnp.where(surf, 1.0, jnp.where(free, 0.0, 0.5)).astype(jnp.float32)


def carving_labels(n_free, n_surface, rule: str = "surface_wins") -> tuple[jax.Array, jax.Array]:
    """Self-supervised (label ``[N]`` in {0, 1}, known ``[N]`` bool) from carving counts."""
    free, surf, unknown = carving_evidence(n_free, n_surface, rule)
    return surf.astype(jnp.float32), ~unknown


def proxy_evidence(state: MapState) -> jax.Array:
    """``[N, 2]`` float32 carving counts (n_free, n_surface) of the proxies: the learned model's evidence input."""
    return jnp.stack([state.n_free, state.n_surface], -1).astype(jnp.float32)


def model_inputs(state: MapState, queries):
    """The map and ``queries: [Q, 3]`` (world) in the model's scene-box frame: (points ``[C, 3]``, valid ``[C]``,
    cameras ``[K, 3]``, camera_valid ``[K]``, queries ``[Q, 3]``, hash_points ``[C, 3]``); point sampling hashes
    the stored world points, so the subsets do not depend on how the frame transform was compiled."""
    tf = lambda x: F.to_frame(x, state.centre, state.radius)  # noqa: E731
    return tf(state.points), state.valid, tf(state.cameras), state.camera_valid, tf(queries), state.points
