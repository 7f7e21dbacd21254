"""Long-horizon beam search over the coverage gain of Imagined Gaussians, as one compiled program.

MAGICIAN's planner (the paper, "Long-term planning") loops in Python over beams and candidates and renders
each view on its own. Here the whole search is one `jax.jit` program: `lax.scan` over the horizon,
`vmap` over beams x actions, per-beam novelty arrays in the scan carry, an exact lexicographic top-k over
all candidates, and back-pointers instead of copied paths. No Python loop over beams, actions or steps and
no host callback runs inside it.

Semantics (docs/planner.md). A beam is (pose, novelty ``[N]``, value). At the start one
beam is live (the current pose and novelty, value 0); the other ``n_beams - 1`` slots hold value -inf. At each
of ``horizon`` steps every beam b is expanded by every action a: successor pose, validity (`legal_moves`:
inside the camera box, legal, not brought within ``safety_radius`` of an imagined-occupied Gaussian),
gain ``coverage_gain(render(g with beam b's novelty, cam, c2w), d_th)``. A candidate's value is
``value_b + gain``, -inf when invalid or when beam b is dead. The ``n_beams`` best of all ``B x A``
candidates are kept, ties going to the lower flat index ``b * A + a``; each kept beam gets its parent's
novelty after `mark_observed` from its new pose, computed from the depth of the very render that gave its
gain. The plan is the best final beam.

Consequences (tested): ``n_beams = 1, horizon = 1`` is greedy next-best-view; ``n_beams >= A^(horizon-1)``
equals exhaustive search over all ``A^horizon`` action sequences.

Dead ends: a step at which no candidate is valid leaves the beams as they are (no move, gain 0); the plan
then holds the best valid prefix and ``Plan.n_steps`` counts its moves. When not even the first move is
valid, ``n_steps = 0``, ``valid = False`` and ``value = -inf`` (poses stay at the start, no NaN).

Run-time masking (batched ablations): ``n_beams`` and ``horizon`` may be traced ints not above the static
``max_beams`` / ``max_horizon``. Beam slots ``>= n_beams`` are set to -inf after every top-k and steps
``>= horizon`` are the no-op step above, so a masked run gives the plan of a run compiled with those sizes
(padded with ``NO_ACTION`` / zero gains / the last pose), and one compiled program can be `vmap`ped over a
grid of (N_b, N_d). On a CPU (with the default ``render_batch``) the masked plan is bit-identical.

Structure (mctx's search.py style): module-level functions over explicit state, each tested alone.
`Problem` holds what is fixed during one search (Gaussians, camera, space, thresholds, move memories,
run-time N_b / N_d); `BeamState` is the scan carry's beams and `ViewCache` the views rendered so far.
`expand` gives every beam's successors and their validity; `direct_gains` or `cache_lookup` /
`cache_insert` / `cached_gains` give their gains; `select` keeps the top-k (`top_candidates`) and updates
each kept beam's novelty; `hold` is a step with no valid candidate; `backtrack` follows the back-pointers;
`search` composes them in one `lax.scan`, and `beam_search` / `make_plan_step` validate and compile it.

Evaluation. Successors, validity, top-k, gathers and `mark_observed` are vmapped over beams x actions.
Views are rendered in a loop with a run-time trip count over the valid candidates only (none for dead
slots or illegal moves), ``render_batch`` views per iteration (one at a time on a CPU, where a vmapped
render costs more per view). With ``view_cache`` (default) a search renders each distinct pose once: the
gain is linear in novelty, so one forward pass of the renderer (`gain.gain_contribution`) gives
``contrib = d gain / d novelty [N]`` and the gain of that pose for any beam is ``<novelty_b, contrib>``;
the median depth for `mark_observed` is cached with it. Drone beams keep proposing the same poses (about
160-220 distinct poses among 690 valid candidates at N_b = N_d = 10), so this renders 3-4x fewer views.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .actions import NO_ACTION, ActionSpace, DroneGrid, DronePose, Wheeled, WheeledPose, legal_moves
from .camera import Camera
from .checks import check_gaussians
from .gain import coverage_gain, gain_contribution, mark_observed
from .share import axis_devices, share_out
from .splat import DEFAULT_MODE, render

__all__ = ["NO_ACTION", "Plan", "PlannerConfig", "PlanState", "ViewCache", "beam_search", "make_plan_step"]


@struct.dataclass
class Plan:
    """Result of `beam_search`. ``T`` = the (static, maximum) horizon, ``B`` = the (maximum) beam count.

    Best beam:
      actions: ``[T]`` int32 action indices; ``NO_ACTION`` (-1) after the last move.
      states: the space's pose states, leading ``[T]``: pose after each step (the last pose repeats after
        the last move; the start pose when there is no move).
      c2w: ``[T, 4, 4]`` camera-to-world of ``states``.
      gains: ``[T]`` coverage gain of each step (0 after the last move).
      value: scalar, sum of ``gains`` (-inf when no move was valid).
      n_steps: int32, number of moves in the plan (``horizon`` unless the search met a dead end).
      valid: bool, ``n_steps > 0``.
      n_views: int32, views the search rendered (a cost diagnostic).
    All final beams, best first (rows with ``beam_values == -inf`` are dead slots, not plans):
      beam_actions ``[B, T]``, beam_states (leading ``[B, T]``), beam_c2w ``[B, T, 4, 4]``,
      beam_gains ``[B, T]``, beam_values ``[B]``.
    cache: the `ViewCache` after the search when the plan step was given one to reuse (``plan_step(state,
      cache)``: pass it to the next call, donated); None otherwise.
    """

    actions: jax.Array
    states: Any
    c2w: jax.Array
    gains: jax.Array
    value: jax.Array
    n_steps: jax.Array
    valid: jax.Array
    n_views: jax.Array
    beam_actions: jax.Array
    beam_states: Any
    beam_c2w: jax.Array
    beam_gains: jax.Array
    beam_values: jax.Array
    cache: Any = None


# ------------------------------------------------------------------------------------------ search state


@struct.dataclass
class Problem:
    """What stays fixed during one search.

    Arrays: g (`Gaussians`, ``[N]``), cam, space, d_th / tolerance / safety_radius (float32 metres),
    first_ok ``[A]`` bool (moves allowed from the start pose), refused / flown ``[M, 2, 3]`` move memories
    (or None), blocking ``[N]`` bool (Gaussians that are obstacles whatever their opacity, or None),
    obstacles ``[K, 3]`` further obstacle points (NaN rows empty, or None), n_beams / horizon (int32,
    run-time N_b / N_d). Static: max_beams (beam slots, >= 2),
    n_out / t_out (the caller's static N_b / N_d maxima), per_batch (views per render-loop iteration),
    mode and render_options (the renderer's static settings), view_axis (a `jax.shard_map` axis the search
    runs replicated over, whose devices share out the renders: `map_compacted`; None: one device).
    """

    g: Any
    cam: Camera
    space: Any
    d_th: jax.Array
    tolerance: jax.Array
    safety_radius: jax.Array
    first_ok: jax.Array
    refused: jax.Array
    flown: jax.Array
    n_beams: jax.Array
    horizon: jax.Array
    blocking: jax.Array = None
    obstacles: jax.Array = None
    max_beams: int = struct.field(pytree_node=False, default=2)
    n_out: int = struct.field(pytree_node=False, default=1)
    t_out: int = struct.field(pytree_node=False, default=1)
    per_batch: int = struct.field(pytree_node=False, default=1)
    mode: str = struct.field(pytree_node=False, default=DEFAULT_MODE)
    render_options: tuple = struct.field(pytree_node=False, default=())
    view_axis: str | None = struct.field(pytree_node=False, default=None)

    @property
    def n_actions(self) -> int:
        return self.space.n_actions

    @property
    def n_cand(self) -> int:
        return self.max_beams * self.space.n_actions

    @property
    def hw(self) -> tuple[int, int]:
        return (self.cam.height, self.cam.width)


@struct.dataclass
class BeamState:
    """Scan carry: ``[B, ...]`` arrays, one row per beam slot."""

    pose: Any            # the space's pose states, leading [B]
    novelty: jax.Array   # [B, N] in [0, 1]
    value: jax.Array     # [B] sum of gains so far, -inf for a dead slot


@struct.dataclass
class ViewCache:
    """Views rendered so far in one search, ``C`` slots: what a pose contributes, whatever the novelty.

    The gain is linear in novelty, so ``gain(pose, n) = <n, contrib(pose)>`` with ``contrib = d gain / d n``
    (`gain.gain_contribution`). Geometry and opacity are fixed during a search, so a pose is rendered once
    per search however many beams or steps propose it; its median depth (for `mark_observed`) does not
    depend on novelty either.

    Only slots the search wrote reach the plan: lookups match keys below ``size`` only, and what is
    gathered from other slots (for invalid candidates and dead beams) is masked out. So a search may start
    from the cache of an earlier one with ``size`` set to 0 (`make_plan_step`'s ``cache``): the same plan,
    bit for bit, without allocating and zeroing ``C x (N + H W)`` floats per search. `ViewCache.create`
    makes one for a config.
    """

    keys: jax.Array      # [C, K] int32 bit patterns of the pose states
    contrib: jax.Array   # [C, N] d gain / d novelty
    depth: jax.Array     # [C, H, W] median depth
    size: jax.Array      # int32, slots in use

    @classmethod
    def create(cls, config: "PlannerConfig", gaussians, pose) -> "ViewCache":
        """An empty cache for `make_plan_step(config)` with these Gaussians (their count) and a pose of the
        config's space (its key size): ``C = A (1 + (max_horizon - 1) max_beams)`` slots."""
        return _empty_cache(_cache_slots(config.space.n_actions, config.max_beams, config.max_horizon),
                            _key_size(pose), gaussians.opacity.shape[-1], (config.cam.height, config.cam.width))


def _tree_take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def _with_novelty(g, novelty):
    return g.replace(novelty=novelty)


def pose_keys(poses, n: int) -> jax.Array:
    """``[n, K]`` int32: the bit patterns of every leaf of ``n`` pose states (exact equality test)."""
    cols = []
    for x in jax.tree_util.tree_leaves(poses):
        x = jnp.asarray(x).reshape(n, -1)
        if jnp.issubdtype(x.dtype, jnp.floating):
            x = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.int32)
        cols.append(x.astype(jnp.int32))
    return jnp.concatenate(cols, axis=1)


def _first_true(mask: jax.Array) -> jax.Array:
    """Index of the first True along the last axis (0 when none)."""
    return jnp.argmax(mask, axis=-1).astype(jnp.int32)


def init_beams(p: Problem, start, novelty) -> BeamState:
    """One live beam (the start pose, ``novelty [N]``, value 0); the other slots dead (-inf)."""
    slot = jnp.arange(p.max_beams, dtype=jnp.int32)
    pose0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (p.max_beams,) + jnp.shape(x)), start)
    novelty0 = jnp.broadcast_to(jnp.asarray(novelty, jnp.float32), (p.max_beams,) + jnp.shape(novelty))
    value0 = jnp.where(slot == 0, 0.0, -jnp.inf).astype(jnp.float32)
    return BeamState(pose=pose0, novelty=novelty0, value=value0)


def _cache_slots(n_actions: int, max_beams: int, max_horizon: int) -> int:
    """Room for every view a search can render: at most A views at step 0 and B x A at each later step."""
    return n_actions * (1 + (max_horizon - 1) * max_beams)


def _key_size(pose) -> int:
    return pose_keys(jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], pose), 1).shape[1]


def _empty_cache(cap: int, n_key: int, n: int, hw: tuple) -> ViewCache:
    return ViewCache(keys=jnp.zeros((cap, n_key), jnp.int32), contrib=jnp.zeros((cap, n), jnp.float32),
                     depth=jnp.zeros((cap,) + tuple(hw), jnp.float32), size=jnp.int32(0))


def init_cache(p: Problem, start, reuse: ViewCache | None = None) -> ViewCache:
    """An empty cache (`_cache_slots` slots); ``reuse``: an earlier search's cache of that shape, emptied
    (size 0) rather than a new zeroed one."""
    cap = _cache_slots(p.n_actions, p.n_out, p.t_out)
    make = lambda: _empty_cache(cap, _key_size(start), p.g.novelty.shape[-1], p.hw)  # noqa: E731
    if reuse is None:
        return make()
    want = jax.eval_shape(make)
    if not isinstance(reuse, ViewCache):
        raise ValueError(f"cache must be a ViewCache (ViewCache.create(config, gaussians, pose)), got "
                         f"{type(reuse).__name__}")
    got = {k: (tuple(getattr(reuse, k).shape), jnp.dtype(getattr(reuse, k).dtype).name)
           for k in ("keys", "contrib", "depth", "size")}
    need = {k: (tuple(getattr(want, k).shape), jnp.dtype(getattr(want, k).dtype).name) for k in got}
    if got != need:
        raise ValueError(f"cache shapes and dtypes {got} do not fit this search's {need} (ViewCache.create "
                         f"with the plan step's config, Gaussians and pose)")
    return reuse.replace(size=jnp.zeros_like(reuse.size))


# ------------------------------------------------------------------------------------------ search steps


def top_candidates(values: jax.Array, k: int) -> jax.Array:
    """Flat indices ``[k]`` of the ``k`` largest ``values [M]``, ties to the lower index, exactly.

    A two-key sort on (-value, index) rather than relying on `lax.top_k`'s tie order. NaN counts as -inf.
    (`lax.sort` also maps -0.0 to 0.0 before comparing, so signed zeros tie.)
    """
    v = jnp.where(jnp.isnan(values), -jnp.inf, values)
    idx = jnp.arange(v.shape[0], dtype=jnp.int32)
    _, order = jax.lax.sort((-v, idx), num_keys=2)
    return order[:k]


def expand(p: Problem, beams: BeamState, t) -> tuple[Any, jax.Array]:
    """Every beam's successors under every action, flattened to ``[B * A]`` (candidate ``b * A + a``), and
    their validity: a legal move (`actions.legal_moves`) from a live beam, and at step ``t = 0`` one the
    start pose allows (``p.first_ok``)."""
    nxt, ok = jax.vmap(lambda s: legal_moves(p.space, s, p.g, p.safety_radius, p.refused, p.flown,
                                             p.blocking, p.obstacles))(beams.pose)
    valid = ok & (beams.value > -jnp.inf)[:, None]
    if p.first_ok is not None:  # moves from the start pose known to be impossible (e.g. refused before)
        valid = valid & ((t > 0) | p.first_ok[None, :])
    nxt = jax.tree_util.tree_map(lambda x: x.reshape((p.n_cand,) + x.shape[2:]), nxt)
    return nxt, valid.reshape(-1)


def view_gain(p: Problem, novelty, c2w) -> tuple[jax.Array, jax.Array]:
    """(gain, median depth ``[H, W]``) of one view ``c2w [4, 4]`` rendered with ``novelty [N]``."""
    r = render(_with_novelty(p.g, novelty), p.cam, c2w, mode=p.mode, **dict(p.render_options))
    return coverage_gain(r, p.d_th), r.depth


def view_contribution(p: Problem, c2w) -> tuple[jax.Array, jax.Array]:
    """(``d gain / d novelty [N]``, median depth ``[H, W]``) of one view (`gain.gain_contribution`)."""
    # a Gaussian at novelty 0 at the start gains nothing in any beam (novelty only falls): not its contribution
    contrib, r = gain_contribution(p.g, p.cam, c2w, p.d_th, mode=p.mode, only_novel=True,
                                   **dict(p.render_options))
    return contrib, r.depth


def map_compacted(fn, args, todo, n_todo, acc, write, per_batch: int, axis: str | None = None):
    """Run ``fn`` on the rows ``k`` of ``args`` flagged in ``todo [M]`` and fold each result into ``acc``
    with ``write(acc, k [L], base, out)``; ``base`` is the compacted position of ``k``'s first row and padding
    lanes have ``k = M``.

    The flagged rows are compacted to the front (in index order) and done ``per_batch`` at a time in a
    loop with a run-time trip count (``n_todo`` = number flagged), so dead slots and invalid moves cost
    nothing; every iteration has the same shape for any max_beams, which keeps masked runs bit-identical
    to separate compiles (lanes of a batch do not interact).

    ``axis``: the name of a `jax.shard_map` mesh axis this runs replicated over (same inputs on every device
    of the axis). Its D devices then share out the batches (`share.share_out`: device d does batches d,
    d + D, ..., and the results are gathered over the axis) and every device folds all results into ``acc``
    in compacted order, so ``acc`` ends the same on every device, and the same as the unshared loop in the
    same program (each row's ``fn`` is the same computation wherever it runs). The shared branch always
    gathers and writes all ``M`` rows (zeros past ``n_todo``), and holds them twice (the buffer and the
    gather): about ``2 M (N + H W)`` floats for the view cache. With D = 1 it is the plain loop.
    """
    m = todo.shape[0]
    n_batches = -(-m // per_batch)
    order = jnp.argsort(~todo, stable=True).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.full((per_batch,), m, jnp.int32)])
    keys = jnp.where(jnp.arange(m + per_batch) < n_todo, order, m)  # compacted rows, then padding (M)

    def batch(base):
        k = jax.lax.dynamic_slice_in_dim(keys, base, per_batch)
        picked = jax.tree_util.tree_map(lambda x: x[jnp.minimum(k, m - 1)], args)
        if per_batch == 1:  # no vmap at all: the unbatched render is the fastest on a CPU
            out = fn(*jax.tree_util.tree_map(lambda x: x[0], picked))
            return k, jax.tree_util.tree_map(lambda x: x[None], out)
        return k, jax.vmap(fn)(*picked)

    n_iter = (n_todo + per_batch - 1) // per_batch
    if axis_devices(axis) == 1:
        def body(i, acc):
            k, out = batch(i * per_batch)
            return write(acc, k, i * per_batch, out)

        return jax.lax.fori_loop(0, n_iter, body, acc)

    out = share_out(lambda i: batch(i * per_batch)[1], n_iter, n_batches, axis)
    out = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)  # compacted order
    return write(acc, keys[:n_batches * per_batch], 0, out)


def direct_gains(p: Problem, beams: BeamState, nxt, valid) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Render every valid candidate with its parent's novelty: (gains ``[B * A]``, depths ``[B * A, H, W]``,
    views rendered)."""
    parent_of = jnp.arange(p.n_cand, dtype=jnp.int32) // p.n_actions
    c2w = jax.vmap(p.space.c2w)(nxt)
    n_valid = jnp.sum(valid.astype(jnp.int32))

    def write(acc, k, base, out):
        return (acc[0].at[k].set(out[0], mode="drop"), acc[1].at[k].set(out[1], mode="drop"))

    init = (jnp.zeros((p.n_cand,), jnp.float32), jnp.zeros((p.n_cand,) + p.hw, jnp.float32))
    gains, depth = map_compacted(lambda b, c: view_gain(p, beams.novelty[b], c), (parent_of, c2w), valid,
                                 n_valid, init, write, p.per_batch, p.view_axis)
    return gains, depth, n_valid


def cache_lookup(cache: ViewCache, keys, valid) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Where each candidate's view is or will be in the cache.

    Args: ``keys [M, K]`` the candidates' `pose_keys`; ``valid [M]``.
    Returns: (entry ``[M]`` int32 cache slot: the slot holding the candidate's pose, or for a pose not yet
    cached the slot it will get, consecutive after ``cache.size`` in candidate order of first appearance;
    first ``[M]`` bool: the candidate is the first valid one with an uncached pose, i.e. the one to render;
    n_new: how many those are).
    """
    m = keys.shape[0]
    cap = cache.keys.shape[0]
    in_cache = jnp.all(keys[:, None, :] == cache.keys[None, :, :], axis=-1) & (jnp.arange(cap) < cache.size)
    hit = jnp.any(in_cache, axis=1)
    need = valid & ~hit
    same = jnp.all(keys[:, None, :] == keys[None, :, :], axis=-1) & need[None, :]  # [i, j]
    rep = _first_true(same)  # the first needed candidate with i's pose (i itself when i is first)
    first = need & (rep == jnp.arange(m))
    rank = jnp.cumsum(first.astype(jnp.int32)) - 1
    entry = jnp.where(hit, _first_true(in_cache), cache.size + rank[rep])
    return entry, first, jnp.sum(first.astype(jnp.int32))


def cache_insert(p: Problem, cache: ViewCache, nxt, keys, first, n_new) -> ViewCache:
    """Render the candidates flagged ``first`` (`view_contribution`) into consecutive slots after the
    used ones, in candidate order."""
    cap = cache.keys.shape[0]
    m = keys.shape[0]
    c2w = jax.vmap(p.space.c2w)(nxt)

    def write(acc, k, base, out):
        rows = jnp.where(k < m, cache.size + base + jnp.arange(k.shape[0]), cap)
        return (acc[0].at[rows].set(out[0], mode="drop"), acc[1].at[rows].set(out[1], mode="drop"),
                acc[2].at[rows].set(keys[jnp.minimum(k, m - 1)], mode="drop"))

    contrib, depth, ckeys = map_compacted(lambda c: view_contribution(p, c), (c2w,), first, n_new,
                                          (cache.contrib, cache.depth, cache.keys), write, p.per_batch,
                                          p.view_axis)
    return ViewCache(keys=ckeys, contrib=contrib, depth=depth, size=cache.size + n_new)


def cached_gains(cache: ViewCache, entry, novelty, valid) -> jax.Array:
    """``[B * A]`` gains ``<novelty_b, contrib(entry)>`` of the candidates (0 where invalid)."""
    cap = cache.keys.shape[0]
    b = novelty.shape[0]
    safe = jnp.minimum(entry, cap - 1)
    gains = jnp.einsum("bn,ban->ba", novelty, cache.contrib[safe].reshape(b, -1, novelty.shape[-1]))
    return jnp.where(valid, gains.reshape(-1), 0.0)


def select(p: Problem, beams: BeamState, nxt, valid, gains, depth) -> tuple[BeamState, tuple]:
    """Keep the ``n_beams`` best candidates by ``value_parent + gain`` (`top_candidates`); each kept beam
    gets its parent's novelty after `mark_observed` from its new pose with ``depth [B * A, H, W]`` (or a
    function of the chosen indices giving those depths). Returns the new beams and the step's record
    (parent, action, gain, pose, c2w), ``[B]`` each."""
    slot = jnp.arange(p.max_beams, dtype=jnp.int32)
    parent_of = jnp.arange(p.n_cand, dtype=jnp.int32) // p.n_actions
    cand = jnp.where(valid, beams.value[parent_of] + gains, -jnp.inf)
    order = top_candidates(cand, p.max_beams)
    value = jnp.where(slot < p.n_beams, cand[order], -jnp.inf)
    parent, action = order // p.n_actions, order % p.n_actions
    pose = _tree_take(nxt, order)
    new_c2w = jax.vmap(p.space.c2w)(pose)
    gain = jnp.where(value > -jnp.inf, gains[order], 0.0)
    chosen_depth = depth(order) if callable(depth) else depth[order]
    mark = lambda nov, c, d: mark_observed(_with_novelty(p.g, nov), p.cam, c, d, p.tolerance)  # noqa: E731
    novelty = jax.vmap(mark)(beams.novelty[parent], new_c2w, chosen_depth)
    return BeamState(pose=pose, novelty=novelty, value=value), (parent, action, gain, pose, new_c2w)


def hold(p: Problem, beams: BeamState) -> tuple:
    """The record of a step with no valid candidate (or past the run-time horizon): beams stay."""
    slot = jnp.arange(p.max_beams, dtype=jnp.int32)
    return (slot, jnp.full((p.max_beams,), NO_ACTION, jnp.int32), jnp.zeros((p.max_beams,), jnp.float32),
            beams.pose, jax.vmap(p.space.c2w)(beams.pose))


def backtrack(records, slots) -> tuple:
    """Follow the back-pointers of ``records`` (``[T, B]`` parent, action, gain, pose, c2w) from the final
    ``slots`` to the start: (actions, gains, poses, c2w), each ``[B, T, ...]`` in step order."""

    def back(ptr, rec):
        parent, action, gain, pose, c2w = rec
        return parent[ptr], (action[ptr], gain[ptr], _tree_take(pose, ptr), c2w[ptr])

    _, out = jax.lax.scan(back, slots, records, reverse=True)
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), out)


def search(p: Problem, start, view_cache: bool = True, cache: ViewCache | None = None) -> Plan:
    """The beam search (module docstring) from pose ``start``, composed of the functions above; ``cache``:
    an earlier search's `ViewCache` to reuse (`init_cache`), returned filled as ``Plan.cache``."""
    if cache is not None and not view_cache:
        raise ValueError("a view cache to reuse needs view_cache=True")

    def step_direct(carry, nxt, valid):
        beams, cache = carry
        gains, depth, n_views = direct_gains(p, beams, nxt, valid)
        beams, record = select(p, beams, nxt, valid, gains, depth)
        return (beams, cache), record + (n_views,)

    def step_cached(carry, nxt, valid):
        beams, cache = carry
        keys = pose_keys(nxt, p.n_cand)
        entry, first, n_new = cache_lookup(cache, keys, valid)
        cache = cache_insert(p, cache, nxt, keys, first, n_new)
        gains = cached_gains(cache, entry, beams.novelty, valid)
        safe = jnp.minimum(entry, cache.keys.shape[0] - 1)
        beams, record = select(p, beams, nxt, valid, gains, lambda order: cache.depth[safe[order]])
        return (beams, cache), record + (n_new,)

    def step_hold(carry, nxt, valid):
        return carry, hold(p, carry[0]) + (jnp.int32(0),)

    def step(carry, t):
        nxt, valid = expand(p, carry[0], t)
        active = (t < p.horizon) & jnp.any(valid)
        # cond (not select) so that masked steps of an unbatched run skip the renders; under vmap it
        # becomes a select and both branches run, with the same result
        carry, record = jax.lax.cond(active, step_cached if view_cache else step_direct, step_hold, carry,
                                     nxt, valid)
        return carry, (record, active)

    beams0 = init_beams(p, start, p.g.novelty)
    cache0 = init_cache(p, start, cache) if view_cache else None
    (final, cache_end), (records, active) = jax.lax.scan(step, (beams0, cache0),
                                                         jnp.arange(max(p.t_out, 2), dtype=jnp.int32))
    n_views = jnp.sum(records[-1])
    actions, gains, poses, c2ws = backtrack(records[:-1], jnp.arange(p.max_beams, dtype=jnp.int32))
    n_steps = jnp.sum(active.astype(jnp.int32))
    value = jnp.where(n_steps > 0, final.value[0], -jnp.inf)
    cut = lambda x: x[:p.n_out, :p.t_out]  # noqa: E731
    actions, gains, c2ws, poses = cut(actions), cut(gains), cut(c2ws), jax.tree_util.tree_map(cut, poses)
    return Plan(actions=actions[0], states=_tree_take(poses, 0), c2w=c2ws[0], gains=gains[0], value=value,
                n_steps=n_steps, valid=n_steps > 0, n_views=n_views, beam_actions=actions, beam_states=poses,
                beam_c2w=c2ws, beam_gains=gains, beam_values=final.value[:p.n_out],
                cache=None if cache is None else cache_end)


def problem(g, cam: Camera, space: ActionSpace, n_beams, horizon, d_th, tolerance, safety_radius, *,
            max_beams: int, max_horizon: int, mode: str | None = None, render_batch: int | None = None,
            render_options: tuple = (), first_ok=None, refused=None, flown=None, blocking=None,
            obstacles=None, view_axis: str | None = None) -> Problem:
    """The `Problem` of one search (traceable; the keyword sizes and settings are static)."""
    # At least two beam slots and two scan steps inside (the extra ones stay dead / masked): a beam axis
    # of size 1 or a scan of length 1 lets XLA simplify (inline, hoist) around the render and fuse it
    # differently, which changed the last bit of gains in testing; with >= 2 every size compiles the
    # same render loop, so masked runs stay bit-identical to separate compiles.
    inner = max(max_beams, 2)
    if render_batch is None:
        # measured on a 2-core CPU: a vmapped render costs 1.3-1.5x more per view than one at a time
        # (batched scatters); accelerators want every candidate in one batch
        render_batch = 1 if jax.default_backend() == "cpu" else inner * space.n_actions
    return Problem(g=g, cam=cam, space=space, d_th=jnp.asarray(d_th, jnp.float32),
                   tolerance=jnp.asarray(tolerance, jnp.float32),
                   safety_radius=jnp.asarray(safety_radius, jnp.float32), first_ok=first_ok, refused=refused,
                   flown=flown, blocking=blocking, obstacles=obstacles,
                   n_beams=jnp.clip(jnp.asarray(n_beams, jnp.int32), 1, max_beams),
                   horizon=jnp.clip(jnp.asarray(horizon, jnp.int32), 0, max_horizon), max_beams=inner,
                   n_out=max_beams, t_out=max_horizon, per_batch=min(render_batch, inner * space.n_actions),
                   mode=mode or DEFAULT_MODE, render_options=render_options, view_axis=view_axis)


def _search(g, cam, start, space, n_beams, horizon, d_th, tolerance, safety_radius, *, max_beams, max_horizon,
            mode, render_batch, render_options=(), view_cache=True, first_ok=None, refused=None, flown=None):
    p = problem(g, cam, space, n_beams, horizon, d_th, tolerance, safety_radius, max_beams=max_beams,
                max_horizon=max_horizon, mode=mode, render_batch=render_batch, render_options=render_options,
                first_ok=first_ok, refused=refused, flown=flown)
    return search(p, start, view_cache)


_search_jit = jax.jit(_search, static_argnames=("max_beams", "max_horizon", "mode", "render_batch",
                                                   "render_options", "view_cache"))


# ------------------------------------------------------------------------------------------ validation


def _concrete_int(x, what: str) -> int | None:
    if isinstance(x, jax.core.Tracer):
        return None
    a = np.asarray(x)
    if a.shape != () or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what} must be a scalar integer, got {x!r}")
    return int(a)


def _check_positive(x, what: str, allow_zero: bool = False):
    if isinstance(x, jax.core.Tracer):
        return
    v = np.asarray(x, np.float64)
    if v.shape != () or not np.isfinite(v) or (v < 0 if allow_zero else v <= 0):
        raise ValueError(f"{what} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {x!r}")


def _options(options) -> tuple:
    """`render` keyword arguments as a hashable, sorted tuple of pairs (a static jit argument)."""
    if not options:
        return ()
    items = options.items() if isinstance(options, dict) else options
    out = tuple(sorted((str(k), v) for k, v in items))
    if any(k == "mode" for k, _ in out):
        raise ValueError("pass the renderer mode as mode=, not in render_options")
    return out


def _check_gaussians(g):
    shapes = {k: jnp.shape(getattr(g, k)) for k in ("means", "radii", "opacity", "novelty")}
    n = shapes["means"][:1]
    if len(shapes["means"]) != 2 or shapes["means"][1] != 3 or any(shapes[k] != n for k in shapes if k != "means"):
        raise ValueError(f"Gaussians need means [N, 3] and radii, opacity, novelty [N]; got shapes {shapes}")


def _move_memory(memory, what: str):
    """A ``[M, 2, 3]`` float32 move memory (or None), checked."""
    if memory is None:
        return None
    memory = jnp.asarray(memory, jnp.float32)
    if memory.ndim != 3 or memory.shape[1:] != (2, 3):
        raise ValueError(f"{what} must have shape [M, 2, 3], got {memory.shape}")
    return memory


# ------------------------------------------------------------------------------------------ entry points


def beam_search(g, cam: Camera, start, space: ActionSpace, n_beams=10, horizon=10, d_th=None, tolerance=None,
                safety_radius=0.0, *, mode: str | None = None, max_beams: int | None = None,
                max_horizon: int | None = None, render_batch: int | None = None,
                render_options: dict | None = None, view_cache: bool = True) -> Plan:
    """Beam search for the pose sequence of highest total coverage gain (module docstring).

    Args:
      g: `Gaussians`: ``means [N, 3]`` metres, ``radii [N]`` metres, ``opacity [N]`` in [0, 1] (imagined
        occupancy; > 0.5 is an obstacle), ``novelty [N]`` in [0, 1] (the current novelty).
      cam: planning camera (its size fixes the render size).
      start: the current pose, a state of ``space`` (``space.state(...)``).
      space: the action space (`drone_grid`, `wheeled`).
      n_beams: N_b >= 1.  horizon: N_d >= 1 (moves looked ahead).
      d_th: depth threshold of the gain weight, metres (S / 2).
      tolerance: depth tolerance of `mark_observed`, metres.
      safety_radius: metres; 0 disables the collision test.
      mode: renderer mode; None = `render`'s default.
      max_beams, max_horizon: static sizes of the compiled program; default ``n_beams`` / ``horizon``. Give
        them to pass ``n_beams`` / ``horizon`` as traced ints (masked at run time, see module docstring).
      render_batch: views rendered together (one `vmap`) per iteration of the render loop. None = 1 on
        a CPU (measured fastest: no vmap at all) and all ``B x A`` candidates on an accelerator.
      render_options: extra keyword arguments of `render` (e.g. ``max_fragments``), static.
      view_cache: render each distinct pose once per search and get every candidate's gain as
        ``<novelty_b, d gain / d novelty>`` (`ViewCache`; the gain is linear in novelty). Same plan up to
        float rounding, 3-4x fewer renders in drone searches; memory ``C x (N + H W) x 4`` bytes with
        ``C = A (1 + (max_horizon - 1) max_beams)``. False renders every valid candidate.

    Returns: `Plan` with ``T = max_horizon`` steps and ``B = max_beams`` final beams.

    Compiled once per (camera size, space kind and grid, N, max_beams, max_horizon, mode, render_batch,
    render_options, view_cache); new values of n_beams, horizon, d_th, tolerance, safety_radius, the start
    pose or the Gaussians reuse the executable.
    """
    if d_th is None or tolerance is None:
        raise ValueError("beam_search needs d_th (gain depth threshold, S / 2 metres) and tolerance "
                         "(mark_observed depth tolerance, metres)")
    nb, nh = _concrete_int(n_beams, "n_beams"), _concrete_int(horizon, "horizon")
    if max_beams is None:
        if nb is None:
            raise ValueError("a traced n_beams needs a static max_beams")
        max_beams = nb
    if max_horizon is None:
        if nh is None:
            raise ValueError("a traced horizon needs a static max_horizon")
        max_horizon = nh
    max_beams, max_horizon = int(max_beams), int(max_horizon)
    if max_beams < 1 or (nb is not None and not 1 <= nb <= max_beams):
        raise ValueError(f"n_beams must satisfy 1 <= n_beams <= max_beams, got n_beams={n_beams}, "
                         f"max_beams={max_beams}")
    if max_horizon < 1 or (nh is not None and not 1 <= nh <= max_horizon):
        raise ValueError(f"horizon must satisfy 1 <= horizon <= max_horizon, got horizon={horizon}, "
                         f"max_horizon={max_horizon}")
    if render_batch is not None and int(render_batch) < 1:
        raise ValueError(f"render_batch must be a positive int or None, got {render_batch}")
    _check_positive(d_th, "d_th")
    _check_positive(tolerance, "tolerance", allow_zero=True)
    _check_positive(safety_radius, "safety_radius", allow_zero=True)
    _check_gaussians(g)
    check_gaussians(g, "beam_search's Gaussians")
    if not isinstance(space, ActionSpace):
        raise ValueError(f"space must be an ActionSpace (drone_grid(...), wheeled(...)), got {type(space).__name__}")
    want = {DroneGrid: DronePose, Wheeled: WheeledPose}.get(type(space))
    shape = np.shape(start) if isinstance(start, (np.ndarray, jax.Array, list, tuple)) else None
    if (want is not None and not isinstance(start, want)) or (shape is not None and shape[-2:] == (4, 4)):
        what = type(start).__name__ if shape is None else f"an array of shape {list(shape)}"
        raise ValueError(f"start must be a pose state of the space (space.state(...)), got {what}"
                         f"{': a c2w is not a state' if shape is not None and shape[-2:] == (4, 4) else ''}")
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(start)):
        if not bool(space.contains(start)):
            raise ValueError(f"start pose {start} is outside the action space (its grid / camera box)")
    return _search_jit(g, cam, start, space, jnp.asarray(n_beams, jnp.int32), jnp.asarray(horizon, jnp.int32),
                       jnp.asarray(d_th, jnp.float32), jnp.asarray(tolerance, jnp.float32),
                       jnp.asarray(safety_radius, jnp.float32), max_beams=max_beams, max_horizon=max_horizon,
                       mode=mode, render_batch=None if render_batch is None else int(render_batch),
                       render_options=_options(render_options), view_cache=bool(view_cache))


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Settings of one compiled search (gymnax / purejaxrl ``make_train(config)`` style); the search only.
    What the Gaussians' opacities are is the imagined map's business (`imagine.ImagineConfig`).

    Attributes:
      cam: planning camera.  space: action space.
      d_th: gain depth threshold, metres (S / 2).  tolerance: `mark_observed` tolerance, metres.
      safety_radius: metres, 0 disables the collision test.
      max_beams, max_horizon: static N_b / N_d maxima; the run-time values live in `PlanState`.
      mode: renderer mode (None = `render`'s default).
      render_batch, render_options, view_cache: see `beam_search`.
      view_axis: the name of a mesh axis the plan step runs replicated over inside `jax.shard_map` (every
        device of the axis gets the same state, `share.replicated`): its devices share out the views of each
        search step and gather them (`map_compacted`), so one search uses all of them. The plan is bit for
        bit that of the same program without the axis (tested); against one device, gains may differ in the
        last bit as between any two device counts. For CPUs (`explore.view_lanes`). None (default): none.
    """

    cam: Camera
    space: ActionSpace
    d_th: float
    tolerance: float
    safety_radius: float = 0.0
    max_beams: int = 10
    max_horizon: int = 10
    mode: str | None = None
    render_batch: int | None = None
    render_options: tuple = ()
    view_cache: bool = True
    view_axis: str | None = None

    def __post_init__(self):
        if self.max_beams < 1 or self.max_horizon < 1:
            raise ValueError(f"max_beams and max_horizon must be >= 1, got {self.max_beams}, {self.max_horizon}")
        _check_positive(self.d_th, "d_th")
        _check_positive(self.tolerance, "tolerance", allow_zero=True)
        _check_positive(self.safety_radius, "safety_radius", allow_zero=True)


@struct.dataclass
class PlanState:
    """Input of `plan_step`: the Gaussians, the agent's pose, run-time N_b / N_d and the move memories.

    Attributes:
      gaussians: `Gaussians` (``[N, ...]``; static N).
      pose: current pose, a state of the config's space.
      n_beams, horizon: int32 scalars in ``[1, max_beams]`` / ``[1, max_horizon]``.
      first_ok: ``[A]`` bool, moves allowed from the current pose (False for moves the simulator refused
        there, with ``along_moves`` those `policies.occupied_along` stops, with ``avoid_shadow`` those
        `explore.shadow_stop` stops); all True by default.
      refused: ``[M, 2, 3]`` (start, end) positions of moves the simulator refused before (NaN rows empty;
        `actions.known_move`): invalid at every step of the search, in both directions. None: none.
      flown: ``[M, 2, 3]`` (start, end) positions of moves the agent has flown (NaN rows empty): valid at every
        step of the search, in both directions, whatever the imagined occupancy (`actions.legal_moves`).
        None: none.
      blocking: ``[N]`` bool, Gaussians that are obstacles to every move of the search whatever their opacity
        (`actions.legal_moves`; "look before moving": the proxies no view has seen). None: none.
      obstacles: ``[K, 3]`` further obstacle points of every move of the search, metres, rows with a NaN empty
        (`actions.legal_moves`; e.g. the map's surface buffer, `imagine.surface_obstacles`). None: none.
    """

    gaussians: Any
    pose: Any
    n_beams: jax.Array
    horizon: jax.Array
    first_ok: jax.Array = None
    refused: jax.Array = None
    flown: jax.Array = None
    blocking: jax.Array = None
    obstacles: jax.Array = None

    @classmethod
    def create(cls, config: PlannerConfig, gaussians, pose, n_beams=None, horizon=None, *, first_ok=None,
               refused=None, flown=None, blocking=None, obstacles=None) -> "PlanState":
        nb = config.max_beams if n_beams is None else n_beams
        nh = config.max_horizon if horizon is None else horizon
        for v, hi, what in ((nb, config.max_beams, "n_beams"), (nh, config.max_horizon, "horizon")):
            c = _concrete_int(v, what)
            if c is not None and not 1 <= c <= hi:
                raise ValueError(f"{what} must lie in [1, {hi}] (the config's maximum), got {c}")
        _check_gaussians(gaussians)
        n_act = config.space.n_actions
        ok = jnp.ones((n_act,), bool) if first_ok is None else jnp.asarray(first_ok, bool)
        if ok.shape != (n_act,):
            raise ValueError(f"first_ok must have shape [{n_act}], got {ok.shape}")
        refused, flown = (_move_memory(m, what) for m, what in ((refused, "refused"), (flown, "flown")))
        if blocking is not None:
            blocking = jnp.asarray(blocking, bool)
            if blocking.shape != gaussians.opacity.shape:
                raise ValueError(f"blocking must have the Gaussians' shape {gaussians.opacity.shape}, got "
                                 f"{blocking.shape}")
        if obstacles is not None:
            obstacles = jnp.asarray(obstacles, jnp.float32)
            if obstacles.ndim != 2 or obstacles.shape[1] != 3:
                raise ValueError(f"obstacles must have shape [K, 3], got {obstacles.shape}")
        return cls(gaussians=gaussians, pose=pose, n_beams=jnp.asarray(nb, jnp.int32),
                   horizon=jnp.asarray(nh, jnp.int32), first_ok=ok, refused=refused, flown=flown, blocking=blocking,
                   obstacles=obstacles)


def make_plan_step(config: PlannerConfig):
    """A pure ``plan_step(state: PlanState, cache: ViewCache | None = None) -> Plan`` for ``jax.jit``: the
    beam search with the config's static sizes and the state's run-time N_b / N_d. Vmap it over
    ``PlanState`` fields, e.g. ``n_beams`` / ``horizon`` for an ablation grid::

        axes = PlanState(gaussians=None, pose=None, n_beams=0, horizon=0)
        plans = jax.jit(jax.vmap(plan_step, in_axes=(axes,)))(grid_state)

    ``cache``: a `ViewCache` to search in instead of a new one (`ViewCache.create(config, gaussians, pose)`
    once, then each plan's ``Plan.cache``), for repeated calls: with it donated, a search neither allocates
    nor zeroes its ``C x (N + H W)`` floats (99 MB at the cpu preset). The plan is the same bit for bit
    (only slots the search wrote reach it, `ViewCache`). Under ``vmap`` give each grid point its own cache
    (batched, ``in_axes=0``)::

        step = jax.jit(plan_step, donate_argnums=1)
        cache = ViewCache.create(config, gaussians, pose)
        plan = step(state, cache); cache = plan.cache

    The planning step of an episode (imagined-map refresh, then this search, in one program) is
    `policies.make_plan_step`.
    """

    def plan_step(state: PlanState, cache: ViewCache | None = None) -> Plan:
        p = problem(state.gaussians, config.cam, config.space, state.n_beams, state.horizon, config.d_th,
                    config.tolerance, config.safety_radius, max_beams=config.max_beams,
                    max_horizon=config.max_horizon, mode=config.mode, render_batch=config.render_batch,
                    render_options=_options(config.render_options), first_ok=state.first_ok,
                    refused=state.refused, flown=state.flown, blocking=state.blocking,
                    obstacles=state.obstacles, view_axis=config.view_axis)
        return search(p, state.pose, config.view_cache, cache)

    return plan_step
