"""The occupancy network: a Flax (NNX) multi-scale point transformer after MACARONS' SconeOcc (the paper).

``P(x occupied | S_t, C_t)`` for query points x, from the reconstructed surface cloud ``S_t`` (a fixed-capacity
buffer with a validity mask) and the camera history ``C_t``. Structure (dimensions from `OccupancyConfig`):

- global branch, once per map: G surface points -> point embedding (Linear 3 -> d-3, GELU, Linear, concat
  xyz = d) -> pre-LayerNorm transformer blocks -> pooling (LayerNorm, Linear to F/2, concat masked max-pool
  and mean-pool) -> F_g;
- local branch, per query and per scale s = 0, 1, 2: the k nearest neighbours (``local_k``: 8 in the shipped
  ``small`` preset, 16 in the paper's) in the surface cloud
  hash-subsampled by ``downsample ** s``, as offsets neighbour - query (plus their length), each scale its
  own embedding + transformer + pooling -> F_l;
- query embedding MLP of the query position;
- view-state harmonics (64 numbers, `features.view_harmonics`);
- head MLP on the concatenation -> one logit; the probability is its sigmoid (SconeOcc ends with a GELU and
  no sigmoid; we want a probability). Besides the paper's inputs the head sees the share of valid
  neighbours at each scale (3 numbers), so "no surface nearby yet" is not confused with "surface far",
  and (``evidence_features``) the query's carving evidence, ``log(1 + n_free)``, ``log(1 + n_surface)`` and
  their two indicators (4 numbers; `mapping.update_map`'s counts, zeros = never observed). Without them the
  model must re-derive from points and camera directions what the map already knows (that a ray passed
  through the query); with the paper's inputs only it barely beat carving on held-out scenes
  (docs/occupancy.md). Training drops the evidence of 30 % of the queries, so the model also predicts from
  geometry alone (used by the online step and for points that are not proxies).

All coordinates are in the scene-box frame of `features` (centre of the scene box, unit = S / 2, world axes);
local offsets are multiplied by ``local_gain / sqrt(downsample) ** s`` so that the neighbour spacing of every
scale is O(1) for the first layer (a 2-D surface subsampled by ``downsample`` has sqrt(downsample) times the
spacing). Attention and pooling are masked and carry no positional encoding: the output is invariant to
the order of the points.

Use: ``model = OccupancyNet(cfg, nnx.Rngs(0)); graphdef, params = nnx.split(model)``; the pure
`predict_logits(graphdef, params, cfg, ...)` takes ``params`` as a pytree through jit / scan / grad.
Checkpoints: `save_checkpoint` / `load_checkpoint` (msgpack weights + JSON config with a sha256).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from flax import serialization

from ..share import axis_devices, share_out
from . import features as F

CHECKPOINT_FORMAT = "magijax-occupancy-v1"
N_EVIDENCE = 4  # evidence features per query


@dataclasses.dataclass(frozen=True)
class OccupancyConfig:
    """Static dimensions of `OccupancyNet` (hashable: a jit static argument).

    Attributes:
      name: preset name.
      global_points: G, surface points in the global branch.
      global_dim, global_blocks, global_heads, global_qk, global_ffn, global_out: token width, number of
        transformer blocks, heads, q/k width per head, FFN hidden width, pooled feature width F_g.
      local_k: neighbours per scale.  local_scales: number of scales.  downsample: subsampling factor
        between consecutive scales.  local_gain: offset multiplier of scale 0 (see module docstring).
      local_dim, local_blocks, local_heads, local_qk, local_ffn, local_out: as for global, per scale.
      query_hidden: widths of the query-embedding MLP (the last is its output).
      head_hidden: hidden widths of the head MLP.
      chunk: queries per chunk in `predict_logits` (memory ~ chunk x capacity floats for the kNN).
      evidence_features: the head also sees the query's carving evidence (module docstring).
    """

    name: str = "small"  # the defaults are the 16-neighbour recipe; `SMALL` is it with local_k = 8
    global_points: int = 256
    global_dim: int = 64
    global_blocks: int = 2
    global_heads: int = 2
    global_qk: int = 16
    global_ffn: int = 128
    global_out: int = 128
    local_k: int = 16
    local_scales: int = 3
    downsample: int = 4
    local_gain: float = 8.0
    local_dim: int = 32
    local_blocks: int = 1
    local_heads: int = 2
    local_qk: int = 16
    local_ffn: int = 64
    local_out: int = 64
    query_hidden: tuple[int, ...] = (32, 64, 64)
    head_hidden: tuple[int, ...] = (128, 64)
    chunk: int = 1024
    evidence_features: bool = True

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["query_hidden"], d["head_hidden"] = list(self.query_hidden), list(self.head_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "OccupancyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown occupancy config keys {sorted(unknown)}")
        d = dict(d)
        for key in ("query_hidden", "head_hidden"):
            if key in d:
                d[key] = tuple(int(v) for v in d[key])
        return cls(**d)

    @property
    def head_in(self) -> int:
        return (self.global_out + self.local_scales * (self.local_out + 1) + self.query_hidden[-1]
                + F.N_HARMONICS + (N_EVIDENCE if self.evidence_features else 0))


# The paper's SconeOcc sizes (2048 global points, 128-wide tokens, 2 blocks, 4 heads x 32, 512/256 features,
# query MLP 128-256-512, head 512-256), with ds = int(sqrt(N / 128)) for N ~ 16k points. The paper does not
# give the local transformers' FFN width: 128 lands on its quoted 2.26 M parameters (2.26 M here).
PAPER = OccupancyConfig(name="paper", global_points=2048, global_dim=128, global_blocks=2, global_heads=4,
                        global_qk=32, global_ffn=256, global_out=512, local_k=16, local_scales=3, downsample=11,
                        local_gain=8.0, local_dim=128, local_blocks=2, local_heads=4, local_qk=32,
                        local_ffn=128, local_out=256, query_hidden=(128, 256, 512), head_hidden=(512, 256),
                        chunk=512)
# CPU preset: the same structure, thin, with 8 neighbours per scale (the shipped checkpoint; trained as the
# 16-neighbour recipe's `--local-k 8` variant, hence its name; docs/occupancy.md, "The shipped checkpoint").
SMALL = OccupancyConfig(name="small-k8", local_k=8)
PRESETS = {"paper": PAPER, "small": SMALL}


def preset(name: str) -> OccupancyConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown occupancy preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


# ------------------------------------------------------------------------------------------- modules


def _masked_pool(x, mask):
    """Concat of masked max and mean over axis -2: ``[..., n, f]``, ``[..., n]`` -> ``[..., 2f]`` (0 if none)."""
    m = mask[..., None]
    mx = jnp.max(jnp.where(m, x, -jnp.inf), axis=-2)
    mx = jnp.where(jnp.any(mask, -1)[..., None], mx, 0.0)
    mean = jnp.sum(jnp.where(m, x, 0.0), -2) / jnp.maximum(jnp.sum(m, -2), 1.0)
    return jnp.concatenate([mx, mean], -1)


class Attention(nnx.Module):
    """Masked multi-head self-attention over the token axis -2 of ``[..., n, d]``."""

    def __init__(self, dim: int, heads: int, qk: int, rngs: nnx.Rngs):
        if dim % heads:
            raise ValueError(f"token width {dim} must be divisible by heads {heads}")
        self.heads, self.qk = heads, qk
        self.q = nnx.Linear(dim, heads * qk, use_bias=False, rngs=rngs)
        self.k = nnx.Linear(dim, heads * qk, use_bias=False, rngs=rngs)
        self.v = nnx.Linear(dim, dim, use_bias=False, rngs=rngs)
        self.o = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x, mask):
        *batch, n, d = x.shape
        h = self.heads
        q = self.q(x).reshape(*batch, n, h, self.qk)
        k = self.k(x).reshape(*batch, n, h, self.qk)
        v = self.v(x).reshape(*batch, n, h, d // h)
        logits = jnp.einsum("...ihc,...jhc->...hij", q, k) / math.sqrt(self.qk)
        logits = jnp.where(mask[..., None, None, :], logits, -1e9)  # finite: all-masked rows stay finite
        w = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("...hij,...jhc->...ihc", w, v).reshape(*batch, n, d)
        return self.o(out)


class Block(nnx.Module):
    """Pre-LayerNorm transformer block: ``x + MHA(LN x)``, then ``x + FFN(LN x)``."""

    def __init__(self, dim: int, heads: int, qk: int, ffn: int, rngs: nnx.Rngs):
        self.ln1 = nnx.LayerNorm(dim, rngs=rngs)
        self.attn = Attention(dim, heads, qk, rngs)
        self.ln2 = nnx.LayerNorm(dim, rngs=rngs)
        self.ff1 = nnx.Linear(dim, ffn, rngs=rngs)
        self.ff2 = nnx.Linear(ffn, dim, rngs=rngs)

    def __call__(self, x, mask):
        x = x + self.attn(self.ln1(x), mask)
        return x + self.ff2(jax.nn.gelu(self.ff1(self.ln2(x))))


class PointSetEncoder(nnx.Module):
    """Point embedding -> transformer blocks -> masked max/mean pooling: ``[..., n, c]`` -> ``[..., out]``.

    The embedding is Linear c -> d-c, GELU, Linear d-c -> d-c, then the raw c inputs are concatenated back."""

    def __init__(self, in_dim, dim, blocks, heads, qk, ffn, out, rngs: nnx.Rngs):
        if out % 2:
            raise ValueError(f"pooled width {out} must be even (max and mean halves)")
        self.embed1 = nnx.Linear(in_dim, dim - in_dim, rngs=rngs)
        self.embed2 = nnx.Linear(dim - in_dim, dim - in_dim, rngs=rngs)
        self.blocks = nnx.List([Block(dim, heads, qk, ffn, rngs) for _ in range(blocks)])
        self.ln = nnx.LayerNorm(dim, rngs=rngs)
        self.pool = nnx.Linear(dim, out // 2, rngs=rngs)

    def __call__(self, x, mask):
        x = jnp.concatenate([self.embed2(jax.nn.gelu(self.embed1(x))), x], -1)
        for block in self.blocks:
            x = block(x, mask)
        return _masked_pool(self.pool(self.ln(x)), mask)


class MLP(nnx.Module):
    """Linear layers with GELU between them (none after the last)."""

    def __init__(self, widths, rngs: nnx.Rngs):
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(widths[:-1], widths[1:])])

    def __call__(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = jax.nn.gelu(x)
        return x


class OccupancyNet(nnx.Module):
    """SconeOcc-style occupancy network (module docstring). Inputs in the scene-box frame."""

    def __init__(self, cfg: OccupancyConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        self.global_enc = PointSetEncoder(3, cfg.global_dim, cfg.global_blocks, cfg.global_heads, cfg.global_qk,
                                          cfg.global_ffn, cfg.global_out, rngs)
        self.local_enc = nnx.List([
            PointSetEncoder(4, cfg.local_dim, cfg.local_blocks, cfg.local_heads, cfg.local_qk, cfg.local_ffn,
                            cfg.local_out, rngs) for _ in range(cfg.local_scales)])
        self.query_mlp = MLP((3, *cfg.query_hidden), rngs)
        self.head = MLP((cfg.head_in, *cfg.head_hidden, 1), rngs)

    def encode_global(self, points, mask):
        """``points: [G, 3]``, ``mask: [G]`` -> global feature ``[F_g]``."""
        return self.global_enc(points, mask)

    def decode(self, global_feat, offsets, mask, queries, harmonics, evidence=None):
        """Logits ``[Q]`` from ``global_feat: [F_g]``, ``offsets: [Q, S, k, 3]``, ``mask: [Q, S, k]``,
        ``queries: [Q, 3]``, ``harmonics: [Q, 64]`` and ``evidence: [Q, 2]`` carving counts (n_free,
        n_surface; None = all zero, never observed)."""
        cfg = self.cfg
        feats = [jnp.broadcast_to(global_feat, (queries.shape[0], global_feat.shape[-1]))]
        for s, enc in enumerate(self.local_enc):
            gain = cfg.local_gain / math.sqrt(cfg.downsample) ** s
            off = offsets[:, s] * gain
            tokens = jnp.concatenate([off, jnp.sqrt(jnp.sum(off ** 2, -1, keepdims=True) + 1e-12)], -1)
            feats.append(enc(tokens, mask[:, s]))
            feats.append(jnp.mean(mask[:, s], -1, keepdims=True).astype(jnp.float32))
        feats.append(self.query_mlp(queries))
        feats.append(harmonics * (F.N_VIEW_BINS / (4.0 * math.pi)))  # per-bin weights ~ 1
        if cfg.evidence_features:
            feats.append(evidence_features(evidence, queries.shape[0]))
        return self.head(jnp.concatenate(feats, -1))[:, 0]

    def __call__(self, global_points, global_mask, offsets, mask, queries, harmonics, evidence=None):
        return self.decode(self.encode_global(global_points, global_mask), offsets, mask, queries, harmonics,
                           evidence)


def evidence_features(evidence, n: int) -> jax.Array:
    """``[n, 4]`` head inputs from carving counts ``evidence: [n, 2]`` (n_free, n_surface) or None (zeros)."""
    if evidence is None:
        return jnp.zeros((n, N_EVIDENCE), jnp.float32)
    e = jnp.maximum(jnp.asarray(evidence, jnp.float32), 0.0)
    return jnp.concatenate([jnp.log1p(e), (e > 0).astype(jnp.float32)], -1)


def init_model(cfg: OccupancyConfig, seed: int = 0) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, params) of a freshly initialised model."""
    return nnx.split(OccupancyNet(cfg, nnx.Rngs(seed)))


@functools.lru_cache(maxsize=8)
def _abstract_model(cfg: OccupancyConfig) -> tuple[nnx.GraphDef, nnx.State]:
    return nnx.split(nnx.eval_shape(lambda: OccupancyNet(cfg, nnx.Rngs(0))))


def abstract_model(cfg: OccupancyConfig) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, params as ShapeDtypeStructs), no computation. Traced once per config (about 1.4 s on a
    2-core CPU, paid by every checkpoint load before); each call gets its own copy of the state's containers."""
    graphdef, abstract = _abstract_model(cfg)
    return graphdef, jax.tree_util.tree_map(lambda x: x, abstract)


def count_params(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))


# ----------------------------------------------------------------------------------- full prediction


def predict_logits(graphdef, params, cfg: OccupancyConfig, points, valid, cameras, camera_valid, queries,
                   chunk: int | None = None, evidence=None, hash_points=None, axis: str | None = None) -> jax.Array:
    """Occupancy logits ``[Q]`` of ``queries: [Q, 3]`` given one map, all in the scene-box frame;
    ``evidence: [Q, 2]`` carving counts of the queries (None: never observed); ``hash_points: [C, 3]`` the
    coordinates hashed for point sampling (default ``points``; `mapping.model_inputs` gives the world buffer).

    Pure and jit-able; ``params`` is a pytree (differentiable). The global feature is computed once; the
    queries go through `lax.map` in chunks of ``chunk`` (default ``cfg.chunk``) so that 50k queries fit in
    memory on CPU (the kNN distance matrix of a chunk is ``chunk x C`` floats). ``axis``: a `jax.shard_map`
    mesh axis this runs replicated over; its devices then share out the chunks (`share.share_out`), with
    the same logits.
    """
    model = nnx.merge(graphdef, params)
    points = jnp.asarray(points, jnp.float32)
    queries = jnp.asarray(queries, jnp.float32)
    gp, gm = F.global_subset(points, valid, cfg.global_points, hash_points)
    gfeat = model.encode_global(gp, gm)
    # the per-scale subsampling is the same for every chunk: do it once, outside the loop
    scales = F.multiscale_points(points, valid, cfg.local_scales, cfg.downsample, cfg.local_k, hash_points)

    n = queries.shape[0]
    ev = jnp.zeros((n, 2), jnp.float32) if evidence is None else jnp.asarray(evidence, jnp.float32)

    def one(args):
        qc, ec = args
        offsets, mask = F.neighbour_offsets(scales, qc, cfg.local_k)
        return model.decode(gfeat, offsets, mask, qc, F.view_harmonics(qc, cameras, camera_valid), ec)

    chunk = min(cfg.chunk if chunk is None else int(chunk), n)
    n_chunks = -(-n // chunk)
    if n_chunks == 1:
        return one((queries, ev))
    pad = n_chunks * chunk - n
    if pad:
        queries = jnp.concatenate([queries, jnp.zeros((pad, 3), jnp.float32)])
        ev = jnp.concatenate([ev, jnp.zeros((pad, 2), jnp.float32)])
    queries, ev = queries.reshape(n_chunks, chunk, 3), ev.reshape(n_chunks, chunk, 2)
    if axis_devices(axis) > 1:
        return share_out(lambda i: one((queries[i], ev[i])), n_chunks, n_chunks, axis).reshape(-1)[:n]
    return jax.lax.map(one, (queries, ev)).reshape(-1)[:n]


# ------------------------------------------------------------------------------------- checkpoints


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def config_hash(cfg: OccupancyConfig) -> str:
    return _sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode())[:16]


def checkpoint_paths(path) -> tuple[Path, Path]:
    """(weights ``<stem>.msgpack``, config ``<stem>.json``) of a checkpoint path given with either suffix
    or none."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".msgpack", ".json") else p
    return stem.with_suffix(".msgpack"), stem.with_suffix(".json")


def save_checkpoint(path, cfg: OccupancyConfig, params, meta: dict | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.msgpack`` (flax msgpack of the params' pure dict) and ``<stem>.json`` (format, config,
    config hash, sha256 of the weights file, parameter count, ``meta``). Returns both paths."""
    wpath, cpath = checkpoint_paths(path)
    wpath.parent.mkdir(parents=True, exist_ok=True)
    pure = params.to_pure_dict() if hasattr(params, "to_pure_dict") else params
    pure = jax.tree_util.tree_map(np.asarray, pure)
    data = serialization.msgpack_serialize(pure)
    wpath.write_bytes(data)
    info = {"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "config_hash": config_hash(cfg),
            "weights_file": wpath.name, "weights_sha256": _sha256(data),
            "n_params": count_params(pure), "meta": meta or {}}
    cpath.write_text(json.dumps(info, indent=1, sort_keys=True))
    return wpath, cpath


def read_checkpoint_info(path) -> dict:
    """The JSON side of a checkpoint, validated (clear ValueError / FileNotFoundError naming the file)."""
    _, cpath = checkpoint_paths(path)
    if not cpath.exists():
        raise FileNotFoundError(f"occupancy checkpoint config {cpath} not found")
    try:
        info = json.loads(cpath.read_text())
        if info.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format is {info.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
        OccupancyConfig.from_dict(info["config"])
        for key in ("config_hash", "weights_sha256", "weights_file"):
            info[key]  # noqa: B018 - presence check
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"occupancy checkpoint config {cpath} is corrupt or not a magijax checkpoint: {e}") from e
    return info


def load_checkpoint(path, expect: OccupancyConfig | None = None) -> tuple[OccupancyConfig, nnx.GraphDef, Any, dict]:
    """Load and verify a checkpoint written by `save_checkpoint`.

    Checks, each failing with a ValueError that names the file: the JSON parses and has the magijax format;
    its config matches ``expect`` (if given) and its own hash; the weights file's sha256 matches; the weights
    have exactly the model's tree structure, shapes and dtypes, and are finite.
    Returns (config, graphdef, params, info).
    """
    info = read_checkpoint_info(path)
    wpath, cpath = checkpoint_paths(path)
    cfg = OccupancyConfig.from_dict(info["config"])
    if info["config_hash"] != config_hash(cfg):
        raise ValueError(f"occupancy checkpoint {cpath}: config hash {info['config_hash']} does not match its "
                         f"config ({config_hash(cfg)}); the file was edited or is corrupt")
    if expect is not None and expect != cfg:
        diff = {k: (v, getattr(cfg, k)) for k, v in expect.to_dict().items() if cfg.to_dict()[k] != v}
        raise ValueError(f"occupancy checkpoint {cpath} was trained with another config; "
                         f"differences (expected, found): {diff}")
    if not wpath.exists():
        raise FileNotFoundError(f"occupancy checkpoint weights {wpath} not found (config {cpath})")
    data = wpath.read_bytes()
    if _sha256(data) != info["weights_sha256"]:
        raise ValueError(f"occupancy checkpoint weights {wpath} are corrupt: sha256 does not match {cpath}")
    try:
        pure = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several types on garbage
        raise ValueError(f"occupancy checkpoint weights {wpath} cannot be decoded: {e}") from e
    graphdef, abstract = abstract_model(cfg)
    want = abstract.to_pure_dict()
    got_def, want_def = jax.tree_util.tree_structure(pure), jax.tree_util.tree_structure(want)
    if got_def != want_def:
        raise ValueError(f"occupancy checkpoint weights {wpath} do not have the model's structure")
    for a, b in zip(jax.tree_util.tree_leaves(pure), jax.tree_util.tree_leaves(want)):
        if tuple(a.shape) != tuple(b.shape) or a.dtype != b.dtype:
            raise ValueError(f"occupancy checkpoint weights {wpath}: a tensor is {a.shape} {a.dtype}, the model "
                             f"expects {b.shape} {b.dtype}")
    bad = [jax.tree_util.keystr(k) for k, a in jax.tree_util.tree_leaves_with_path(pure) if not np.all(np.isfinite(a))]
    if bad:
        raise ValueError(f"occupancy checkpoint weights {wpath} hold NaN or inf in {', '.join(bad[:3])}"
                         f"{' ...' if len(bad) > 3 else ''}; the training run diverged: use an earlier checkpoint")
    params = jax.tree_util.tree_map(jnp.asarray, pure)
    state = nnx.State(abstract)
    nnx.replace_by_pure_dict(state, params)
    return cfg, graphdef, state, info
