"""Long-horizon beam search over the coverage gain of Imagined Gaussians, as one compiled program.

MAGICIAN's planner (PAPER.md, "Long-term planning") loops in Python over beams and candidates and renders
each view on its own. Here the whole search is one `jax.jit` program: `lax.scan` over the horizon,
`vmap` over beams x actions, per-beam novelty arrays in the scan carry, an exact lexicographic top-k over
all candidates, and back-pointers instead of copied paths. No Python loop over beams, actions or steps and
no host callback runs inside it.

Semantics (DESIGN.md, "Beam search semantics"). A beam is (pose, novelty ``[N]``, value). At the start one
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

Option beyond DESIGN (off by default): ``discount`` gamma < 1 weights the gain of look-ahead step t by
gamma^t (candidate value ``value_b + gamma^t gain``), so of two plans that collect the same novelty the one
that collects it sooner wins; the exhaustive-search equivalence holds with the discounted sum.

Dead ends: a step at which no candidate is valid leaves the beams as they are (no move, gain 0); the plan
then holds the best valid prefix and ``Plan.n_steps`` counts its moves. When not even the first move is
valid, ``n_steps = 0``, ``valid = False`` and ``value = -inf`` (poses stay at the start, no NaN).

Run-time masking (batched ablations): ``n_beams`` and ``horizon`` may be traced ints not above the static
``max_beams`` / ``max_horizon``. Beam slots ``>= n_beams`` are set to -inf after every top-k and steps
``>= horizon`` are the no-op step above, so a masked run gives the plan of a run compiled with those sizes
(padded with ``NO_ACTION`` / zero gains / the last pose), and one compiled program can be `vmap`ped over a
grid of (N_b, N_d). On a CPU (with the default ``render_batch``) the masked plan is bit-identical.

Evaluation. Successors, validity, top-k, gathers and `mark_observed` are vmapped over beams x actions.
Views are rendered in a loop with a run-time trip count over the valid candidates only (none for dead
slots or illegal moves), ``render_batch`` views per iteration (one at a time on a CPU, where a vmapped
render costs more per view). With ``view_cache`` (default) a search renders each distinct pose once: the
gain is linear in novelty, so one render plus its VJP gives ``contrib = d gain / d novelty [N]`` and the
gain of that pose for any beam is ``<novelty_b, contrib>``; the median depth for `mark_observed` is
cached with it. Drone beams keep proposing the same poses (about 160-220 distinct poses among 690 valid
candidates at N_b = N_d = 10), so this renders 3-4x fewer views.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .actions import OCCUPIED_OPACITY, ActionSpace, legal_moves
from .camera import Camera
from .gaussians import opacity_from_occupancy
from .occupancy.mapping import carving_labels
from .gain import coverage_gain, mark_observed, visibility
from .splat import render

NO_ACTION = -1  # action / back-pointer record of a step that made no move
FOGS = ("unseen", "unknown")  # where PlannerConfig.unseen_opacity's fog lies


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


@struct.dataclass
class BeamState:
    """Scan carry: ``[B, ...]`` arrays, one row per beam slot."""

    pose: Any            # the space's pose states, leading [B]
    novelty: jax.Array   # [B, N] in [0, 1]
    value: jax.Array     # [B] sum of gains so far, -inf for a dead slot


def _with_novelty(g, novelty):
    if hasattr(g, "replace"):
        return g.replace(novelty=novelty)
    if hasattr(g, "_replace"):
        return g._replace(novelty=novelty)
    return dataclasses.replace(g, novelty=novelty)


def _render(g, cam, c2w, mode, options):
    # mode=None lets `render` use its own default, so the planner and `render` share one default
    kw = dict(options or ())
    if mode is not None:
        kw["mode"] = mode
    return render(g, cam, c2w, **kw)


def _tree_take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def _top_candidates(values: jax.Array, k: int) -> jax.Array:
    """Flat indices ``[k]`` of the ``k`` largest ``values [M]``, ties to the lower index, exactly.

    A two-key sort on (-value, index) rather than relying on `lax.top_k`'s tie order. NaN counts as -inf.
    (`lax.sort` also maps -0.0 to 0.0 before comparing, so signed zeros tie.)
    """
    v = jnp.where(jnp.isnan(values), -jnp.inf, values)
    idx = jnp.arange(v.shape[0], dtype=jnp.int32)
    _, order = jax.lax.sort((-v, idx), num_keys=2)
    return order[:k]


@struct.dataclass
class ViewCache:
    """Views rendered so far in one search, ``C`` slots: what a pose contributes, whatever the novelty.

    The gain is linear in novelty (``novelty(p) = sum_i T_i alpha_i n_i`` and the gain is a weighted pixel
    sum), so ``gain(pose, n) = <n, contrib(pose)>`` with ``contrib = d gain / d n`` (one `jax.vjp` of the
    render). Geometry and opacity are fixed during a search, so a pose is rendered once per search however
    many beams or steps propose it; its median depth (for `mark_observed`) does not depend on novelty
    either.
    """

    keys: jax.Array      # [C, K] int32 bit patterns of the pose states
    contrib: jax.Array   # [C, N] d gain / d novelty
    depth: jax.Array     # [C, H, W] median depth
    size: jax.Array      # int32, slots in use


def _pose_keys(poses, n: int) -> jax.Array:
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


def _search(g, cam: Camera, start, space: ActionSpace, n_beams, horizon, d_th, tolerance, safety_radius,
            *, max_beams: int, max_horizon: int, mode: str | None, render_batch: int | None,
            render_options: tuple = (), view_cache: bool = True, first_ok=None, refused=None, flown=None,
            fade: bool = False, discount=1.0) -> Plan:
    n_actions = space.n_actions
    n_out, t_out = max_beams, max_horizon
    # At least two beam slots and two scan steps inside (the extra ones stay dead / masked): a beam axis
    # of size 1 or a scan of length 1 lets XLA simplify (inline, hoist) around the render and fuse it
    # differently, which changed the last bit of gains in testing; with >= 2 every size compiles the
    # same render loop, so masked runs stay bit-identical to separate compiles.
    max_beams, max_horizon = max(max_beams, 2), max(max_horizon, 2)
    n_cand = max_beams * n_actions
    n_beams = jnp.clip(jnp.asarray(n_beams, jnp.int32), 1, n_out)
    horizon = jnp.clip(jnp.asarray(horizon, jnp.int32), 0, t_out)
    slot = jnp.arange(max_beams, dtype=jnp.int32)
    parent_of = jnp.arange(n_cand, dtype=jnp.int32) // n_actions
    beam_c2w = jax.vmap(space.c2w)
    hw = (cam.height, cam.width)
    if render_batch is None:
        # measured on a 2-core CPU: a vmapped render costs 1.3-1.5x more per view than one at a time
        # (batched scatters); accelerators want every candidate in one batch
        render_batch = 1 if jax.default_backend() == "cpu" else n_cand
    per_batch = min(render_batch, n_cand)

    def view(novelty, c2w):
        """(gain, median depth ``[H, W]``) of one view ``c2w [4, 4]`` rendered with ``novelty [N]``."""
        r = _render(_with_novelty(g, novelty), cam, c2w, mode, render_options)
        return coverage_gain(r, d_th), r.depth

    def contribution(c2w):
        """(``d gain / d novelty [N]``, median depth ``[H, W]``) of one view: one render and its VJP."""
        (_, depth), pullback = jax.vjp(lambda n: view(n, c2w), g.novelty.astype(jnp.float32))
        (contrib,) = pullback((jnp.float32(1.0), jnp.zeros(hw, jnp.float32)))
        return contrib, depth

    def render_loop(fn, args, todo, n_todo, acc, write):
        """Run ``fn`` on the rows ``k`` of ``args`` flagged in ``todo [M]`` and fold each result into
        ``acc`` with ``write(acc, k [per_batch], base, out)``; ``base`` is the compacted position of the
        batch's first row and padding lanes have ``k = M``.

        The flagged rows are compacted to the front (in index order) and done ``per_batch`` at a time in a
        loop with a run-time trip count (``n_todo`` = number flagged), so dead slots and invalid moves cost
        nothing; every iteration has the same shape for any max_beams, which keeps masked runs
        bit-identical to separate compiles (lanes of a batch do not interact).
        """
        m = todo.shape[0]
        order = jnp.argsort(~todo, stable=True).astype(jnp.int32)
        order = jnp.concatenate([order, jnp.full((per_batch,), m, jnp.int32)])
        lanes = jnp.arange(per_batch, dtype=jnp.int32)

        def body(i, acc):
            base = i * per_batch
            k = jnp.where(base + lanes < n_todo, jax.lax.dynamic_slice_in_dim(order, base, per_batch), m)
            picked = jax.tree_util.tree_map(lambda x: x[jnp.minimum(k, m - 1)], args)
            if per_batch == 1:  # no vmap at all: the unbatched render is the fastest on a CPU
                out = fn(*jax.tree_util.tree_map(lambda x: x[0], picked))
                out = jax.tree_util.tree_map(lambda x: x[None], out)
            else:
                out = jax.vmap(fn)(*picked)
            return write(acc, k, base, out)

        return jax.lax.fori_loop(0, (n_todo + per_batch - 1) // per_batch, body, acc)

    def select(beams: BeamState, nxt, valid, gains, depth_of, weight):
        """Keep the n_beams best candidates by ``value + weight x gain``; ``depth_of(order)`` gives the
        chosen views' depths."""
        cand = jnp.where(valid, beams.value[parent_of] + weight * gains, -jnp.inf)
        order = _top_candidates(cand, max_beams)
        value = jnp.where(slot < n_beams, cand[order], -jnp.inf)
        parent, action = order // n_actions, order % n_actions
        pose = _tree_take(nxt, order)
        new_c2w = beam_c2w(pose)
        gain = jnp.where(value > -jnp.inf, gains[order], 0.0)
        mark = lambda nov, c, d: mark_observed(_with_novelty(g, nov), cam, c, d, tolerance)  # noqa: E731
        novelty = jax.vmap(mark)(beams.novelty[parent], new_c2w, depth_of(order))
        if fade:  # also what the view looked through fades, as the closed loop does (`gain.visibility`)
            kw = {"mode": mode} if mode is not None else {}
            novelty = novelty * (1.0 - jax.vmap(lambda c: visibility(g, cam, c, **kw))(new_c2w))
        return BeamState(pose=pose, novelty=novelty, value=value), (parent, action, gain, pose, new_c2w)

    def expand_direct(carry, nxt, valid, weight):
        """Render every valid candidate with its parent's novelty."""
        beams, cache = carry
        c2w = beam_c2w(nxt)
        n_valid = jnp.sum(valid.astype(jnp.int32))

        def write(acc, k, base, out):
            return (acc[0].at[k].set(out[0], mode="drop"), acc[1].at[k].set(out[1], mode="drop"))

        init = (jnp.zeros((n_cand,), jnp.float32), jnp.zeros((n_cand,) + hw, jnp.float32))
        gains, depth = render_loop(lambda p, c: view(beams.novelty[p], c), (parent_of, c2w), valid, n_valid,
                                   init, write)
        beams, record = select(beams, nxt, valid, gains, lambda order: depth[order], weight)
        return (beams, cache), record + (n_valid,)

    def expand_cached(carry, nxt, valid, weight):
        """Gains from the view cache; only poses never rendered in this search are rendered (once)."""
        beams, cache = carry
        keys = _pose_keys(nxt, n_cand)  # [B*A, K]
        cap = cache.keys.shape[0]
        in_cache = jnp.all(keys[:, None, :] == cache.keys[None, :, :], axis=-1) & (jnp.arange(cap) < cache.size)
        hit = jnp.any(in_cache, axis=1)
        need = valid & ~hit
        same = jnp.all(keys[:, None, :] == keys[None, :, :], axis=-1) & need[None, :]  # [i, j]
        rep = _first_true(same)  # the first needed candidate with i's pose (i itself when i is first)
        first = need & (rep == jnp.arange(n_cand))
        rank = jnp.cumsum(first.astype(jnp.int32)) - 1
        entry = jnp.where(hit, _first_true(in_cache), cache.size + rank[rep])  # [B*A] cache slot
        n_new = jnp.sum(first.astype(jnp.int32))
        c2w = beam_c2w(nxt)

        def write(acc, k, base, out):
            # new entries go to consecutive slots after the used ones, in compacted order
            rows = jnp.where(k < n_cand, cache.size + base + jnp.arange(k.shape[0]), cap)
            return (acc[0].at[rows].set(out[0], mode="drop"), acc[1].at[rows].set(out[1], mode="drop"),
                    acc[2].at[rows].set(keys[jnp.minimum(k, n_cand - 1)], mode="drop"))

        contrib, depth, ckeys = render_loop(contribution, (c2w,), first, n_new,
                                            (cache.contrib, cache.depth, cache.keys), write)
        cache = ViewCache(keys=ckeys, contrib=contrib, depth=depth, size=cache.size + n_new)
        safe = jnp.minimum(entry, cap - 1)
        gains = jnp.einsum("bn,ban->ba", beams.novelty, contrib[safe].reshape(max_beams, n_actions, -1))
        gains = jnp.where(valid, gains.reshape(-1), 0.0)
        beams, record = select(beams, nxt, valid, gains, lambda order: depth[safe[order]], weight)
        return (beams, cache), record + (n_new,)

    def hold(carry, nxt, valid, weight):
        beams, _ = carry
        record = (slot, jnp.full((max_beams,), NO_ACTION, jnp.int32), jnp.zeros((max_beams,), jnp.float32),
                  beams.pose, beam_c2w(beams.pose), jnp.int32(0))
        return carry, record

    expand = expand_cached if view_cache else expand_direct

    def step(carry, t):
        beams, _ = carry
        nxt, ok = jax.vmap(lambda s: legal_moves(space, s, g, safety_radius, refused, flown))(beams.pose)  # [B, A]
        valid = ok & (beams.value > -jnp.inf)[:, None]
        if first_ok is not None:  # moves from the start pose known to be impossible (e.g. refused before)
            valid = valid & ((t > 0) | first_ok[None, :])
        active = (t < horizon) & jnp.any(valid)
        nxt = jax.tree_util.tree_map(lambda x: x.reshape((n_cand,) + x.shape[2:]), nxt)
        # cond (not select) so that masked steps of an unbatched run skip the renders; under vmap it
        # becomes a select and both branches run, with the same result
        weight = jnp.power(discount, t.astype(jnp.float32))  # the gain of step t counts discount^t
        carry, record = jax.lax.cond(active, expand, hold, carry, nxt, valid.reshape(-1), weight)
        return carry, (record, active)

    pose0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (max_beams,) + jnp.shape(x)), start)
    novelty0 = jnp.broadcast_to(g.novelty.astype(jnp.float32), (max_beams,) + g.novelty.shape)
    value0 = jnp.where(slot == 0, 0.0, -jnp.inf).astype(jnp.float32)
    beams0 = BeamState(pose=pose0, novelty=novelty0, value=value0)
    cache0 = None
    if view_cache:
        cap = n_actions * (1 + (t_out - 1) * n_out)  # at most A views at step 0, B * A at later steps
        n_key = _pose_keys(pose0, max_beams).shape[1]
        cache0 = ViewCache(keys=jnp.zeros((cap, n_key), jnp.int32), contrib=jnp.zeros((cap, g.novelty.shape[-1]), jnp.float32),
                           depth=jnp.zeros((cap,) + hw, jnp.float32), size=jnp.int32(0))
    (final, _), (records, active) = jax.lax.scan(step, (beams0, cache0), jnp.arange(max_horizon, dtype=jnp.int32))

    n_views = jnp.sum(records[-1])
    records = records[:-1]

    def back(ptr, rec):
        parent, action, gain, pose, c2w = rec
        return parent[ptr], (action[ptr], gain[ptr], _tree_take(pose, ptr), c2w[ptr])

    # back-pointers, followed from the final slots (best first) to the start; outputs come out in step order
    _, (actions, gains, poses, c2ws) = jax.lax.scan(back, slot, records, reverse=True)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [T, B, ...] -> [B, T, ...]
    actions, gains, c2ws = swap(actions), swap(gains), swap(c2ws)
    poses = jax.tree_util.tree_map(swap, poses)
    n_steps = jnp.sum(active.astype(jnp.int32))
    value = jnp.where(n_steps > 0, final.value[0], -jnp.inf)
    actions, gains, c2ws = actions[:n_out, :t_out], gains[:n_out, :t_out], c2ws[:n_out, :t_out]
    poses = jax.tree_util.tree_map(lambda x: x[:n_out, :t_out], poses)
    return Plan(actions=actions[0], states=_tree_take(poses, 0), c2w=c2ws[0], gains=gains[0], value=value,
                n_steps=n_steps, valid=n_steps > 0, n_views=n_views, beam_actions=actions, beam_states=poses, beam_c2w=c2ws,
                beam_gains=gains, beam_values=final.value[:n_out])


_search_jit = jax.jit(_search, static_argnames=("max_beams", "max_horizon", "mode", "render_batch",
                                                   "render_options", "view_cache"))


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


def _check_discount(x):
    if isinstance(x, jax.core.Tracer):
        return
    v = np.asarray(x, np.float64)
    if v.shape != () or not 0.0 < v <= 1.0:
        raise ValueError(f"discount must be a number in (0, 1], got {x!r}")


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


def beam_search(g, cam: Camera, start, space: ActionSpace, n_beams=10, horizon=10, d_th=None, tolerance=None,
                safety_radius=0.0, *, mode: str | None = None, max_beams: int | None = None,
                max_horizon: int | None = None, render_batch: int | None = None,
                render_options: dict | None = None, view_cache: bool = True, discount=1.0) -> Plan:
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
      discount: gamma in (0, 1]: the gain of look-ahead step t (0 = the next move) counts gamma^t in a
        beam's value, so ``value = sum_t gamma^t gain_t`` (``Plan.gains`` stay undiscounted). 1 (the
        default) is DESIGN's plain sum; traced, so new values reuse the executable.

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
    _check_discount(discount)
    _check_gaussians(g)
    if not isinstance(space, ActionSpace):
        raise ValueError(f"space must be an ActionSpace (drone_grid(...), wheeled(...)), got {type(space).__name__}")
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(start)):
        if not bool(space.contains(start)):
            raise ValueError(f"start pose {start} is outside the action space (its grid / camera box)")
    return _search_jit(g, cam, start, space, jnp.asarray(n_beams, jnp.int32), jnp.asarray(horizon, jnp.int32),
                       jnp.asarray(d_th, jnp.float32), jnp.asarray(tolerance, jnp.float32),
                       jnp.asarray(safety_radius, jnp.float32), max_beams=max_beams, max_horizon=max_horizon,
                       mode=mode, render_batch=None if render_batch is None else int(render_batch),
                       render_options=_options(render_options), view_cache=bool(view_cache),
                       discount=jnp.asarray(discount, jnp.float32))


# ------------------------------------------------------------------------------------------ plan step


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static settings of one compiled planning step (gymnax / purejaxrl ``make_train(config)`` style).

    Attributes:
      cam: planning camera.  space: action space.
      d_th: gain depth threshold, metres (S / 2).  tolerance: `mark_observed` tolerance, metres.
      safety_radius: metres, 0 disables the collision test.
      max_beams, max_horizon: static N_b / N_d maxima; the run-time values live in `PlanState`.
      mode: renderer mode (None = `render`'s default).
      render_batch, render_options, view_cache: see `beam_search`.
      occupancy: an `occupancy.OccupancyBackend`; when given, `plan_step` first queries it for every
        Gaussian centre and sets the opacities (`Gaussians.with_occupancy`, the > 0.5 rule) from
        ``PlanState.map`` and ``PlanState.params``. None: the Gaussians' opacities are used as they are.
      online_train: an `occupancy.make_online_train_step(...)` function; when given (learned backend only),
        `plan_step` first takes one optimizer step of the model on the map's carving labels, so training,
        querying and searching are one compiled program.
      fade: after `mark_observed`, each kept beam's novelty is also multiplied by ``1 - visibility`` of its
        new view (`gain.visibility`), the update `explore` applies after real views; False (the default)
        keeps DESIGN's beam semantics exactly.
      discount: gamma in (0, 1], the weight gamma^t of look-ahead step t's gain (see `beam_search`);
        1 (the default) is DESIGN's plain sum of gains.
      trust_carving: with an occupancy backend, proxies the map has carved free and never seen as surface
        (``n_free > 0``, ``n_surface == 0``: the sensor saw past them) get opacity 0 whatever the backend
        predicts, so an imagined obstacle can never sit where the depth camera has seen empty space.
        False (the default) keeps the backend's occupancy as it is.
      unseen_opacity: with an occupancy backend, the opacity of proxies never seen (``map.seen_at == 0``),
        in [0, 0.5] so they are never obstacles; their novelty is untouched (1 until a real view marks
        them). A thin fog over space no view has covered, so a move's gain counts what it would reveal there.
        0 (the default) is the authors' code: never-seen proxies are not Gaussians.
      fog: where the ``unseen_opacity`` fog lies. "unseen" (the default): over the never-seen proxies.
        "unknown": also over the seen proxies with no evidence (never carved free, never seen as surface:
        every view so far had them behind a surface) that the backend does not call occupied, so space
        hidden behind what has been seen counts as something to reveal, as never-seen space does.
      occupancy_budget: proxies whose occupancy is recomputed per step (None: all of them). With a budget
        the step recomputes the ``occupancy_budget`` proxies seen since their last query first (stalest
        first), then the stalest others; the rest keep their opacity. See `refresh_occupancy`.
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
    fade: bool = False
    discount: float = 1.0
    trust_carving: bool = False
    unseen_opacity: float = 0.0
    fog: str = "unseen"
    occupancy: Any = None
    online_train: Any = None
    occupancy_budget: int | None = None


@struct.dataclass
class PlanState:
    """Input of `plan_step`: the imagined map and the agent's pose, plus run-time N_b / N_d.

    Attributes:
      gaussians: `Gaussians` (``[N, ...]``; static N).
      pose: current pose, a state of the config's space.
      n_beams, horizon: int32 scalars in ``[1, max_beams]`` / ``[1, max_horizon]``.
      first_ok: ``[A]`` bool, moves allowed from the current pose (False for moves the simulator refused
        there); all True by default.
      refused: ``[M, 2, 3]`` (start, end) positions of moves the simulator refused before (NaN rows empty;
        `actions.known_move`): invalid at every step of the search, in both directions. None: none.
      flown: ``[M, 2, 3]`` (start, end) positions of moves the agent has flown (NaN rows empty): valid at every
        step of the search, in both directions, whatever the imagined occupancy (`actions.legal_moves`).
        None: none.
      map: `occupancy.MapState` (with ``config.occupancy``), else None.
      params, opt_state: occupancy parameters and optimizer state (learned backend / online training).
      loss: float32, the last online training loss (0 without training).
    """

    gaussians: Any
    pose: Any
    n_beams: jax.Array
    horizon: jax.Array
    first_ok: jax.Array = None
    refused: jax.Array = None
    flown: jax.Array = None
    map: Any = None
    params: Any = None
    opt_state: Any = None
    loss: jax.Array = None

    @classmethod
    def create(cls, config: PlannerConfig, gaussians, pose, n_beams=None, horizon=None, *, first_ok=None,
               refused=None, flown=None, map=None, params=None, opt_state=None) -> "PlanState":
        nb = config.max_beams if n_beams is None else n_beams
        nh = config.max_horizon if horizon is None else horizon
        for v, hi, what in ((nb, config.max_beams, "n_beams"), (nh, config.max_horizon, "horizon")):
            c = _concrete_int(v, what)
            if c is not None and not 1 <= c <= hi:
                raise ValueError(f"{what} must lie in [1, {hi}] (the config's maximum), got {c}")
        _check_gaussians(gaussians)
        if config.occupancy is not None and map is None:
            raise ValueError("a config with an occupancy backend needs map= (an occupancy.MapState)")
        if config.online_train is not None and (params is None or opt_state is None):
            raise ValueError("online training needs params= and opt_state= (the model and its optimizer state)")
        n_act = config.space.n_actions
        ok = jnp.ones((n_act,), bool) if first_ok is None else jnp.asarray(first_ok, bool)
        if ok.shape != (n_act,):
            raise ValueError(f"first_ok must have shape [{n_act}], got {ok.shape}")
        refused, flown = (_move_memory(m, what) for m, what in ((refused, "refused"), (flown, "flown")))
        return cls(gaussians=gaussians, pose=pose, n_beams=jnp.asarray(nb, jnp.int32),
                   horizon=jnp.asarray(nh, jnp.int32), first_ok=ok, refused=refused, flown=flown, map=map,
                   params=params, opt_state=opt_state, loss=jnp.float32(0.0))


def _move_memory(memory, what: str):
    """A ``[M, 2, 3]`` float32 move memory (or None), checked."""
    if memory is None:
        return None
    memory = jnp.asarray(memory, jnp.float32)
    if memory.ndim != 3 or memory.shape[1:] != (2, 3):
        raise ValueError(f"{what} must have shape [M, 2, 3], got {memory.shape}")
    return memory


def refresh_occupancy(config: PlannerConfig, state: PlanState, key) -> PlanState:
    """The occupancy part of `plan_step`: (a) one online training step when configured, (b) occupancy of
    the Gaussian centres -> opacities. Pure; the policies that do not plan call it too, so every policy
    sees the same imagined map.

    Proxies never seen by the agent (``map.seen_at == 0``: never inside a view frustum within the sensor
    range) have no occupancy: they stay at 0.5 and are not Gaussians (opacity 0), as in the authors' code.
    With ``config.occupancy_budget = M < N`` only M proxies are recomputed: first those seen since their
    last query (``seen_at > queried_at``), stalest first, then the stalest of the others; ``map.queried_at``
    records when. Without a budget every proxy is recomputed each step. With ``config.trust_carving`` the
    proxies carved free (and never observed as surface) then get opacity 0, every step. With
    ``config.unseen_opacity = a > 0`` the never-seen proxies get opacity ``a`` (a fog, never an obstacle)
    and seen proxies not yet queried get 0; with ``config.fog = "unknown"`` every proxy with no carving
    evidence (``n_free == n_surface == 0``) gets at least ``a``.
    """
    if not 0.0 <= float(config.unseen_opacity) <= OCCUPIED_OPACITY:
        raise ValueError(f"unseen_opacity must lie in [0, {OCCUPIED_OPACITY}] (above it the fog would be an "
                         f"obstacle), got {config.unseen_opacity}")
    if config.fog not in FOGS:
        raise ValueError(f"fog must be one of {', '.join(FOGS)}, got {config.fog!r}")
    params, opt_state, loss = state.params, state.opt_state, jnp.float32(0.0)
    if config.online_train is not None:
        params, opt_state, loss = config.online_train(params, opt_state, state.map, state.gaussians.means, key)
    g, m = state.gaussians, state.map
    if config.occupancy is not None:
        n = g.means.shape[0]
        seen = m.seen_at > 0
        budget = n if config.occupancy_budget is None else min(int(config.occupancy_budget), n)
        if budget < 1:
            raise ValueError(f"occupancy_budget must be >= 1, got {config.occupancy_budget}")
        if budget == n:
            prob = jnp.where(seen, config.occupancy.query(params, m, g.means), 0.5)
            g = g.with_occupancy(prob)
            m = m.replace(queried_at=jnp.where(seen, m.camera_count, m.queried_at))
        else:
            age = (m.camera_count - m.queried_at).astype(jnp.float32)
            due = m.seen_at > m.queried_at
            # due proxies first (stalest first), then the other seen ones (stalest first), never-seen last
            score = jnp.where(seen, age + jnp.where(due, 1e6, 0.0), -1.0)
            _, rows = jax.lax.top_k(score, budget)
            prob = jnp.where(seen[rows], config.occupancy.query_rows(params, m, g.means, rows), 0.5)
            g = g.replace(opacity=g.opacity.at[rows].set(opacity_from_occupancy(prob)))
            m = m.replace(queried_at=m.queried_at.at[rows].set(jnp.where(seen[rows], m.camera_count,
                                                                        m.queried_at[rows])))
        label, known = carving_labels(m.n_free, m.n_surface)  # known: carved free or seen as surface
        if config.trust_carving:  # what the sensor saw through is empty, whatever the backend says
            g = g.replace(opacity=jnp.where(known & (label == 0.0), 0.0, g.opacity))
        if config.unseen_opacity:  # fog over never-seen space; seen but not yet queried: no Gaussian
            a = jnp.float32(config.unseen_opacity)
            op = jnp.where(seen, jnp.where(m.queried_at > 0, g.opacity, 0.0), a)
            if config.fog == "unknown":  # and over space every view had behind a surface
                op = jnp.where(known, op, jnp.maximum(op, a))
            g = g.replace(opacity=op)
    return state.replace(gaussians=g, map=m, params=params, opt_state=opt_state, loss=loss)


def make_plan_step(config: PlannerConfig):
    """A pure ``plan_step(state: PlanState, key) -> (state, Plan)`` for ``jax.jit``.

    With ``config.occupancy`` (and ``config.online_train``) the step is, in one executable: one online
    optax step of the occupancy model on carving labels, the occupancy query of every proxy and the new
    opacities, then the beam search (`refresh_occupancy`, `beam_search`). The returned state carries the
    updated Gaussians, parameters and optimizer state. Jit it once per episode; vmap it over ``PlanState``
    fields, e.g. ``n_beams`` / ``horizon`` for an ablation grid::

        axes = PlanState(gaussians=None, pose=None, n_beams=0, horizon=0)
        plans = jax.jit(jax.vmap(plan_step, in_axes=(axes, None)))(grid_state, key)[1]
    """
    if config.max_beams < 1 or config.max_horizon < 1:
        raise ValueError(f"max_beams and max_horizon must be >= 1, got {config.max_beams}, {config.max_horizon}")
    _check_positive(config.d_th, "d_th")
    _check_positive(config.tolerance, "tolerance", allow_zero=True)
    _check_positive(config.safety_radius, "safety_radius", allow_zero=True)
    _check_discount(config.discount)
    if config.online_train is not None and getattr(config.occupancy, "name", None) != "learned":
        raise ValueError("online training needs the learned occupancy backend")

    def plan_step(state: PlanState, key):
        state = refresh_occupancy(config, state, key)
        plan = _search(state.gaussians, config.cam, state.pose, config.space, state.n_beams, state.horizon,
                       jnp.float32(config.d_th), jnp.float32(config.tolerance), jnp.float32(config.safety_radius),
                       max_beams=config.max_beams, max_horizon=config.max_horizon, mode=config.mode,
                       render_batch=config.render_batch, render_options=_options(config.render_options),
                       view_cache=config.view_cache, first_ok=state.first_ok, refused=state.refused,
                       flown=state.flown,
                       fade=config.fade, discount=jnp.float32(config.discount))
        return state, plan

    return plan_step
