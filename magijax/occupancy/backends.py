"""Occupancy backends behind one interface: ``learned`` (default), ``carving``, ``oracle`` and
``oracle_everywhere``.

    backend, params = load_backend("learned")                 # the shipped checkpoint
    prob = backend.query(params, map_state, proxies)          # [N] in [0, 1]; pure, jit-able

``backend`` is static (a frozen, hashable dataclass: close over it or pass it as a static argument);
``params`` is a pytree that may go through jit / scan / grad. For every backend `query` answers for the map's
proxies (``[N, 3]``, the points whose carving counts the map keeps, N = ``map_state.n_proxies``), in order:

- ``learned``: the network's parameters (`nnx.State`); `query` runs `model.predict_logits` on the map's
  surface buffer, camera history and the proxies' carving counts, in chunks of ``chunk`` queries (memory ~
  chunk x capacity floats), so 20k-50k proxies fit on a CPU. `query_points` answers for any points, without
  carving evidence (the model then predicts from geometry alone, a mode it is trained for).
- ``carving``: ``params`` is ``None``; `query` reads the map's carving counts (observed surface 1, carved free
  0, never observed 0.5; `mapping.carving_probability`); the proxies' coordinates are not read.
- ``oracle``: ``params = {"prob": [N]}``, the true occupancy of a fixed proxy set computed on the host from the
  true mesh (`truth.mesh_occupancy`, the labels the model was trained on); `query` returns it. For upper-bound
  ablations only: it reads the true mesh, which the agent must not.
- ``oracle_everywhere``: the same answers, and `imagine.refresh` also takes them for proxies the agent has
  never seen (``answers_unseen``; every other backend leaves those at 0.5): the perfect-imagination bound,
  a map that knows the occluded and never-seen space too. Upper-bound ablations only.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .mapping import MapState, carving_probability, model_inputs, proxy_evidence
from .model import OccupancyConfig, load_checkpoint, predict_logits

BACKENDS = ("learned", "carving", "oracle", "oracle_everywhere")
DEFAULT_CHECKPOINT_NAME = "occupancy_small"


def default_checkpoint() -> Path:
    """``$MAGIJAX_CHECKPOINTS/occupancy_small`` if set, else ``<repo>/checkpoints/occupancy_small``."""
    root = os.environ.get("MAGIJAX_CHECKPOINTS")
    base = Path(root) if root else Path(__file__).resolve().parents[2] / "checkpoints"
    return base / DEFAULT_CHECKPOINT_NAME


@dataclasses.dataclass(frozen=True)
class OccupancyBackend:
    """A static occupancy source. ``query(params, map_state, queries [Q, 3]) -> prob [Q]`` (see module doc).

    Attributes:
      name: one of `BACKENDS`.  cfg, graphdef: the network (``learned`` only).
      rule: carving conflict rule (``carving``).  chunk: queries per chunk (``learned``; None = cfg.chunk).
      share_axis: a `jax.shard_map` mesh axis the queries run replicated over, whose devices share out the
        chunks (``learned``; `model.predict_logits`), and `imagine.refresh` the online step's parts; None:
        none. Set by `explore` for an episode alone.
    """

    name: str
    cfg: OccupancyConfig | None = None
    graphdef: Any = None
    rule: str = "surface_wins"
    chunk: int | None = None
    share_axis: str | None = None

    def __post_init__(self):
        if self.name not in BACKENDS:
            raise ValueError(f"unknown occupancy backend {self.name!r}; choose one of {BACKENDS}")
        if self.name == "learned" and (self.cfg is None or self.graphdef is None):
            raise ValueError("the learned backend needs cfg and graphdef (use load_backend)")

    @property
    def answers_unseen(self) -> bool:
        """Whether `imagine.refresh` takes this backend's answer for never-seen proxies too."""
        return self.name == "oracle_everywhere"

    def logits(self, params, map_state: MapState, queries, evidence=None) -> jax.Array:
        """``learned`` only: logits ``[Q]`` of ``queries: [Q, 3]`` (world) with carving counts ``evidence:
        [Q, 2]`` (None: none); differentiable in ``params`` (without ``share_axis``: a shared query's loop
        is not reverse-differentiable)."""
        if self.name != "learned":
            raise ValueError(f"logits are defined for the learned backend only, not {self.name!r}")
        points, valid, cams, cam_valid, q, hash_points = model_inputs(map_state, queries)
        return predict_logits(self.graphdef, params, self.cfg, points, valid, cams, cam_valid, q, self.chunk,
                              evidence, hash_points, self.share_axis)

    def query_points(self, params, map_state: MapState, points) -> jax.Array:
        """``learned`` only: probabilities ``[Q]`` at any ``points: [Q, 3]`` (world), without carving evidence."""
        return jax.nn.sigmoid(self.logits(params, map_state, jnp.asarray(points, jnp.float32)))

    def query(self, params, map_state: MapState, proxies) -> jax.Array:
        """Occupancy probabilities ``[N]`` in [0, 1] of the map's proxies ``proxies: [N, 3]`` (world metres)."""
        proxies = jnp.asarray(proxies, jnp.float32)
        n = map_state.n_proxies
        if proxies.shape != (n, 3):
            raise ValueError(f"the {self.name} backend answers for the map's {n} proxies ([{n}, 3]); got "
                             f"{proxies.shape} (use query_points for other points)")
        if self.name == "learned":
            return jax.nn.sigmoid(self.logits(params, map_state, proxies, proxy_evidence(map_state)))
        if self.name == "carving":
            return carving_probability(map_state.n_free, map_state.n_surface, self.rule)
        prob = jnp.asarray(params["prob"], jnp.float32)
        if prob.shape != (n,):
            raise ValueError(f"oracle params hold {prob.shape} probabilities for {n} proxies")
        return prob

    def query_rows(self, params, map_state: MapState, proxies, rows) -> jax.Array:
        """`query` for the proxies ``proxies[rows]`` only (``rows: [M]`` int); the same values, computed for
        M points (the learned model's cost is linear in M)."""
        proxies = jnp.asarray(proxies, jnp.float32)
        n = map_state.n_proxies
        if proxies.shape != (n, 3):
            raise ValueError(f"the {self.name} backend answers for the map's {n} proxies ([{n}, 3]); got "
                             f"{proxies.shape}")
        rows = jnp.asarray(rows, jnp.int32)
        if self.name == "learned":
            return jax.nn.sigmoid(self.logits(params, map_state, proxies[rows], proxy_evidence(map_state)[rows]))
        if self.name == "carving":
            return carving_probability(map_state.n_free[rows], map_state.n_surface[rows], self.rule)
        return self.query(params, map_state, proxies)[rows]


def oracle_params(scene, proxies, seed: int = 0) -> dict:
    """``{"prob": [N]}`` float32 true occupancy of ``proxies: [N, 3]`` from ``scene``'s true mesh (host)."""
    from ..truth import mesh_occupancy

    return {"prob": jnp.asarray(mesh_occupancy(scene, seed)(np.asarray(proxies, np.float64)), jnp.float32)}


def load_backend(name: str = "learned", checkpoint=None, *, scene=None, proxies=None, rule: str = "surface_wins",
                 chunk: int | None = None, expect: OccupancyConfig | None = None):
    """(backend, params) for ``name`` in `BACKENDS`.

    learned: loads ``checkpoint`` (default `default_checkpoint`), verified (`model.load_checkpoint`; ``expect``
    pins the config). carving: no params. oracle, oracle_everywhere: need ``scene`` and ``proxies`` (the fixed proxy set).
    """
    if name == "learned":
        cfg, graphdef, params, _ = load_checkpoint(default_checkpoint() if checkpoint is None else checkpoint, expect)
        return OccupancyBackend("learned", cfg, graphdef, rule, chunk), params
    if name == "carving":
        return OccupancyBackend("carving", rule=rule), None
    if name in ("oracle", "oracle_everywhere"):
        if scene is None or proxies is None:
            raise ValueError(f"the {name} backend needs scene= and proxies= (it labels them from the true mesh)")
        return OccupancyBackend(name), oracle_params(scene, proxies)
    raise ValueError(f"unknown occupancy backend {name!r}; choose one of {BACKENDS}")


def occupancy_fn(backend: OccupancyBackend, params):
    """``fn(map_state, proxies) -> prob [N]`` with ``params`` bound (for code that does not train)."""
    return lambda map_state, proxies: backend.query(params, map_state, proxies)
