"""Tile-less, vectorised splatting of Imagined Gaussians (docs/renderer.md, "Exact semantics").

For Gaussian i with camera-frame centre (x_i, y_i, z_i), ``z_i > near``: screen centre (u_i, v_i), screen
radius ``s_i = max(fx r_i / z_i, S_MIN)``. At pixel centre p::

    alpha_i(p) = min(0.99, o_i exp(-|p - (u_i, v_i)|^2 / (2 s_i^2))),   0 where below 1/255
    T_i(p)     = prod_{j before i in z order} (1 - alpha_j(p))
    novelty(p) = sum_i T_i alpha_i n_i          alpha(p) = 1 - prod_i (1 - alpha_i(p))
    depth(p)   = z of the first Gaussian after which T <= 0.5 (median depth), 0 where T never gets there

How it runs (no tiles, static shapes, no Python loop over Gaussians or poses; docs/renderer.md measures it):

1. Project all N Gaussians. ``s_i`` is clamped below at ``S_MIN = 0.3`` px (the most DESIGN allows for
   exact; fast mode uses the same clamp) and above at 1e6 px (only to keep infinite radii finite).
   Gaussians with ``z_i <= near`` (``NEAR = 0.05`` m) are dropped. A Gaussian's footprint is exactly the
   disc where ``alpha >= 1/255``, of radius ``d_i = s_i sqrt(2 ln(255 o_i))`` (at most 3.33 s_i). Its
   window is the pixel bounding box of that disc clipped to the image, ``kx_i x ky_i`` cells: the window
   reaches the WHOLE footprint, ``sqrt(2 ln(255 o_i))`` s_i (3.33 s_i at o = 1), whatever s_i is, so no
   footprint is ever truncated. Transparent (o < 1/255), off-screen and culled Gaussians get no window.
2. Capacity. At most ``max_fragments`` cells (default 64 per pixel) and, in exact mode, ``max_visible``
   Gaussians (default 2 per pixel) are expanded per view. On overflow the FARTHEST Gaussians are dropped
   whole: a 256-bucket histogram of log depth finds the depth at which the capacity runs out (nearer
   buckets are kept whole, the bucket at the cut is filled in index order, farther ones are dropped), so
   a capped view is the exact render of its nearest Gaussians. `render_stats` reports what a view needs.
3. Fragments. Each kept window is cut into blocks of ``BLOCK = 16`` cells (row-major in the window); all
   blocks of a view share one flat buffer (big and small footprints draw on one budget). A block's owner
   comes from a running max over marks at each Gaussian's first block; per-block parameters are gathered
   and the cells are ``[blocks, 16]`` arrays, the 16 lanes being the minor (vector) axis.
4. Compositing.
   - ``exact``: the kept Gaussians are sorted by z once (Gaussians, never fragments; ties keep index
     order) and the buffer follows that order. A `lax.scan` walks it one block per step, carrying
     per-pixel log transmittance, novelty and median depth. The cells of a block belong to one Gaussian,
     so they never share a pixel: each step is the definition above, evaluated in float32.
   - ``fast``: no sort. Each Gaussian gets one of ``n_bins`` (default 24) depth bins that adapt to the
     view: equal shares of its fragment mass, from the same histogram. Fragments are segment-summed into
     ``[n_bins, H*W]`` slabs of absorbance ``a = -log(1 - alpha)``, ``a n`` and ``a z``; one scan over the
     bins carries each pixel's transmittance (``T_end = T_start exp(-A)``). A bin contributes
     ``(T_start - T_end) (sum a n / A) = T_start (1 - exp(-A)) (sum a n / A)``. So transmittance, alpha
     and whether a pixel has a median depth are exact; novelty is exact wherever the fragments one bin
     puts on a pixel share one novelty; depth is the absorbance-weighted mean z of the bin where T
     crosses 0.5.
   Both walk their buffer in chunks and, unbatched, skip the chunks past the view's last block with
   ``cond``, so a view costs what it uses, not its capacity. A block's parameters come from one packed
   row per Gaussian (`_block_table`), one gather per block.
5. Batching and gradients. ``render`` carries a custom vmap rule: on CPU the views of a batch run one
   after another (`lax.map`; each view's slabs stay in cache and its unused capacity is skipped: 2.4x
   faster than a plain vmap on the benchmark), on other platforms (GPU) it is a plain vmap. Results are
   the same either way, also under `shard_map`. Reverse-mode AD (`jax.grad`, `jax.vjp`) goes through the
   plain per-view program (a custom_vjp), so both modes are differentiable in opacity away from the 0.99
   clip and the 1/255 cut (they are jumps); forward-mode (`jax.jvp`) is not supported.
6. Contributions (`render_contributions`). The novelty image is linear in novelty, so what Gaussian i gives
   any weighted sum ``sum_p W(p) novelty(p)`` (W from the finished depth and alpha) is ``sum_f W(p_f) x d
   novelty(p_f) / d n_i`` over its fragments f: ``T alpha`` per cell in exact mode (kept from its ordered
   pass), ``factor(bin, p) a`` in fast mode (the bin's ``(T_start - T_end) / A``). Without the footprint
   (``footprint=False``, the planner's call), fast mode keeps the cells (slot, absorbance) of the first
   FAST_KEEP chunks where views run one at a time (unbatched, and on CPU); the other chunks' cells, and
   all of them with the footprint or under a plain vmap (GPU, which would hold every view's cells at
   once), are recomputed from the block owners the first pass keeps. A second pass over the same chunks
   sums them per block (a block has one owner) into the Gaussian, with the footprint mass ``sum_f
   alpha_f`` unless it is left out. This is the VJP of the render in novelty, computed forward
   (docs/speed.md).

``fast`` is the default (`DEFAULT_MODE`), and the planner's: its accuracy against the float64 reference
is tested in tests/test_splat.py and measured in docs/renderer.md.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .camera import NEAR, Camera  # NEAR: Gaussians with z <= NEAR are dropped
from .checks import check_c2w, check_gaussians

S_MIN = 0.3        # px; lower clamp on the screen radius (DESIGN allows at most 0.3 px for exact)
ALPHA_MAX = 0.99   # per-Gaussian alpha clip
ALPHA_MIN = 1.0 / 255.0  # alphas below this are zero
BLOCK = 16         # cells per fragment block (one AVX-512 vector of float32)
N_BUCKETS = 256    # log-depth histogram buckets (capacity cut, fast-mode bins)
MODES = ("fast", "exact")
DEFAULT_MODE = "fast"
DEFAULT_BINS = 24
FAST_CHUNK = 1024  # fast mode: blocks per scan step (16384 cells)
FAST_KEEP = 8      # fast mode, unbatched or CPU: chunks whose cells the render keeps for the contributions
EXACT_CHUNK = 128  # exact mode: blocks per skippable chunk of scan steps
EXACT_UNROLL = 1   # exact mode: scan steps per loop iteration (2 brings the carry copies back)


class Render(NamedTuple):
    """A rendered view. All ``[H, W]`` float32 (or ``[..., H, W]`` under vmap).

    novelty: ``sum_i T_i alpha_i n_i``; alpha: ``1 - prod_i (1 - alpha_i)``; depth: median z-depth in metres,
    0 where transmittance never falls to 0.5.
    """

    novelty: jax.Array
    alpha: jax.Array
    depth: jax.Array


class RenderStats(NamedTuple):
    """What one view needed, for choosing capacities (`render_stats`). Scalars (int32)."""

    visible: jax.Array      # Gaussians with a non-empty footprint in the image
    fragments: jax.Array    # cells their windows cover (before padding to blocks)
    blocks: jax.Array       # blocks of BLOCK cells they need
    kept: jax.Array         # Gaussians actually expanded under the capacities
    kept_blocks: jax.Array  # blocks actually expanded


def default_capacity(cam: Camera, n: int) -> tuple[int, int]:
    """Default ``(max_visible, max_fragments)`` for an image and N Gaussians.

    ``max_visible = min(N, 2 H W)``; ``max_fragments = max(64 H W, 16384)`` cells, a depth complexity of 64
    windows per pixel (tiny images get at least 1024 blocks). Unused capacity costs memory, not time, on
    CPU (it is skipped); the benchmark scene's densest view needs about 37 H W.
    """
    hw = cam.height * cam.width
    return min(int(n), 2 * hw), max(64 * hw, 16384)


# --------------------------------------------------------------------------------------------- screen


class _Screen(NamedTuple):
    """Per-Gaussian screen quantities, all ``[N]``."""

    u: jax.Array        # px, screen centre
    v: jax.Array        # px
    z: jax.Array        # metres, camera depth (0 where culled, so it never poisons a product)
    inv2s2: jax.Array   # 1 / (2 s^2), px^-2
    opacity: jax.Array  # clipped to [0, 1]
    col0: jax.Array     # int32 first window column
    row0: jax.Array     # int32 first window row
    kx: jax.Array       # int32 window width (0 when culled)
    ky: jax.Array       # int32 window height (0 when culled)
    blocks: jax.Array   # int32 blocks of BLOCK cells the window needs (0 when culled)
    visible: jax.Array  # bool


def _screen(g, cam: Camera, c2w, near: float) -> _Screen:
    """Project every Gaussian and size its window to its whole footprint (module docstring, step 1)."""
    h, w = cam.height, cam.width
    c2w = jnp.asarray(c2w, jnp.float32)
    rot, t = c2w[:3, :3], c2w[:3, 3]
    # [3, N] so every per-Gaussian array below is contiguous in N (a [N, 3] layout vectorises badly);
    # the transpose depends on the Gaussians only, so under a vmap over poses it is done once
    mx, my, mz = jnp.asarray(g.means, jnp.float32).T
    tc = t @ rot  # camera-frame offset: p_cam = R^T p - R^T t
    x = mx * rot[0, 0] + my * rot[1, 0] + mz * rot[2, 0] - tc[0]
    y = mx * rot[0, 1] + my * rot[1, 1] + mz * rot[2, 1] - tc[1]
    z = mx * rot[0, 2] + my * rot[1, 2] + mz * rot[2, 2] - tc[2]
    in_front = z > near
    inv_z = 1.0 / jnp.where(in_front, z, 1.0)  # the culled stay finite; they are masked below
    u = cam.fx * x * inv_z + cam.cx
    v = cam.fy * y * inv_z + cam.cy
    radii = jnp.maximum(jnp.asarray(g.radii, jnp.float32), 0.0)
    # the upper clamp only keeps inf radii finite: at 1e6 px a footprint is flat over any image
    s = jnp.clip(cam.fx * radii * inv_z, S_MIN, 1e6)
    o = jnp.clip(jnp.asarray(g.opacity, jnp.float32), 0.0, 1.0)
    # alpha >= 1/255  <=>  d <= s sqrt(2 ln(255 o)); a hair more so that rounding never cuts a live cell.
    # Depends on opacity only: computed once under a vmap over poses.
    reach_in_s = jnp.sqrt(2.0 * jnp.log(jnp.maximum(255.0 * o, 1.0))) * (1.0 + 1e-5)
    reach = s * reach_in_s + 1e-4
    # pixel j is inside iff |j + 0.5 - u| <= reach; bounds are clipped to the image before int casts
    c0 = jnp.clip(jnp.ceil(u - reach - 0.5), 0.0, w)
    c1 = jnp.clip(jnp.floor(u + reach - 0.5), -1.0, w - 1.0)
    r0 = jnp.clip(jnp.ceil(v - reach - 0.5), 0.0, h)
    r1 = jnp.clip(jnp.floor(v + reach - 0.5), -1.0, h - 1.0)
    visible = in_front & (o >= ALPHA_MIN) & (c1 >= c0) & (r1 >= r0)
    kx = jnp.where(visible, c1 - c0 + 1.0, 0.0).astype(jnp.int32)
    ky = jnp.where(visible, r1 - r0 + 1.0, 0.0).astype(jnp.int32)
    return _Screen(u=u, v=v, z=jnp.where(visible, z, 0.0), inv2s2=0.5 / (s * s), opacity=o,
                   col0=c0.astype(jnp.int32), row0=r0.astype(jnp.int32), kx=kx, ky=ky,
                   blocks=(kx * ky + BLOCK - 1) // BLOCK, visible=visible)


def _exclusive_cumsum(x):
    return jnp.cumsum(x) - x


class _Cut(NamedTuple):
    bucket: jax.Array  # [N] int32 log-depth bucket, N_BUCKETS for the culled
    cut: jax.Array     # int32: buckets < cut fit whole, bucket `cut` is filled in index order
    mass: jax.Array    # [N_BUCKETS] int32 blocks per bucket


def _depth_cut(sc: _Screen, max_blocks: int, max_visible: int | None) -> _Cut:
    """Where the capacities run out, nearest first (module docstring, step 2)."""
    logz = jnp.log(jnp.where(sc.visible, sc.z, 1.0))
    lo = jnp.min(jnp.where(sc.visible, logz, jnp.inf))
    hi = jnp.max(jnp.where(sc.visible, logz, -jnp.inf))
    lo = jnp.where(jnp.isfinite(lo), lo, 0.0)
    span = jnp.maximum(jnp.where(jnp.isfinite(hi), hi, lo) - lo, 1e-6)
    bucket = jnp.clip(jnp.floor((logz - lo) * (N_BUCKETS / span)), 0, N_BUCKETS - 1).astype(jnp.int32)
    bucket = jnp.where(sc.visible, bucket, N_BUCKETS)  # a dump bucket for the culled
    mass = jnp.zeros(N_BUCKETS + 1, jnp.int32).at[bucket].add(sc.blocks)[:N_BUCKETS]
    fits = jnp.cumsum(mass) <= max_blocks
    if max_visible is not None:
        count = jnp.zeros(N_BUCKETS + 1, jnp.int32).at[bucket].add(1)[:N_BUCKETS]
        fits = fits & (jnp.cumsum(count) <= max_visible)
    return _Cut(bucket=bucket, cut=jnp.sum(fits.astype(jnp.int32)), mass=mass)


class _Layout(NamedTuple):
    """Where every Gaussian's blocks sit in the view's flat buffer (module docstring, step 3)."""

    start: jax.Array         # [N] int32 first block
    mark: jax.Array          # [length] int32 key of the Gaussian starting at each block, -1 elsewhere
    total: jax.Array         # int32 blocks in use
    plane: jax.Array | None  # [N] int32 fast mode: offset of the Gaussian's depth-bin slab


def _marks(start, nblk, key, max_blocks: int, length: int):
    """``[length >= max_blocks]`` buffer marks: the key of each Gaussian at its first block, -1 elsewhere;
    a running max over them (`_owners`) gives every block's owner. ``key`` must increase with ``start``.
    A Gaussian that does not fit whole in ``max_blocks`` is dropped whole (all later ones start beyond the
    capacity too)."""
    live = (nblk > 0) & (start + nblk <= max_blocks)
    mark = jnp.full(length + 1, -1, jnp.int32).at[jnp.where(live, start, length)].set(key)
    return mark[:length], jnp.sum(jnp.where(live, nblk, 0)), live


def _owners(mark, first_block: int | jax.Array, size: int, carry):
    """Keys of the Gaussians owning blocks ``[first_block, first_block + size)`` (forward fill of the
    marks, continuing from ``carry``, the owner of the block before). Done per chunk, so a view only pays
    for the chunks it uses."""
    keys = _running_max(jax.lax.dynamic_slice_in_dim(mark, first_block, size))
    return jnp.maximum(keys, carry)


def _running_max(x, lanes: int = 32):
    """`lax.cummax` of an int32 ``x [M]`` (M a multiple of ``lanes``). On CPU as ``lanes`` segments walked side
    by side by a scan over their M / lanes rows, then each offset by the maxima before it: several times
    faster than XLA:CPU's cummax of a chunk (docs/notes/2026-12-18-the-second-pass.md); `lax.cummax`
    elsewhere."""
    def rows(x):
        y = x.reshape(lanes, -1).T  # y[r, l] = x[l * rows + r]: lane l is one contiguous segment

        def step(top, row):
            top = jnp.maximum(top, row)
            return top, top

        _, inclusive = jax.lax.scan(step, y[0], y)  # y[0]: a carry of y's type (shard_map axes too)
        top = jax.lax.cummax(inclusive[-1])  # the maximum up to each segment's end
        before = jnp.concatenate([jnp.full((1,), jnp.iinfo(x.dtype).min, x.dtype), top[:-1]])
        return jnp.maximum(inclusive, before[None, :]).T.reshape(-1)

    if x.shape[-1] % lanes:
        return jax.lax.cummax(x)
    return jax.lax.platform_dependent(x, cpu=rows, default=jax.lax.cummax)


def _fast_layout(sc: _Screen, max_blocks: int, n_bins: int, hw: int, skip: bool = False,
                 axes: frozenset = frozenset()) -> tuple[_Layout, jax.Array]:
    """No sort: whole buckets nearer than the cut first, then the cut bucket, each in index order. Each
    Gaussian also gets a depth bin: equal shares of the kept fragment mass, bucket by bucket."""
    n = sc.z.shape[-1]
    cut = _depth_cut(sc, max_blocks, None)
    first = sc.visible & (cut.bucket < cut.cut)
    at_cut = sc.visible & (cut.bucket == cut.cut)
    b_first = jnp.where(first, sc.blocks, 0)
    b_cut = jnp.where(at_cut, sc.blocks, 0)
    # the cut bucket is empty unless the view overflows: skip its prefix sum then
    start_cut = _skippable(skip, jnp.any(at_cut), lambda b: jnp.sum(b_first) + _exclusive_cumsum(b), b_cut,
                           axes)
    start = jnp.where(first, _exclusive_cumsum(b_first), start_cut)
    i = jnp.arange(n, dtype=jnp.int32)
    length = -(-max_blocks // FAST_CHUNK) * FAST_CHUNK  # whole scan chunks; the tail stays unused
    mark, total, live = _marks(start, b_first + b_cut, jnp.where(first, i, n + i), max_blocks, length)
    kept_mass = jnp.where(jnp.arange(N_BUCKETS) <= cut.cut, cut.mass, 0)
    before = jnp.cumsum(kept_mass) - kept_mass
    bin_of_bucket = jnp.minimum((before * n_bins) // jnp.maximum(jnp.sum(kept_mass), 1), n_bins - 1)
    plane = bin_of_bucket[jnp.minimum(cut.bucket, N_BUCKETS - 1)].astype(jnp.int32) * (hw + 1)
    return _Layout(start=start, mark=mark, total=total, plane=plane), live


def _exact_layout(sc: _Screen, max_visible: int, max_blocks: int) -> tuple[_Layout, jax.Array, jax.Array]:
    """The nearest ``max_visible`` Gaussians sorted by z (Gaussians, never fragments), blocks in that
    order. Returns the layout, ``ranked [C]`` (key -> Gaussian index) and the kept mask ``[C]``."""
    n = sc.z.shape[-1]
    cut = _depth_cut(sc, max_blocks, max_visible)
    first = sc.visible & (cut.bucket < cut.cut)
    at_cut = sc.visible & (cut.bucket == cut.cut)
    # compaction with the whole buckets ahead of the cut bucket: positions [first..., at_cut...]
    n_first = jnp.sum(first.astype(jnp.int32))
    pos = jnp.where(first, jnp.cumsum(first.astype(jnp.int32)) - 1,
                    jnp.where(at_cut, n_first + jnp.cumsum(at_cut.astype(jnp.int32)) - 1, max_visible))
    pos = jnp.minimum(pos, max_visible)
    idx = jnp.zeros(max_visible + 1, jnp.int32).at[pos].set(jnp.arange(n, dtype=jnp.int32))[:max_visible]
    ok = jnp.zeros(max_visible + 1, bool).at[pos].set(True)[:max_visible]
    rank = jnp.argsort(jnp.where(ok, sc.z[idx], jnp.inf), stable=True)  # ties keep index order
    ranked, ok = idx[rank], ok[rank]
    nblk = jnp.where(ok, sc.blocks[ranked], 0)
    start_r = _exclusive_cumsum(nblk)
    length = -(-max_blocks // EXACT_CHUNK) * EXACT_CHUNK
    mark, total, live = _marks(start_r, nblk, jnp.arange(max_visible, dtype=jnp.int32), max_blocks, length)
    start = jnp.zeros(n + 1, jnp.int32).at[jnp.where(ok, ranked, n)].set(start_r)[:n]
    return _Layout(start=start, mark=mark, total=total, plane=None), ranked, live


class _Blocks(NamedTuple):
    """Per-block parameters, all ``[M]`` for M blocks of the flat buffer."""

    du0: jax.Array     # u - (col0 + 0.5): the centre relative to the window's first pixel centre, px
    dv0: jax.Array
    inv2s2: jax.Array
    opacity: jax.Array
    novelty: jax.Array
    z: jax.Array
    slot0: jax.Array   # int32 flat index of the window's first cell (fast mode: in its bin's slab)
    kx: jax.Array      # float32 window width
    cells: jax.Array   # float32 cells in the window (0 for a dead block)
    first: jax.Array   # float32 index of this block's first cell inside the window


def _block_table(sc: _Screen, novelty, layout: _Layout, width: int) -> jax.Array:
    """``[N, 10]`` float32: every Gaussian's block parameters in one row (int fields as their bits), so that
    a chunk of blocks gathers one row per block instead of one value per field."""
    slot0 = sc.row0 * width + sc.col0
    if layout.plane is not None:
        slot0 = slot0 + layout.plane
    bits = lambda x: jax.lax.bitcast_convert_type(x.astype(jnp.int32), jnp.float32)  # noqa: E731
    return jnp.stack([sc.u - sc.col0.astype(jnp.float32) - 0.5, sc.v - sc.row0.astype(jnp.float32) - 0.5,
                      sc.inv2s2, sc.opacity, jnp.asarray(novelty, jnp.float32), sc.z, bits(slot0),
                      bits(layout.start), jnp.maximum(sc.kx, 1).astype(jnp.float32),
                      (sc.kx * sc.ky).astype(jnp.float32)], axis=-1)


def _gather_blocks(table, layout: _Layout, gid, blk) -> _Blocks:
    """Parameters of blocks ``blk [M]`` owned by Gaussians ``gid [M]`` (`_block_table` rows)."""
    r = table[gid]
    ints = lambda x: jax.lax.bitcast_convert_type(x, jnp.int32)  # noqa: E731
    return _Blocks(du0=r[:, 0], dv0=r[:, 1], inv2s2=r[:, 2], opacity=r[:, 3], novelty=r[:, 4], z=r[:, 5],
                   slot0=ints(r[:, 6]), kx=r[:, 8], cells=jnp.where(blk < layout.total, r[:, 9], 0.0),
                   first=((blk - ints(r[:, 7])) * BLOCK).astype(jnp.float32))


def _cells(b: _Blocks, width: int, dead: int):
    """Fragments of blocks ``b`` (fields ``[..., M]``) -> flat slot ``[..., M, BLOCK]`` (``dead`` for a dead
    cell) and alpha ``[..., M, BLOCK]`` (0 for a dead cell): the per-pixel alpha of the module docstring."""
    col = lambda x: x[..., None]  # noqa: E731 - per-block value against the lanes
    c = col(b.first) + jnp.arange(BLOCK, dtype=jnp.float32)  # cell index inside the window, row-major
    dy = jnp.floor(c / col(b.kx))                             # exact: integers far below 2^24
    dx = c - dy * col(b.kx)
    du, dv = dx - col(b.du0), dy - col(b.dv0)
    live = c < col(b.cells)
    alpha = jnp.minimum(ALPHA_MAX, col(b.opacity) * jnp.exp(-(du * du + dv * dv) * col(b.inv2s2)))
    alpha = jnp.where(live & (alpha >= ALPHA_MIN), alpha, 0.0)
    slot = jnp.where(live, col(b.slot0) + (dy * width + dx).astype(jnp.int32), dead)
    return slot, alpha


def _absorbance(alpha):
    return -jnp.log1p(-alpha)  # alpha <= 0.99, so at most 4.6


def _varying_axes(x) -> frozenset:
    """The shard_map axes a value varies over (empty outside shard_map)."""
    t = jax.typeof(x)
    vma = getattr(t, "vma", None)
    if vma is None:
        vma = getattr(getattr(t, "manual_axis_type", None), "varying", frozenset())
    return frozenset(vma)


def _vary(tree, axes: frozenset):
    """Cast every leaf to vary over the shard_map ``axes`` (a no-op outside shard_map, where ``axes`` is
    empty): loop carries and `cond` branches must have identical types there."""
    def cast(x):
        missing = tuple(sorted(axes - _varying_axes(x)))
        return jax.lax.pcast(x, missing, to="varying") if missing else x
    return jax.tree_util.tree_map(cast, tree) if axes else tree


def _skippable(skip: bool, needed, work, carry, axes: frozenset = frozenset()):
    """``work(carry)``, or ``carry`` unchanged when ``needed`` is False and skipping is on.

    Skipping makes a view's cost follow the fragments it actually has, not the capacity; it is only worth
    it where ``cond`` really branches (unbatched), so the batched path passes ``skip=False``. ``axes``:
    the shard_map axes the view's inputs vary over (see `_vary`)."""
    return _skippable_ys(skip, needed, lambda c: (work(c), None), carry, None, axes)[0]


def _skippable_ys(skip: bool, needed, work, carry, dead, axes: frozenset = frozenset()):
    """`_skippable` for a scan step that also emits values: ``work(carry) -> (carry, ys)``; a skipped step
    emits ``dead`` (ys of the same shapes)."""
    if not skip:
        return work(carry)
    return jax.lax.cond(needed, lambda c: _vary(work(c), axes), lambda c: _vary((c, dead), axes), carry)


# ------------------------------------------------------------------------------------------ composite


def _composite_fast(sc: _Screen, novelty, layout: _Layout, n: int, hw: int, width: int, n_bins: int,
                    skip: bool, axes: frozenset = frozenset(), with_novelty: bool = True, with_factor: bool = False,
                    kept_chunks: int = 0):
    """Fast-mode images ``[hw]`` (novelty, alpha, depth), the per-bin novelty factor ``[bins, hw + 1]``
    (`_resolve_bins`; None without ``with_factor``), the block table (`_block_table`) and, with
    ``with_factor``, what the second pass (`_weights_pass`) needs: every chunk's block owners ``[chunks,
    FAST_CHUNK]`` (keys, -1 in skipped chunks) and the cells (flat slots ``[K, FAST_CHUNK * BLOCK]``,
    absorbance ``[K, FAST_CHUNK, BLOCK]``; dead in skipped chunks) of the first K = ``kept_chunks`` chunks,
    so that it reads those and recomputes the others' from their owners without the running max again.
    ``with_novelty=False`` leaves out the novelty slab (the novelty image is then 0)."""
    size = n_bins * (hw + 1)
    steps = layout.mark.shape[-1] // FAST_CHUNK
    keep = min(kept_chunks, steps) if with_factor else 0
    table = _block_table(sc, novelty, layout, width)

    def step(carry, k, emit: bool):
        def work(carry):
            *slabs, last = carry
            keys = _owners(layout.mark, k * FAST_CHUNK, FAST_CHUNK, last)
            _, b, slot, alpha, a = _fast_chunk(table, layout, n, width, size, k, keys)
            # independent segment sums into the [bins, H*W + 1] slabs; a chunk's cells come from few
            # Gaussians, so the writes stay within a small part of each slab
            add = lambda s, x: s.at[slot].add(x.reshape(-1), mode="drop")  # noqa: E731
            A, AN, AZ = slabs
            AN = add(AN, a * b.novelty[:, None]) if with_novelty else AN
            ys = (keys if with_factor else None, (slot, a) if emit else None)
            return (add(A, a), AN, add(AZ, a * b.z[:, None]), keys[-1]), ys
        dead = (jnp.full(FAST_CHUNK, -1, jnp.int32) if with_factor else None,
                (jnp.full(FAST_CHUNK * BLOCK, size, jnp.int32), jnp.zeros((FAST_CHUNK, BLOCK), jnp.float32))
                if emit else None)
        return _skippable_ys(skip, k * FAST_CHUNK < layout.total, work, carry, dead, axes)

    zeros = jnp.zeros(size, jnp.float32)
    carry = _vary((zeros, zeros if with_novelty else jnp.zeros(n_bins, jnp.float32), zeros, jnp.int32(-1)), axes)
    # the first `keep` chunks emit their cells, the others do not: two scans, one carry
    carry, (owners, cells) = jax.lax.scan(functools.partial(step, emit=True), carry,
                                          jnp.arange(keep, dtype=jnp.int32))
    carry, (rest, _) = jax.lax.scan(functools.partial(step, emit=False), carry,
                                    jnp.arange(keep, steps, dtype=jnp.int32))
    A, AN, AZ, _ = carry
    A, AZ = A.reshape(n_bins, hw + 1), AZ.reshape(n_bins, hw + 1)
    AN = AN.reshape(n_bins, hw + 1) if with_novelty else jnp.zeros_like(A)
    kept = (jnp.concatenate([owners, rest]), cells) if with_factor else None
    return (*_resolve_bins(A, AN, AZ, hw, with_factor, axes), table, kept)


def _gaussians_of(keys, n: int):
    """The Gaussians owning blocks of fast-mode owner ``keys`` (`_owners`; keys are i or n + i, 0 where -1)."""
    return jnp.where(keys >= 0, keys % n, 0)


def _fast_chunk(table, layout: _Layout, n: int, width: int, size: int, k, keys):
    """Chunk ``k`` of the fast-mode buffer, its blocks owned by ``keys [FAST_CHUNK]`` (`_owners`): (owner
    Gaussians ``[FAST_CHUNK]``, `_Blocks`, flat slots ``[FAST_CHUNK * BLOCK]``, alpha and absorbance
    ``[FAST_CHUNK, BLOCK]``)."""
    gid = _gaussians_of(keys, n)
    blk = k * FAST_CHUNK + jnp.arange(FAST_CHUNK, dtype=jnp.int32)
    b = _gather_blocks(table, layout, gid, blk)
    slot, alpha = _cells(b, width, size)  # the dead slot `size` is dropped by the sums
    return gid, b, slot.reshape(-1), alpha, _absorbance(alpha)


def _resolve_bins(A, AN, AZ, hw: int, with_factor: bool = False, axes: frozenset = frozenset()):
    """Images ``[hw]`` (novelty, alpha, depth) from the ``[bins, hw + 1]`` slabs (module docstring, 4), and
    with ``with_factor`` the novelty factor ``[bins, hw + 1]`` (else None). One scan over the bins carries
    the transmittance ``T``: a bin takes ``T_end = T_start e^-A`` and gives ``factor AN`` of novelty with
    ``factor = (T_start - T_end) / A = T_start (1 - e^-A) / A`` (so ``d novelty / d AN = factor``); the
    median depth is ``AZ / A`` of the bin where T crosses 0.5. (Per-pixel carries stay in cache: faster
    than whole-slab array expressions with a prefix matmul.)"""
    def step(carry, x):
        t, nov, z_cross, a_cross = carry
        a, an, az = x
        t_end = t * jnp.exp(-a)
        # where A is 0 so is T_start - T_end; where A is tiny the quotient is rounding noise times AN ~ A,
        # far below the image's float32 resolution
        factor = (t - t_end) / jnp.maximum(a, 1e-30)
        cross = (t > 0.5) & (t_end <= 0.5)  # implies A > 0
        carry = (t_end, nov + factor * an, z_cross + jnp.where(cross, az, 0.0), a_cross + jnp.where(cross, a, 0.0))
        return carry, (factor if with_factor else None)

    zero = jnp.zeros(A.shape[1], jnp.float32)
    init = _vary((jnp.ones_like(zero), zero, zero, zero), axes)
    (t, nov, z_cross, a_cross), factor = jax.lax.scan(step, init, (A, AN, AZ))
    depth = jnp.where(a_cross > 0, z_cross / jnp.where(a_cross > 0, a_cross, 1.0), 0.0)
    return nov[:hw], 1.0 - t[:hw], depth[:hw], factor


def _composite_exact(sc: _Screen, novelty, layout: _Layout, ranked, hw: int, width: int, skip: bool,
                     axes: frozenset = frozenset(), keep: bool = False):
    """Blocks in depth order, one per scan step. A block's cells all lie in one Gaussian's window, so they
    never share a pixel and a step is exact on its own (batching several blocks per step needs a pairwise
    same-pixel mask, which measured 3x slower here than the extra loop steps). Steps are grouped in
    chunks of EXACT_CHUNK so that unused capacity is skipped a chunk at a time. Returns the images ``[hw]``
    and, with ``keep``, every block's cells for `_weights_pass`: (slot, T alpha, alpha) ``[chunks,
    EXACT_CHUNK, BLOCK]`` and owners ``[chunks, EXACT_CHUNK]``."""
    chunks = layout.mark.shape[-1] // EXACT_CHUNK
    table = _block_table(sc, novelty, layout, width)
    dead = ((jnp.full((EXACT_CHUNK, BLOCK), hw, jnp.int32), jnp.zeros((EXACT_CHUNK, BLOCK), jnp.float32),
             jnp.zeros((EXACT_CHUNK, BLOCK), jnp.float32), jnp.zeros(EXACT_CHUNK, jnp.int32)) if keep else None)

    def block(carry, kk):
        log_t, nov, dep = carry
        k, key = kk
        gid = ranked[jnp.maximum(key, 0)]
        b = _gather_blocks(table, layout, gid[None], k[None])
        slot, alpha = _cells(b, width, hw)  # dead cells go to the spare pixel hw, with alpha 0
        slot, alpha = slot.reshape(-1), alpha.reshape(-1)
        a = _absorbance(alpha)
        # update first, then read back and add the step's own absorbance again (a block's live cells have
        # distinct pixels): reading the carry before updating it made XLA copy the whole [H*W] carry at
        # every step (2 us per block at 64 x 112, 20 us at 256 x 456)
        log_t = log_t.at[slot].add(-a)
        tp = jnp.exp(log_t[slot] + a)  # transmittance in front of this Gaussian
        cross = (tp > 0.5) & (tp * (1.0 - alpha) <= 0.5)
        w = tp * alpha  # d novelty(p) / d n of this Gaussian
        return (log_t, nov.at[slot].add(w * b.novelty),
                dep.at[slot].add(jnp.where(cross, b.z, 0.0))), ((slot, w, alpha, gid) if keep else None)

    def chunk(carry, c):
        def work(carry):
            *images, last = carry
            ks = c * EXACT_CHUNK + jnp.arange(EXACT_CHUNK, dtype=jnp.int32)
            keys = _owners(layout.mark, c * EXACT_CHUNK, EXACT_CHUNK, last)
            images, ys = jax.lax.scan(block, tuple(images), (ks, keys), unroll=EXACT_UNROLL)
            return (*images, keys[-1]), ys
        return _skippable_ys(skip, c * EXACT_CHUNK < layout.total, work, carry, dead, axes)

    init = _vary((jnp.zeros(hw + 1, jnp.float32),) * 3 + (jnp.int32(-1),), axes)
    (log_t, nov, dep, _), cells = jax.lax.scan(chunk, init, jnp.arange(chunks, dtype=jnp.int32))
    return nov[:hw], 1.0 - jnp.exp(log_t[:hw]), dep[:hw], cells


def _lane_sums(x):
    """``[M, BLOCK] -> [M]``: each block's sum over its lanes, as a matrix-vector product (XLA:CPU's reduce
    of a short minor axis was the slower form here: docs/notes/2026-12-18-the-second-pass.md)."""
    return x @ jnp.ones(x.shape[-1], x.dtype)


def _weights_pass(phases, live, q, n: int, skip: bool, axes: frozenset, with_footprint: bool = True):
    """Second pass of `render_contributions`: per Gaussian ``(sum_f q[slot_f] v_f, sum_f alpha_f)`` ``[N]``
    over its fragments f (the second 0 without ``with_footprint``). ``phases``: ``(first, stop,
    chunk_cells)``, one scan over the chunks ``first .. stop - 1`` each, where ``chunk_cells(k) -> (slot, v
    [M, BLOCK], alpha [M, BLOCK], owners [M])`` gives chunk k's cells (fast mode: kept by the render, or
    recomputed from the block owners it kept; exact mode: kept). ``live [chunks]`` marks the chunks to walk
    (the others are skipped). ``v`` is absorbance (fast) or ``T alpha`` (exact); ``q`` is the flat per-slot
    factor, 0 at the dead slot."""
    def step(chunk_cells, carry, k):
        def work(carry):
            w, f = carry
            slot, v, alpha, gid = chunk_cells(k)
            w = w.at[gid].add(_lane_sums(q[slot].reshape(v.shape) * v))  # a block's cells have one owner
            return w, (f.at[gid].add(_lane_sums(alpha)) if with_footprint else f)
        return _skippable(skip, live[k], work, carry, axes), None

    zeros = jnp.zeros(n, jnp.float32)
    carry = _vary((zeros, zeros), axes)
    for first, stop, chunk_cells in phases:
        if stop > first:  # an empty phase would still trace its chunk_cells
            carry, _ = jax.lax.scan(functools.partial(step, chunk_cells), carry,
                                    jnp.arange(first, stop, dtype=jnp.int32))
    return carry


def _needed_chunks(start, nblk, need, per_step: int, steps: int) -> jax.Array:
    """``[steps]`` bool: the chunks of ``per_step`` blocks that hold a block of a Gaussian in ``need [N]``
    (its blocks ``[start, start + nblk)``). Conservative: a Gaussian the capacity dropped may mark chunks."""
    on = need & (nblk > 0)
    first = jnp.clip(start // per_step, 0, steps - 1)
    last = jnp.clip((start + nblk - 1) // per_step, 0, steps - 1)
    marks = (jnp.zeros(steps + 1, jnp.int32).at[jnp.where(on, first, steps)].add(1)
             .at[jnp.where(on, last + 1, steps)].add(-1))
    return jnp.cumsum(marks[:steps]) > 0


# ------------------------------------------------------------------------------------------ one view


class _Config(NamedTuple):
    mode: str
    near: float
    max_visible: int | None
    max_fragments: int | None
    n_bins: int
    cpu_map: bool = True  # False: plain vmap on every platform (tests use it to cover the GPU path)
    only_novel: bool = False  # render_contributions: only for the Gaussians with novelty > 0
    footprint: bool = True  # render_contributions: the footprint mass too


def _capacities(cam: Camera, n: int, max_visible, max_fragments):
    """(max_visible, max_blocks) with defaults."""
    dv, df = default_capacity(cam, n)
    c = dv if max_visible is None else int(max_visible)
    f = df if max_fragments is None else int(max_fragments)
    if c < 1 or f < 1:
        raise ValueError(f"max_visible and max_fragments must be >= 1, got {max_visible}, {max_fragments}")
    return min(c, n), -(-f // BLOCK)


def _render_view(cfg: _Config, skip: bool, g, cam: Camera, c2w) -> Render:
    """One view, ``c2w [4, 4]``; ``skip``: skip unused capacity with ``cond`` (unbatched callers)."""
    return _view(cfg, skip, g, cam, c2w)[0]


def _view(cfg: _Config, skip: bool, g, cam: Camera, c2w, keep: bool = False, with_novelty: bool = True):
    """(`Render`, what the second pass of `_contrib_view` needs: (block table and chunk owners, or kept cells;
    layout; novelty factor or None; shard_map axes; blocks per Gaussian); None without ``keep``)."""
    n = g.means.shape[-2]
    c, max_blocks = _capacities(cam, n, cfg.max_visible, cfg.max_fragments)
    hw = cam.height * cam.width
    # the shard_map axes the inputs vary over (empty outside shard_map), for the loop carries
    axes = frozenset().union(*(_varying_axes(x) for x in jax.tree_util.tree_leaves((g, cam, c2w))))
    sc = _screen(g, cam, c2w, cfg.near)
    if cfg.mode == "fast":
        layout, _ = _fast_layout(sc, max_blocks, cfg.n_bins, hw, skip, axes)
        # cells are kept where views run one at a time (skip; a plain vmap, on GPU, would hold every view's
        # at once) and only for the weighted sums: with the footprint the second pass recomputes them all,
        # since alpha kept as well made the render's images differ from `render`'s in the last bit
        # (unoptimised XLA:CPU builds)
        kept_chunks = FAST_KEEP if skip and not cfg.footprint else 0
        nov, alpha, depth, factor, table, kept = _composite_fast(sc, g.novelty, layout, n, hw, cam.width,
                                                                 cfg.n_bins, skip, axes, with_novelty, keep,
                                                                 kept_chunks)
        extra = ((table, kept), layout, factor, axes, sc.blocks)
    else:
        layout, ranked, _ = _exact_layout(sc, c, max_blocks)
        nov, alpha, depth, cells = _composite_exact(sc, g.novelty, layout, ranked, hw, cam.width, skip, axes, keep)
        extra = (cells, layout, None, axes, sc.blocks)
    shape = (cam.height, cam.width)
    r = Render(novelty=nov.reshape(shape), alpha=alpha.reshape(shape), depth=depth.reshape(shape))
    return r, (extra if keep else None)


class Contributions(NamedTuple):
    """What each Gaussian gives a view (`render_contributions`), ``[N]`` float32 each (``[..., N]`` under
    vmap), with the view's `Render`.

    weighted: ``d/d n_i sum_p W(p) novelty(p)``, the Gaussian's share of any W-weighted sum of the novelty
      image per unit of its novelty (the image is linear in novelty, so ``sum_p W novelty = <n, weighted>``).
    footprint: ``sum_p alpha_i(p)``, its footprint mass with nothing in front (the 0.99 clip and 1/255 cut
      applied; image pixels only); 0 when `render_contributions` was asked to leave it out.
    """

    render: Render
    weighted: jax.Array
    footprint: jax.Array


def _contrib_view(cfg: _Config, weights, skip: bool, g, cam: Camera, c2w, weight_args) -> Contributions:
    """One view's `Contributions`: the render, the pixel weights ``W = weights(render, weight_args)`` read
    off its finished images, and a second pass that sums ``W x d novelty / d n`` per fragment into its
    Gaussian (fast: without the footprint the render keeps the cells of its first FAST_KEEP chunks, and the
    other chunks' cells are recomputed from the block owners it kept; exact: the render keeps each cell's
    ``T alpha``, which only its depth-ordered pass knows)."""
    n = g.means.shape[-2]
    r, (data, layout, factor, axes, nblk) = _view(cfg, skip, g, cam, c2w, keep=True, with_novelty=cfg.mode != "fast")
    w = jnp.asarray(weights(r, weight_args), jnp.float32).reshape(-1)
    if cfg.mode == "fast":  # factor(bin, p) W(p) per slot; the dead slot is bins (hw + 1)
        # W computed once before the product: fused into it, XLA:CPU recomputed W from the depth for every
        # bin (docs/notes/2026-12-18-the-second-pass.md)
        w = jax.lax.optimization_barrier(w)
        per_bin = factor * jnp.concatenate([w, jnp.zeros(1, jnp.float32)])[None, :]
        q = jnp.concatenate([per_bin.reshape(-1), jnp.zeros(1, jnp.float32)])

        table, (owners, cells) = data
        steps, per_step = layout.mark.shape[-1] // FAST_CHUNK, FAST_CHUNK
        n_kept = cells[1].shape[0]  # the chunks whose cells the render kept (0: none)

        def recomputed(k):
            gid, _, slot, alpha, a = _fast_chunk(table, layout, n, cam.width, q.shape[0] - 1, k, owners[k])
            return slot, a, alpha, gid

        def kept(k):  # without the footprint (which alone needs alpha)
            return cells[0][k], cells[1][k], None, _gaussians_of(owners[k], n)
        phases = [(0, n_kept, kept), (n_kept, steps, recomputed)]
    else:  # W(p) per pixel; the dead slot is hw
        q = jnp.concatenate([w, jnp.zeros(1, jnp.float32)])

        def chunk_cells(k):
            return tuple(x[k] for x in data)
        steps, per_step = data[0].shape[0], EXACT_CHUNK
        phases = [(0, steps, chunk_cells)]
    need = jnp.asarray(g.novelty, jnp.float32) > 0 if cfg.only_novel else None
    live = jnp.arange(steps, dtype=jnp.int32) * per_step < layout.total
    if need is not None:
        live = live & _needed_chunks(layout.start, nblk, need, per_step, steps)
    weighted, footprint = _weights_pass(phases, live, q, n, skip, axes, cfg.footprint)
    if need is not None:
        weighted, footprint = jnp.where(need, weighted, 0.0), jnp.where(need, footprint, 0.0)
    return Contributions(render=r, weighted=weighted, footprint=footprint)


# ----------------------------------------------------------------------------------------- batching


def _batch_rule(single, plain, axis_size, in_batched, *args, cpu_map: bool = True):
    """vmap rule. On CPU, views run one after another (`lax.map`): each view's fragments and slabs then stay
    in cache and `cond` skips its unused capacity; a plain vmap of the same program took 2.4x longer on the
    benchmark (docs/renderer.md). On other platforms (GPU), a plain vmap of ``plain`` (the per-view program
    without skipping), which is what they want."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    flags = jax.tree_util.tree_leaves(in_batched)
    xs = [x for x, b in zip(leaves, flags) if b]

    def rebuild(batched):
        it = iter(batched)
        return jax.tree_util.tree_unflatten(tree, [next(it) if b else x for x, b in zip(leaves, flags)])

    def cpu(*xs):
        return jax.lax.map(lambda xs: single(*rebuild(xs)), list(xs))

    def other(*xs):
        return jax.vmap(lambda *xs: plain(*rebuild(xs)))(*xs)

    out = jax.lax.platform_dependent(*xs, cpu=cpu, default=other) if cpu_map else other(*xs)
    return out, jax.tree_util.tree_map(lambda _: True, out)


def _with_batching(view, plain, cpu_map: bool):
    """``view`` (the skipping per-view program) with the batching rule above (custom_vmap)."""
    @jax.custom_batching.custom_vmap
    def batched_ok(*args):
        return view(*args)

    batched_ok.def_vmap(lambda axis_size, in_batched, *args: _batch_rule(batched_ok, plain, axis_size,
                                                                         in_batched, *args, cpu_map=cpu_map))
    return batched_ok


@functools.lru_cache(maxsize=None)
def _renderer(cfg: _Config):
    """The jitted renderer for one static configuration: custom_vjp (reverse mode through the plain
    per-view function) around custom_vmap (the batching rule above)."""
    view = functools.partial(_render_view, cfg, True)
    batched_ok = _with_batching(view, functools.partial(_render_view, cfg, False), cfg.cpu_map)

    @jax.custom_vjp
    def fn(g, cam, c2w):
        return batched_ok(g, cam, c2w)

    def fwd(g, cam, c2w):
        return jax.vjp(view, g, cam, c2w)

    fn.defvjp(fwd, lambda pullback, ct: pullback(ct))
    return jax.jit(fn)


@functools.lru_cache(maxsize=None)
def _contributor(cfg: _Config, weights):
    """The jitted `render_contributions` for one configuration and pixel-weight function (batched like
    `render`; not differentiable: it computes derivatives)."""
    return jax.jit(_with_batching(functools.partial(_contrib_view, cfg, weights, True),
                                  functools.partial(_contrib_view, cfg, weights, False), cfg.cpu_map))


# ------------------------------------------------------------------------------------------ public API


def _check_mode(mode):
    if mode not in MODES:
        raise ValueError(f"unknown render mode {mode!r}; use one of {MODES}")


def _as_arrays(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), tree)


def render(g, cam: Camera, c2w, mode: str = DEFAULT_MODE, *, near: float = NEAR, max_visible: int | None = None,
           max_fragments: int | None = None, n_bins: int = DEFAULT_BINS) -> Render:
    """Render Gaussians ``g`` from pose ``c2w [4, 4]`` with camera ``cam`` (module docstring).

    Args:
      g: `Gaussians` with ``means [N, 3]`` m, ``radii [N]`` m, ``opacity [N]``, ``novelty [N]``.
      cam: intrinsics; the output is ``[cam.height, cam.width]``.
      c2w: ``[4, 4]`` camera-to-world (OpenCV camera axes).
      mode: ``"fast"`` (the default, depth bins) or ``"exact"`` (per-pixel depth order exact).
      near: metres; Gaussians with z <= near are dropped.
      max_visible: ``exact`` only: at most this many Gaussians are sorted and expanded (default
        `default_capacity`).
      max_fragments: footprint cells expanded per view, rounded up to blocks of 16 (default
        `default_capacity`). Over a capacity the farthest Gaussians are dropped (module docstring).
      n_bins: ``fast`` only: depth bins per view.

    Returns: `Render` (novelty, alpha, depth), each ``[H, W]`` float32. jit-able, vmap-able over any
    argument and reverse-mode differentiable (not forward-mode); mode, near, bins and capacities are
    static (a new value compiles a new program). Raises ValueError for an unknown mode, a capacity < 1, a
    ``c2w`` not of shape ``[4, 4]``, and (concrete inputs, `checks`) a non-rigid or non-finite ``c2w`` or
    Gaussians with NaN, negative radii or opacity / novelty outside [0, 1].
    """
    _check_mode(mode)
    check_c2w(c2w, "render's c2w", batched=False)
    check_gaussians(g, "render's Gaussians")
    if int(n_bins) < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    _capacities(cam, g.means.shape[-2], max_visible, max_fragments)  # fail early on bad capacities
    cfg = _Config(mode=mode, near=float(near), max_visible=None if max_visible is None else int(max_visible),
                  max_fragments=None if max_fragments is None else int(max_fragments), n_bins=int(n_bins))
    return _renderer(cfg)(_as_arrays(g), _as_arrays(cam), jnp.asarray(c2w, jnp.float32))


def render_contributions(g, cam: Camera, c2w, weights, weight_args=None, mode: str = DEFAULT_MODE, *,
                         near: float = NEAR, max_visible: int | None = None, max_fragments: int | None = None,
                         n_bins: int = DEFAULT_BINS, only_novel: bool = False,
                         footprint: bool = True) -> Contributions:
    """Render view ``c2w [4, 4]`` and what each Gaussian gives it (`Contributions`), in one forward pass.

    The novelty image is linear in the Gaussians' novelty ``n``, and ``W = weights(render, weight_args)
    [H, W]`` may depend on the render's depth and alpha only (not on ``n``), so ``weighted_i = d/d n_i
    sum_p W(p) novelty(p)`` does not depend on ``n`` either: ``sum_p W novelty = <n, weighted>`` for every
    novelty. The render keeps its cells; once its images are done, a second pass over those cells sums
    ``W(p) x d novelty(p) / d n_i`` per fragment into its Gaussian: ``T_i alpha_i`` per pixel in exact mode,
    ``factor(bin_i, p) a_i(p)`` in fast mode (the bin's transmittance share, see the module docstring). It
    equals the VJP of `render` in ``n`` (tested) and costs less. ``footprint_i = sum_p
    alpha_i(p)`` comes from the same cells. In fast mode the returned render's novelty image is not
    computed (0): `weighted` replaces it.

    Args:
      weights: a hashable function ``(Render, weight_args) -> [H, W]`` (a module-level function; it is part
        of the compiled program's key), e.g. `gain.gain_weights` of the depth.
      weight_args: a pytree of arrays passed to ``weights`` (run-time values such as ``d_th``).
      mode, near, max_visible, max_fragments, n_bins: as for `render`.
      only_novel: contributions (weighted and footprint) only for the Gaussians whose novelty is > 0, 0 for
        the others; the second pass skips the chunks of cells that hold none of theirs. For callers whose
        novelty can only fall to 0 (the planner's view cache: a Gaussian at novelty 0 gains nothing in any
        beam), it gives the same numbers where they matter, bit for bit, for less work.
      footprint: False leaves the footprint out (0) for callers that use `weighted` only (the planner); the
        second pass then skips its sums, and `weighted` is the same.
    Returns: `Contributions` (render, weighted ``[N]``, footprint ``[N]``); jit- and vmap-able (batched as
    `render` is), not differentiable. Raises ValueError as `render` does.
    """
    _check_mode(mode)
    check_c2w(c2w, "render_contributions' c2w", batched=False)
    check_gaussians(g, "render_contributions' Gaussians")
    if int(n_bins) < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    _capacities(cam, g.means.shape[-2], max_visible, max_fragments)
    cfg = _Config(mode=mode, near=float(near), max_visible=None if max_visible is None else int(max_visible),
                  max_fragments=None if max_fragments is None else int(max_fragments), n_bins=int(n_bins),
                  only_novel=bool(only_novel), footprint=bool(footprint))
    return _contributor(cfg, weights)(_as_arrays(g), _as_arrays(cam), jnp.asarray(c2w, jnp.float32),
                                      _as_arrays(weight_args))


@functools.partial(jax.jit, static_argnames=("near", "max_fragments"))
def render_stats(g, cam: Camera, c2w, *, near: float = NEAR, max_fragments: int | None = None) -> RenderStats:
    """Capacity diagnostics of one view ``c2w [4, 4]`` for `fast` mode (`RenderStats`): what the view
    needs and what the fragment capacity keeps. vmap it over poses to size ``max_fragments``."""
    _, max_blocks = _capacities(cam, g.means.shape[-2], None, max_fragments)
    sc = _screen(g, cam, c2w, near)
    layout, live = _fast_layout(sc, max_blocks, 1, 0)
    return RenderStats(visible=jnp.sum(sc.visible.astype(jnp.int32)), fragments=jnp.sum(sc.kx * sc.ky),
                       blocks=jnp.sum(sc.blocks), kept=jnp.sum(live.astype(jnp.int32)), kept_blocks=layout.total)
