"""Input features of the occupancy model: normalised frame, point sampling, kNN scales, view harmonics.

All of it is pure JAX with static shapes (fixed-capacity buffers with validity masks), so it runs inside
the planner's single jit. The one exception is `sh_real`, a float64 numpy evaluation used once at import
to build the constant harmonics matrix (and by the tests as the direct evaluation).

Frame (what "inputs normalised to a local frame" means here). Every coordinate the network sees is in the
*scene-box frame*: ``x_n = (x - c) / r`` with ``c`` the scene-box centre and ``r = S / 2`` (S = mean extent of
the scene box, the paper's scene scale), world axes kept (Z up). We keep the world axes rather than
MACARONS' camera frame because our cameras never roll: the camera frame differs from the world only by
yaw and pitch, pitching would throw away the gravity prior (floors, roofs), and yaw equivariance is
learned instead from random yaw rotations in training (train.py). The isotropic scale keeps shapes
undistorted (a 250 x 10 x 20 m bridge stays thin) and makes scenes from 20 m to 250 m look alike.

Point sampling is by a hash of each point's coordinates, never by buffer slot, so every feature (and the
model's output) is invariant to permutations of the surface buffer, and a point's membership of a coarse
scale never changes as the map grows (predictions do not flicker from step to step). The hash is taken of
the *stored* world coordinates (`mapping.model_inputs` passes them as ``hash_points``): hashing the normalised
coordinates would make the subsets depend on the last bit of ``(x - c) / r``, which differs between jit and
eager evaluation. Sampling:
- scale s (s = 0, 1, 2) keeps the valid points whose hash is divisible by ``downsample ** s`` (an unbiased
  1 / downsample**s subsample), in a static buffer of ``ceil(1.1 C / downsample**s)`` slots;
- the global branch takes the ``G`` valid points of smallest (second) hash: a uniform random G-subset.

View state (SCONE / MACARONS): the directions from a query to every past camera centre are binned on the
sphere into 7 elevation x 14 azimuth bins (elevation from -90 to 90 deg, azimuth from -180 to 180 deg about
+Z from +X, equal-angle bins); the binary bin occupancy ``h_b`` is projected onto the 64 real spherical
harmonics of degree <= 7 by quadrature over the bins, ``c_lm = sum_b h_b Y_lm(w_b) dOmega_b``, with ``w_b``
the bin centre and ``dOmega_b`` its solid angle. Real SH without the Condon-Shortley phase, index
``l * l + l + m``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

N_ELEV_BINS = 7
N_AZIM_BINS = 14
N_VIEW_BINS = N_ELEV_BINS * N_AZIM_BINS
SH_DEGREE = 7
N_HARMONICS = (SH_DEGREE + 1) ** 2  # 64
SCALE_MARGIN = 1.1  # room for the binomial spread of a hash subsample's size

_UINT_MAX = np.uint32(0xFFFFFFFF)


# ---------------------------------------------------------------------------------------------- frame


def frame_from_box(scene_box) -> tuple[jax.Array, jax.Array]:
    """(centre ``[3]``, radius ``[]``) of the scene-box frame: centre of the box and r = S / 2 metres."""
    box = jnp.asarray(scene_box, jnp.float32)
    centre = 0.5 * (box[0] + box[1])
    radius = 0.5 * jnp.mean(box[1] - box[0])
    return centre, radius


def to_frame(points, centre, radius) -> jax.Array:
    """World points ``[..., 3]`` (metres) -> scene-box frame (dimensionless, box roughly in [-1, 1])."""
    return (jnp.asarray(points, jnp.float32) - centre) / radius


# ------------------------------------------------------------------------------------------- hashing


def _mix32(h: jax.Array) -> jax.Array:
    """murmur3's 32-bit finaliser: every output bit depends on every input bit."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def point_hash(points, salt: int = 0) -> jax.Array:
    """``[P]`` uint32 pseudo-random hash of the float32 bit patterns of ``points: [P, 3]``.

    Equal points get equal hashes, so sampling by hash does not depend on buffer order."""
    bits = jax.lax.bitcast_convert_type(jnp.asarray(points, jnp.float32), jnp.uint32)
    h = _mix32(bits[..., 0] ^ jnp.uint32(salt))
    h = _mix32(h ^ bits[..., 1] * jnp.uint32(0x9E3779B1))
    return _mix32(h ^ bits[..., 2] * jnp.uint32(0xC2B2AE3D))


def select_rows(hash_points, keep, size: int) -> tuple[jax.Array, jax.Array]:
    """Rows ``[size]`` of the kept points (``keep: [P]``), ordered by a second hash (salt 7) of
    ``hash_points: [P, 3]``, and their mask ``[size]``. Fewer kept points than ``size``: all of them, then masked
    rows; ``size > P`` pads with row 0, masked."""
    n = keep.shape[0]
    key = jnp.where(keep, point_hash(hash_points, salt=7), _UINT_MAX)
    if size > n:  # tiny buffers: pad so that shapes stay as asked
        key = jnp.concatenate([key, jnp.full((size - n,), _UINT_MAX)])
        keep = jnp.concatenate([keep, jnp.zeros((size - n,), bool)])
    order = jnp.argsort(key, stable=True)[:size]  # stable: equal hashes are equal points
    mask = keep[order]
    return jnp.where(mask, order, 0), mask


def scale_size(capacity: int, downsample: int, scale: int) -> int:
    """Static number of slots of scale ``scale`` for a buffer of ``capacity`` points."""
    if scale == 0:
        return capacity
    return int(math.ceil(SCALE_MARGIN * capacity / downsample ** scale))


def multiscale_rows(points, valid, n_scales: int, downsample: int, min_size: int = 16, hash_points=None):
    """Hash subsampling of the surface buffer, finest first.

    Args:
      points: ``[C, 3]``; valid: ``[C]`` bool; hash_points: ``[C, 3]`` the coordinates whose float bits are
      hashed (default ``points``; pass the stored world coordinates, see the module docstring).
    Returns:
      a list of ``n_scales`` pairs (rows ``[C_s]`` int32 into ``points``, mask ``[C_s]``), ``C_0 = C``; scale s
      keeps the valid points whose hash is divisible by ``downsample ** s``; each has at least ``min_size``
      slots (the kNN k).
    """
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    c = points.shape[0]
    hp = points if hash_points is None else jnp.asarray(hash_points, jnp.float32)
    h = point_hash(hp)
    out = []
    for s in range(n_scales):
        size = max(scale_size(c, downsample, s), min_size)
        if s == 0 and size == c:
            out.append((jnp.arange(c, dtype=jnp.int32), valid))  # kNN does not care about order: no sort
        else:
            keep = valid & (h % jnp.uint32(downsample ** s) == 0)
            out.append(select_rows(hp, keep, size))
    return out


def multiscale_points(points, valid, n_scales: int, downsample: int, min_size: int = 16, hash_points=None):
    """`multiscale_rows` gathered: a list of (points ``[C_s, 3]``, valid ``[C_s]``)."""
    points = jnp.asarray(points, jnp.float32)
    return [(points[rows], mask)
            for rows, mask in multiscale_rows(points, valid, n_scales, downsample, min_size, hash_points)]


def global_rows(points, valid, n: int, hash_points=None) -> tuple[jax.Array, jax.Array]:
    """Rows ``[n]`` of the ``n`` valid points of smallest second hash (a uniform random subset) and their
    mask ``[n]`` (fewer valid points than n: all of them, the rest masked)."""
    hp = jnp.asarray(points if hash_points is None else hash_points, jnp.float32)
    return select_rows(hp, jnp.asarray(valid, bool), n)


def global_subset(points, valid, n: int, hash_points=None) -> tuple[jax.Array, jax.Array]:
    """`global_rows` gathered: points ``[n, 3]`` and mask ``[n]``."""
    rows, mask = global_rows(points, valid, n, hash_points)
    return jnp.asarray(points, jnp.float32)[rows], mask


# ----------------------------------------------------------------------------------------------- kNN


KNN_QUERIES = 64  # queries per kNN step: their distance rows stay in cache (1024 at once ran slower)
KNN_BLOCK = 64    # points per block of the two-stage top-k


def knn(points, valid, queries, k: int) -> tuple[jax.Array, jax.Array]:
    """Exact k nearest valid points of each query, by brute force.

    Args:
      points: ``[P, 3]`` with P >= k; valid: ``[P]`` bool; queries: ``[Q, 3]``.
    Returns:
      ``idx: [Q, k]`` int32 rows of ``points``, nearest first; ``mask: [Q, k]`` bool, False where fewer than k
      points are valid (those idx are arbitrary).
    Distances use ``|q|^2 - 2 q.p + |p|^2`` (one matmul); in the scene-box frame coordinates are O(1), so the
    cancellation error (~1e-7) is far below point spacing. Queries go ``KNN_QUERIES`` at a time (memory is
    ``KNN_QUERIES x P`` floats per step). With more than ``8 k`` blocks of ``KNN_BLOCK`` points the top-k is
    two-stage and still exact: the k nearest points lie in the k blocks of smallest block minimum (a point
    in any other block has k closer points, one in each of those blocks), so the k best of those blocks'
    points, taken in index order, are the k best overall, ties to the lower index as in one `lax.top_k`.
    """
    points = jnp.asarray(points, jnp.float32)
    queries = jnp.asarray(queries, jnp.float32)
    if points.shape[0] < k:
        raise ValueError(f"kNN needs at least k = {k} point slots, got {points.shape[0]}")
    valid = jnp.asarray(valid, bool)
    n = queries.shape[0]
    if n <= KNN_QUERIES:
        return _knn_rows(points, valid, queries, k)
    steps = -(-n // KNN_QUERIES)
    padded = jnp.concatenate([queries, jnp.zeros((steps * KNN_QUERIES - n, 3), jnp.float32)])
    idx, mask = jax.lax.map(lambda q: _knn_rows(points, valid, q, k), padded.reshape(steps, KNN_QUERIES, 3))
    return idx.reshape(-1, k)[:n], mask.reshape(-1, k)[:n]


def _knn_rows(points, valid, queries, k: int) -> tuple[jax.Array, jax.Array]:
    """`knn` of a few queries at once (the distance rows of all of them)."""
    d2 = (jnp.sum(queries ** 2, -1)[:, None] - 2.0 * queries @ points.T + jnp.sum(points ** 2, -1)[None, :])
    d2 = jnp.where(valid[None, :], jnp.maximum(d2, 0.0), jnp.inf)
    q, p = d2.shape
    blocks = -(-p // KNN_BLOCK)
    if blocks <= 8 * k:  # up to 8 k blocks (8192 points at k = 16) one top-k is faster (measured)
        neg, idx = jax.lax.top_k(-d2, k)
        return idx.astype(jnp.int32), jnp.isfinite(neg)
    if blocks * KNN_BLOCK != p:
        d2 = jnp.concatenate([d2, jnp.full((q, blocks * KNN_BLOCK - p), jnp.inf, jnp.float32)], 1)
    d2 = d2.reshape(q, blocks, KNN_BLOCK)
    _, best_blocks = jax.lax.top_k(-jnp.min(d2, -1), k)
    best_blocks = jnp.sort(best_blocks, -1)  # index order, so that ties go to the lower index
    cand = jnp.take_along_axis(d2, best_blocks[..., None], axis=1).reshape(q, k * KNN_BLOCK)
    neg, pos = jax.lax.top_k(-cand, k)
    rows = best_blocks[:, :, None] * KNN_BLOCK + jnp.arange(KNN_BLOCK, dtype=jnp.int32)
    idx = jnp.take_along_axis(rows.reshape(q, -1), pos, axis=1)
    return idx.astype(jnp.int32), jnp.isfinite(neg)


def neighbour_offsets(scales, queries, k: int) -> tuple[jax.Array, jax.Array]:
    """Offsets neighbour - query at every scale.

    Args:
      scales: output of `multiscale_points`; queries: ``[Q, 3]``.
    Returns:
      ``offsets: [Q, S, k, 3]`` (0 where masked) and ``mask: [Q, S, k]``.
    """
    offs, masks = [], []
    for pts, val in scales:
        idx, mask = knn(pts, val, queries, k)
        off = pts[idx] - queries[:, None, :]
        offs.append(jnp.where(mask[..., None], off, 0.0))
        masks.append(mask)
    return jnp.stack(offs, 1), jnp.stack(masks, 1)


def neighbour_rows(points, scale_rows, queries, k: int) -> tuple[jax.Array, jax.Array]:
    """Like `neighbour_offsets` but returns rows ``[Q, S, k]`` into the full buffer ``points: [C, 3]`` (and the
    mask ``[Q, S, k]``); ``scale_rows`` is the output of `multiscale_rows`. Used to cache neighbour sets,
    which do not change when the points and queries are rotated together."""
    rows_all, masks = [], []
    for rows, mask in scale_rows:
        idx, m = knn(points[rows], mask, queries, k)
        rows_all.append(rows[idx])
        masks.append(m)
    return jnp.stack(rows_all, 1), jnp.stack(masks, 1)


def offsets_from_rows(points, rows, mask, queries) -> jax.Array:
    """``[Q, S, k, 3]`` offsets ``points[rows] - query`` (0 where masked)."""
    off = points[rows] - queries[:, None, None, :]
    return jnp.where(mask[..., None], off, 0.0)


# ----------------------------------------------------------------------------------- view harmonics


def bin_edges_deg() -> tuple[np.ndarray, np.ndarray]:
    """Elevation edges ``[8]`` and azimuth edges ``[15]`` in degrees."""
    return np.linspace(-90.0, 90.0, N_ELEV_BINS + 1), np.linspace(-180.0, 180.0, N_AZIM_BINS + 1)


def bin_centres_deg() -> tuple[np.ndarray, np.ndarray]:
    """(elevation, azimuth) ``[98]`` in degrees of every view bin centre, bin b = i_elev * 14 + i_azim."""
    e, a = bin_edges_deg()
    ec, ac = 0.5 * (e[1:] + e[:-1]), 0.5 * (a[1:] + a[:-1])
    E, A = np.meshgrid(ec, ac, indexing="ij")
    return E.reshape(-1), A.reshape(-1)


def bin_solid_angles() -> np.ndarray:
    """``[98]`` steradians of every view bin (they sum to 4 pi)."""
    e, a = np.deg2rad(bin_edges_deg()[0]), np.deg2rad(bin_edges_deg()[1])
    band = np.sin(e[1:]) - np.sin(e[:-1])
    return (band[:, None] * np.diff(a)[None, :]).reshape(-1)


def sh_real(degree: int, polar, azimuth) -> np.ndarray:
    """Real spherical harmonics ``[..., (degree + 1)^2]`` (float64) at polar angle (from +Z) / azimuth in
    radians; ``Y_l0 = N_l0 P_l``, ``Y_lm = sqrt(2) N_lm P_l^m cos(m phi)`` (m > 0),
    ``Y_l,-m = sqrt(2) N_lm P_l^m sin(m phi)``, ``N_lm = sqrt((2l+1)/(4 pi) (l-m)!/(l+m)!)``, P without the
    Condon-Shortley phase; orthonormal on the sphere. Standard recurrences in m then l."""
    x = np.cos(np.asarray(polar, np.float64))
    phi = np.asarray(azimuth, np.float64)
    s = np.sqrt(np.maximum(0.0, 1.0 - x * x))
    out = np.zeros(x.shape + ((degree + 1) ** 2,))
    pmm = np.ones_like(x)
    for m in range(degree + 1):
        if m > 0:
            pmm = pmm * (2 * m - 1) * s  # P_m^m = (2m-1)!! s^m
        p_prev, p = np.zeros_like(x), pmm
        for l in range(m, degree + 1):
            if l == m + 1:
                p_prev, p = p, x * (2 * m + 1) * pmm
            elif l > m + 1:
                p_prev, p = p, ((2 * l - 1) * x * p - (l + m - 1) * p_prev) / (l - m)
            norm = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
            if m == 0:
                out[..., l * l + l] = norm * p
            else:
                out[..., l * l + l + m] = math.sqrt(2.0) * norm * p * np.cos(m * phi)
                out[..., l * l + l - m] = math.sqrt(2.0) * norm * p * np.sin(m * phi)
    return out


def _harmonics_matrix() -> np.ndarray:
    e, a = bin_centres_deg()
    return (sh_real(SH_DEGREE, np.deg2rad(90.0 - e), np.deg2rad(a)) * bin_solid_angles()[:, None]).astype(np.float32)


HARMONICS_MATRIX = _harmonics_matrix()  # [98, 64]: row b = Y(w_b) dOmega_b


def view_bins(queries, cameras, camera_valid) -> jax.Array:
    """``[Q, 98]`` float32 in {0, 1}: which direction bins, seen from each query, hold a past camera.

    Args:
      queries: ``[Q, 3]``; cameras: ``[K, 3]`` camera centres (same frame); camera_valid: ``[K]`` bool.
    """
    d = jnp.asarray(cameras, jnp.float32)[None, :, :] - jnp.asarray(queries, jnp.float32)[:, None, :]
    elev = jnp.arctan2(d[..., 2], jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2))
    azim = jnp.arctan2(d[..., 1], d[..., 0])
    ie = jnp.clip(jnp.floor((elev + 0.5 * jnp.pi) / (jnp.pi / N_ELEV_BINS)), 0, N_ELEV_BINS - 1)
    ia = jnp.clip(jnp.floor((azim + jnp.pi) / (2 * jnp.pi / N_AZIM_BINS)), 0, N_AZIM_BINS - 1)
    b = (ie * N_AZIM_BINS + ia).astype(jnp.int32)  # [Q, K]
    q = jnp.broadcast_to(jnp.arange(b.shape[0])[:, None], b.shape)
    w = jnp.broadcast_to(jnp.asarray(camera_valid, jnp.float32)[None, :], b.shape)
    return jnp.zeros((b.shape[0], N_VIEW_BINS), jnp.float32).at[q, b].max(w)  # scatter: no [Q, K, 98] one-hot


def view_harmonics(queries, cameras, camera_valid) -> jax.Array:
    """``[Q, 64]`` SH coefficients of the binned view state (see the module docstring)."""
    return view_bins(queries, cameras, camera_valid) @ jnp.asarray(HARMONICS_MATRIX)
