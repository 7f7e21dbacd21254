"""Training of the occupancy model: offline pretraining on cached examples and the online carving step.

Offline (`train`): AdamW (optax) with linear warm-up and cosine decay, gradient clipping, BCE on logits.
Each jitted step draws ``batch_examples`` examples and ``queries_per_example`` of their queries (half
uniform, half near the surface), rotates each example by a random yaw about the scene-box centre, mirrors it
in X half of the time and shifts it by up to ``translate`` in X and Y (neighbour sets are cached and do not
change under these maps; the shift keeps absolute positions from identifying a training scene), drops the
carving evidence of ``evidence_dropout`` of the queries, builds the offsets and view harmonics from the
moved points, and takes one AdamW step on the BCE against labels smoothed by ``label_smoothing`` (the first
runs were overconfident on held-out scenes, docs/occupancy.md). Metrics on the validation split
(scenes never trained on): BCE, IoU at 0.5 (occupied = p > 0.5), precision and recall of occupied near-surface
queries, for the model and for the `carving` baseline on the same queries. The run checkpoints its whole
state (params, optimizer, step, key, history) every few minutes and resumes from it.

Online (`make_online_train_step`): one optax step on self-supervised carving labels of the proxies, pure and
jit-able, so that the planner can train and query in one compiled step.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from .. import share
from ..version import code_version
from . import features as F
from .mapping import EVIDENCE_CLASSES, MapState, carving_labels, carving_probability, evidence_class, model_inputs
from .model import OccupancyConfig, predict_logits

BCE_EPS = 1e-4  # probabilities are clipped to [eps, 1 - eps] in reported BCE (carving predicts hard 0 / 1)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Offline training settings."""

    steps: int = 4000
    batch_examples: int = 8
    queries_per_example: int = 512
    lr: float = 2e-3
    warmup: int = 150
    weight_decay: float = 0.05
    clip: float = 1.0
    seed: int = 0
    augment: bool = True
    translate: float = 0.3       # max XY shift, scene-box units (S / 2)
    evidence_dropout: float = 0.3
    label_smoothing: float = 0.05  # targets 0.025 / 0.975: held-out scenes punish overconfidence
    occupied_weight: float = 1.0  # loss weight of the occupied queries without ray evidence (never seen or
    #                               occluded; 1 = unweighted): > 1 moves the 0.5 decision towards "occupied"
    eval_every: int = 500
    eval_examples: int = 96      # validation examples used by the periodic evaluations (all at the end)
    checkpoint_every_s: float = 180.0

    def __post_init__(self):
        if not self.occupied_weight > 0:
            raise ValueError(f"occupied_weight must be > 0, got {self.occupied_weight}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_optimizer(tcfg: TrainConfig) -> optax.GradientTransformation:
    sched = optax.warmup_cosine_decay_schedule(0.0, tcfg.lr, tcfg.warmup, max(tcfg.steps, tcfg.warmup + 1),
                                               end_value=0.05 * tcfg.lr)
    return optax.chain(optax.clip_by_global_norm(tcfg.clip),
                       optax.adamw(sched, weight_decay=tcfg.weight_decay))


def bce_with_logits(logits, labels, weights=None) -> jax.Array:
    """Mean binary cross-entropy (nats) of ``logits [..]`` against ``labels [..]`` in {0, 1}, optionally weighted."""
    loss = optax.sigmoid_binary_cross_entropy(logits, labels)
    if weights is None:
        return jnp.mean(loss)
    return jnp.sum(loss * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def query_loss(tcfg: TrainConfig, logits, labels, n_free, n_surface) -> jax.Array:
    """The offline loss of one example's queries: BCE of ``logits [q]`` against ``labels [q]`` in {0, 1}
    smoothed by ``tcfg.label_smoothing``, the occupied queries without ray evidence (``n_free == n_surface
    == 0``: never seen or occluded) weighted ``tcfg.occupied_weight`` and the rest 1 (a weighted mean)."""
    label = jnp.asarray(labels, jnp.float32)
    target = label * (1.0 - tcfg.label_smoothing) + 0.5 * tcfg.label_smoothing
    if tcfg.occupied_weight == 1.0:
        return bce_with_logits(logits, target)
    unobserved = (jnp.asarray(n_free) == 0) & (jnp.asarray(n_surface) == 0)
    return bce_with_logits(logits, target, 1.0 + (tcfg.occupied_weight - 1.0) * label * unobserved)


# ------------------------------------------------------------------------------------ cached batches


def _augment(key, translate: float) -> tuple[jax.Array, jax.Array]:
    """A random yaw rotation, mirrored in X half of the time, ``[3, 3]``, and an XY shift ``[3]``."""
    k1, k2, k3 = jax.random.split(key, 3)
    a = jax.random.uniform(k1, (), minval=0.0, maxval=2 * jnp.pi)
    c, s = jnp.cos(a), jnp.sin(a)
    rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    flip = jnp.where(jax.random.bernoulli(k2), -1.0, 1.0)
    shift = jax.random.uniform(k3, (3,), minval=-translate, maxval=translate) * jnp.array([1.0, 1.0, 0.0])
    return rot * jnp.array([flip, 1.0, 1.0])[None, :], shift


def example_evidence(ex: dict, q_idx) -> jax.Array:
    """``[q, 2]`` cached carving counts (n_free, n_surface) of queries ``q_idx``."""
    return jnp.stack([ex["n_free"][q_idx], ex["n_surface"][q_idx]], -1).astype(jnp.float32)


def example_logits(graphdef, params, cfg: OccupancyConfig, ex: dict, q_idx, mat=None, shift=None,
                   evidence_keep=None) -> jax.Array:
    """Logits ``[q]`` of queries ``q_idx`` of one cached example (`data.make_example` arrays), optionally with
    all coordinates mapped by ``x -> mat x + shift`` (``mat: [3, 3]``, ``shift: [3]``) and the carving evidence
    kept only where ``evidence_keep: [q]`` (default: everywhere)."""
    model = nnx.merge(graphdef, params)
    pts, cams, queries = ex["points"], ex["cameras"], ex["queries"][q_idx]
    if mat is not None:
        pts, cams, queries = pts @ mat.T + shift, cams @ mat.T + shift, queries @ mat.T + shift
    rows = ex["nb_idx"][q_idx].astype(jnp.int32)
    mask = ex["nb_mask"][q_idx]
    offsets = F.offsets_from_rows(pts, rows, mask, queries)
    gfeat = model.encode_global(pts[ex["g_idx"].astype(jnp.int32)], ex["g_mask"])
    harm = F.view_harmonics(queries, cams, ex["camera_valid"])
    evidence = example_evidence(ex, q_idx)
    if evidence_keep is not None:
        evidence = evidence * evidence_keep[:, None]
    return model.decode(gfeat, offsets, mask, queries, harm, evidence)


_MODEL_KEYS = ("points", "cameras", "camera_valid", "queries", "labels", "nb_idx", "nb_mask", "g_idx", "g_mask",
               "n_free", "n_surface")


def make_train_step(graphdef, cfg: OccupancyConfig, tcfg: TrainConfig, optimizer):
    """A jitted ``step(params, opt_state, data, key) -> (params, opt_state, loss)``; ``data`` holds the whole
    cached training set (device arrays), the batch is gathered inside the step."""
    n_half = tcfg.queries_per_example // 2

    def loss_fn(params, batch, q_idx, mats, shifts, keep):
        def one(ex, qi, mat, shift, kp):
            if tcfg.augment:
                logits = example_logits(graphdef, params, cfg, ex, qi, mat, shift, kp)
            else:
                logits = example_logits(graphdef, params, cfg, ex, qi, evidence_keep=kp)
            return query_loss(tcfg, logits, ex["labels"][qi], ex["n_free"][qi], ex["n_surface"][qi])
        return jnp.mean(jax.vmap(one)(batch, q_idx, mats, shifts, keep))

    @jax.jit
    def step(params, opt_state, data, key):
        k_ex, k_q, k_aug = jax.random.split(key, 3)
        n_ex, n_q = data["queries"].shape[:2]
        ex_idx = jax.random.randint(k_ex, (tcfg.batch_examples,), 0, n_ex)
        batch = {k: data[k][ex_idx] for k in _MODEL_KEYS}
        # queries are stored uniform half first: draw half from each half
        ku, kn = jax.random.split(k_q)
        qu = jax.random.randint(ku, (tcfg.batch_examples, n_half), 0, n_q // 2)
        qn = jax.random.randint(kn, (tcfg.batch_examples, n_half), n_q // 2, n_q)
        q_idx = jnp.concatenate([qu, qn], 1)
        k_aug, k_drop = jax.random.split(k_aug)
        mats, shifts = jax.vmap(lambda k: _augment(k, tcfg.translate))(jax.random.split(k_aug, tcfg.batch_examples))
        keep = (jax.random.uniform(k_drop, q_idx.shape) >= tcfg.evidence_dropout).astype(jnp.float32)
        loss, grads = jax.value_and_grad(loss_fn)(params, batch, q_idx, mats, shifts, keep)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


def predict_examples(graphdef, params, cfg: OccupancyConfig, data: dict, idx=None, batch: int = 4,
                     evidence: bool = True) -> np.ndarray:
    """Probabilities ``[E, Q]`` of every query of the cached examples ``idx`` (default all), no augmentation;
    ``evidence=False`` hides the carving counts (geometry-only mode)."""
    n_ex, n_q = data["queries"].shape[:2]
    idx = np.arange(n_ex) if idx is None else np.asarray(idx)
    keep = jnp.full((n_q,), 1.0 if evidence else 0.0)

    @jax.jit
    def run(params, exs):
        return jax.vmap(lambda ex: jax.nn.sigmoid(example_logits(graphdef, params, cfg, ex, jnp.arange(n_q),
                                                                 evidence_keep=keep)))(exs)

    out = []
    for i in range(0, len(idx), batch):
        sel = idx[i:i + batch]
        pad = batch - len(sel)
        sel_p = np.concatenate([sel, np.repeat(sel[-1:], pad)]) if pad else sel
        exs = {k: jnp.asarray(data[k][sel_p]) for k in _MODEL_KEYS}
        out.append(np.asarray(run(params, exs))[:len(sel)])
    return np.concatenate(out)


# ------------------------------------------------------------------------------------------- metrics


def occupancy_metrics(prob, labels, near, eps: float = BCE_EPS) -> dict:
    """BCE (nats, probabilities clipped to [eps, 1 - eps]), IoU at 0.5 (occupied = p > 0.5), accuracy, and
    precision / recall of occupied near-surface queries. Arrays of any matching shape, pooled."""
    p = np.clip(np.asarray(prob, np.float64).reshape(-1), eps, 1 - eps)
    y = np.asarray(labels).reshape(-1).astype(bool)
    nr = np.asarray(near).reshape(-1).astype(bool)
    pred = p > 0.5
    bce = float(-np.mean(np.where(y, np.log(p), np.log1p(-p))))
    union = np.sum(pred | y)
    tp_n = np.sum(pred & y & nr)
    return {"bce": bce, "iou": float(np.sum(pred & y) / max(union, 1)), "accuracy": float(np.mean(pred == y)),
            "precision": float(np.sum(pred & y) / max(np.sum(pred), 1)),
            "recall": float(np.sum(pred & y) / max(np.sum(y), 1)),
            "near_precision": float(tp_n / max(np.sum(pred & nr), 1)),
            "near_recall": float(tp_n / max(np.sum(y & nr), 1)), "n": int(len(y)),
            "occupied_share": float(y.mean())}


def carving_predictions(data: dict, idx=None, rule: str = "surface_wins") -> np.ndarray:
    """The `carving` backend's probabilities ``[E, Q]`` of the cached examples' queries."""
    idx = np.arange(len(data["queries"])) if idx is None else np.asarray(idx)
    return np.asarray(carving_probability(data["n_free"][idx].astype(np.int32), data["n_surface"][idx].astype(np.int32),
                                          rule))


def calibrated_carving(data: dict, idx=None, rule: str = "surface_wins") -> np.ndarray:
    """Carving with each of its three states (free, surface, unknown) replaced by the share of occupied
    queries in that state *on these very examples*: the best BCE any relabelling of carving can reach
    (an optimistic baseline)."""
    p = carving_predictions(data, idx, rule)
    y = data["labels"][np.arange(len(data["queries"])) if idx is None else idx].astype(bool)
    out = np.empty_like(p)
    for v in (0.0, 0.5, 1.0):
        sel = p == v
        out[sel] = y[sel].mean() if sel.any() else v
    return out


QUERY_CLASSES = EVIDENCE_CLASSES


def query_classes(data: dict, idx) -> dict:
    """Masks of the queries by what the map knows of them (`mapping.evidence_class`): ``never_seen`` (never
    inside a view frustum), ``occluded`` (inside one, no ray evidence), ``carved_free``, ``surface``. Empty
    when the data carry no ``seen`` (caches written before it was stored)."""
    if "seen" not in data:
        return {}
    seen, n_free, n_surf = (np.asarray(data[k])[idx] for k in ("seen", "n_free", "n_surface"))
    cls = np.asarray(evidence_class(seen, n_free.astype(np.int32), n_surf.astype(np.int32)))
    return {name: cls == k for k, name in enumerate(QUERY_CLASSES)}


def evaluate(graphdef, params, cfg: OccupancyConfig, data: dict, idx=None, geometry_only: bool = False) -> dict:
    """Validation metrics of the model and of the carving baselines on the same queries, pooled and per
    task (scene) and split by query kind (``uniform`` = in the box, like the planner's proxies).
    ``geometry_only`` adds the model without carving evidence (``learned_geometry_only``)."""
    idx = np.arange(len(data["queries"])) if idx is None else np.asarray(idx)
    labels, near = data["labels"][idx], data["near"][idx]
    preds = {"learned": predict_examples(graphdef, params, cfg, data, idx),
             "carving": carving_predictions(data, idx),
             "carving_free_wins": carving_predictions(data, idx, "free_wins"),
             "carving_calibrated": calibrated_carving(data, idx)}
    if geometry_only and cfg.evidence_features:
        preds["learned_geometry_only"] = predict_examples(graphdef, params, cfg, data, idx, evidence=False)
    out = {}
    classes = query_classes(data, idx)
    for name, p in preds.items():
        res = {"all": occupancy_metrics(p, labels, near),
               "uniform": occupancy_metrics(p[~near], labels[~near], near[~near]),
               "near": occupancy_metrics(p[near], labels[near], near[near])}
        for cls, sel in classes.items():
            res[cls] = occupancy_metrics(p[sel], labels[sel], near[sel])
        if "task_names" in data:
            names = np.asarray(data["task_names"])
            for t in np.unique(data["task"][idx]):
                sel = data["task"][idx] == t
                res[str(names[t])] = occupancy_metrics(p[sel], labels[sel], near[sel])
        out[name] = res
    return out


# ------------------------------------------------------------------------------ resumable run state


def save_run_state(path, params, opt_state, step: int, key, history: dict, meta: dict) -> None:
    """All leaves of (params, opt_state, key) in one ``.npz`` plus the history as JSON inside; atomic."""
    leaves = jax.tree_util.tree_leaves((params, opt_state, key))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, *[np.asarray(x) for x in leaves], step=np.int64(step),
             history=np.frombuffer(json.dumps(history).encode(), np.uint8),
             meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8))
    tmp.replace(path)


class StaleRunState(ValueError):
    """A run state written by another configuration (``differs``: the top-level meta keys that differ)."""

    def __init__(self, message: str, differs: list[str]):
        super().__init__(message)
        self.differs = differs


def load_run_state(path, params, opt_state, key, meta: dict):
    """Restore what `save_run_state` wrote into the structure of templates ``params, opt_state, key``.
    Raises `StaleRunState` (a ValueError) naming the file and the differing parts if it belongs to another
    configuration."""
    with np.load(path) as z:
        saved_meta = json.loads(bytes(z["meta"]).decode())
        want = json.loads(json.dumps(meta, sort_keys=True))
        if saved_meta != want:
            differs = sorted(k for k in set(saved_meta) | set(want) if saved_meta.get(k) != want.get(k))
            raise StaleRunState(f"run state {path} was written by another configuration (differs in "
                                f"{', '.join(differs)}): {saved_meta} != {meta}", differs)
        treedef = jax.tree_util.tree_structure((params, opt_state, key))
        tmpl = jax.tree_util.tree_leaves((params, opt_state, key))
        leaves = [z[f"arr_{i}"] for i in range(len(tmpl))]
        for a, b in zip(leaves, tmpl):
            if a.shape != b.shape:
                raise ValueError(f"run state {path}: leaf shape {a.shape} != {b.shape}")
        params, opt_state, key = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
        return params, opt_state, key, int(z["step"]), json.loads(bytes(z["history"]).decode())


@functools.lru_cache(maxsize=8)
def _train_step(graphdef, cfg: OccupancyConfig, tcfg: TrainConfig):
    """(optimizer, jitted step) of a configuration, built once per process (a resumed run compiles nothing)."""
    optimizer = make_optimizer(tcfg)
    return optimizer, make_train_step(graphdef, cfg, tcfg, optimizer)


def data_digest(data: dict) -> str:
    """SHA-256 of the training arrays the model sees (`_MODEL_KEYS`): a resumed run must train on the same
    examples."""
    h = hashlib.sha256()
    for k in _MODEL_KEYS:
        a = np.ascontiguousarray(np.asarray(data[k]))
        h.update(f"{k}{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def train(graphdef, params, cfg: OccupancyConfig, tcfg: TrainConfig, train_data: dict, val_data: dict | None = None,
          run_dir=None, progress: bool = True, time_budget_s: float | None = None):
    """Run (or resume) offline training. Returns (params, history).

    ``history``: ``step``, ``loss`` (EMA of the training BCE every 10 steps), ``val`` (list of
    {step, learned BCE / IoU}), ``wall_s`` (training time, excluding data generation, summed over resumes).
    ``time_budget_s`` stops early (cleanly, with a checkpoint) once that much wall time has been used.
    ``run_dir``: where the whole state is checkpointed (``run_state.npz``, atomic) and resumed from; a state
    written with another model or training config, code version or training data is set aside
    (``run_state.stale.npz``) and training starts over, saying why.
    """
    from tqdm import tqdm

    optimizer, step_fn = _train_step(graphdef, cfg, tcfg)
    opt_state = optimizer.init(params)
    key = jax.random.PRNGKey(tcfg.seed)
    history = {"step": [], "loss": [], "val": [], "wall_s": 0.0}
    start = 0
    meta = {"model": cfg.to_dict(), "train": tcfg.to_dict(), "code": code_version(),
            "data": data_digest(train_data)}
    state_path = None if run_dir is None else Path(run_dir) / "run_state.npz"
    if state_path is not None and state_path.exists():
        try:
            params, opt_state, key, start, history = load_run_state(state_path, params, opt_state, key, meta)
            print(f"resuming {state_path} at step {start} of {tcfg.steps}", flush=True)
        except StaleRunState as e:
            stale = state_path.with_name("run_state.stale.npz")
            state_path.replace(stale)
            print(f"{state_path} was written with another {', '.join(e.differs)}: training starts over (the old "
                  f"state is kept as {stale.name})", flush=True)
    data = {k: jnp.asarray(train_data[k]) for k in _MODEL_KEYS}
    val_idx = None
    if val_data is not None:
        rng = np.random.default_rng(tcfg.seed)
        val_idx = np.sort(rng.choice(len(val_data["queries"]), min(tcfg.eval_examples, len(val_data["queries"])),
                                     replace=False))
    t_run, t_ckpt = time.time(), time.time()
    wall0 = history["wall_s"]
    ema = history["loss"][-1] if history["loss"] else None
    bar = tqdm(total=tcfg.steps, initial=start, desc="occupancy train", disable=not progress, mininterval=10.0)
    step = start
    for step in range(start, tcfg.steps):
        key, sub = jax.random.split(key)
        params, opt_state, loss = step_fn(params, opt_state, data, sub)
        if step % 10 == 0 or step == tcfg.steps - 1:
            lv = float(loss)
            if not math.isfinite(lv):
                raise FloatingPointError(f"training loss is {lv} at step {step}")
            ema = lv if ema is None else 0.9 * ema + 0.1 * lv
            history["step"].append(step)
            history["loss"].append(ema)
            bar.set_postfix(bce=f"{ema:.4f}")
        bar.update(1)
        last = step == tcfg.steps - 1
        if val_data is not None and ((step + 1) % tcfg.eval_every == 0 or last):
            m = evaluate(graphdef, params, cfg, val_data, val_idx)["learned"]["all"]
            history["val"].append({"step": step + 1, "bce": m["bce"], "iou": m["iou"]})
            bar.write(f"step {step + 1}: val BCE {m['bce']:.4f} IoU {m['iou']:.3f} (train EMA {ema:.4f})")
        used = wall0 + time.time() - t_run
        out_of_time = time_budget_s is not None and used >= time_budget_s
        if state_path is not None and (time.time() - t_ckpt >= tcfg.checkpoint_every_s or last or out_of_time):
            history["wall_s"] = used
            save_run_state(state_path, params, opt_state, step + 1, key, history, meta)
            t_ckpt = time.time()
        if out_of_time:
            bar.write(f"time budget of {time_budget_s:.0f} s used: stopping at step {step + 1}")
            break
    bar.close()
    history["wall_s"] = wall0 + time.time() - t_run
    history["last_step"] = step + 1
    return params, history


# ------------------------------------------------------------------------------------ online step


def make_online_train_step(graphdef, cfg: OccupancyConfig, optimizer: optax.GradientTransformation,
                           n_samples: int = 1024, rule: str = "surface_wins", parts: int = 2,
                           axis: str | None = None):
    """A pure ``online_train_step(params, opt_state, map_state, proxies, key) -> (params, opt_state, loss)``.

    Self-supervised labels from the map's carving counts (`mapping.carving_labels`: surface 1, free 0,
    unknown proxies masked out). ``n_samples`` labelled proxies (static) are drawn per step, half among the
    surface-labelled and half among the free ones when both exist (free space vastly outnumbers surface),
    and the masked, weighted BCE takes one ``optimizer`` step. The sampled proxies' own carving evidence is
    hidden from the model (it *is* the label): the step teaches the geometry-only mode, which is what carries
    over to the proxies that have no evidence yet. With no labelled proxy yet, the loss is 0 and
    parameters and optimizer state come back unchanged.

    The samples go through in ``parts`` (static) equal parts, padded with weight-0 samples: each part's
    loss and gradient (its share of the weighted sum over all samples) is one computation, and the parts'
    results are added in order, part 0 first. ``axis``: a `jax.shard_map` mesh axis this runs replicated
    over; its devices then share out the parts (`share.share_out`), with the same result bit for bit; the
    number of parts, not of devices, fixes the arithmetic. Usable inside jit / scan; ``proxies: [N, 3]``
    world points of the map's carving counters.
    """
    parts = int(parts)
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")

    def part_loss(params, points, valid, cams, cam_valid, queries, hash_points, labels, weights, total):
        logits = predict_logits(graphdef, params, cfg, points, valid, cams, cam_valid, queries,
                                hash_points=hash_points)
        return jnp.sum(optax.sigmoid_binary_cross_entropy(logits, labels) * weights) / total

    def online_train_step(params, opt_state, map_state: MapState, proxies, key):
        labels, known = carving_labels(map_state.n_free, map_state.n_surface, rule)
        n = labels.shape[0]
        m = min(n_samples, n)
        occ = known & (labels > 0.5)
        free = known & (labels < 0.5)
        # random scores: surface-labelled and free proxies compete in separate halves of the sample
        u = jax.random.uniform(key, (n,))
        _, i_occ = jax.lax.top_k(jnp.where(occ, 1.0 + u, u - 2.0), m // 2)
        _, i_free = jax.lax.top_k(jnp.where(free, 1.0 + u, u - 2.0), m - m // 2)
        idx = jnp.concatenate([i_occ, i_free])
        w = known[idx].astype(jnp.float32)
        y = labels[idx]
        points, valid, cams, cam_valid, queries, hash_points = model_inputs(map_state, jnp.asarray(proxies)[idx])
        total = jnp.maximum(jnp.sum(w), 1.0)  # the weighted mean's denominator, over all parts
        size = -(-m // parts)
        pad = parts * size - m
        if pad:
            queries = jnp.concatenate([queries, jnp.zeros((pad, 3), queries.dtype)])
            y, w = jnp.concatenate([y, jnp.zeros((pad,), y.dtype)]), jnp.concatenate([w, jnp.zeros((pad,), w.dtype)])

        def one(i):
            cut = lambda a: jax.lax.dynamic_slice_in_dim(a, i * size, size)  # noqa: E731
            return jax.value_and_grad(part_loss)(params, points, valid, cams, cam_valid, cut(queries),
                                                 hash_points, cut(y), cut(w), total)

        if parts == 1:
            loss, grads = one(0)
        else:
            if share.axis_devices(axis) > 1:
                each = share.share_out(one, parts, parts, axis)
            else:
                each = jax.lax.map(one, jnp.arange(parts, dtype=jnp.int32))
            loss, grads = jax.tree_util.tree_map(lambda x: x[0], each)
            for k in range(1, parts):  # a fixed order of the parts' sums
                loss, grads = jax.tree_util.tree_map(lambda a, x: a + x[k], (loss, grads), each)
        updates, new_opt = optimizer.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        any_known = jnp.any(known)
        keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(any_known, x, y), a, b)  # noqa: E731
        return keep(new_params, params), keep(new_opt, opt_state), loss

    return online_train_step
