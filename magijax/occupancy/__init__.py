"""Occupancy: the map (surface buffer, camera history, carving), the Flax model and its backends.

Pipeline position: sensor -> **map -> occupancy** -> Gaussians -> render / gain -> plan. See docs/occupancy.md.
"""

from .backends import BACKENDS, OccupancyBackend, default_checkpoint, load_backend, occupancy_fn, oracle_params
from .mapping import MapState, carve, carving_labels, carving_probability, init_map, proxy_evidence, update_map
from .model import (PAPER, SMALL, OccupancyConfig, OccupancyNet, count_params, init_model, load_checkpoint,
                    predict_logits, preset, save_checkpoint)
from .train import make_online_train_step

__all__ = [
    "MapState", "init_map", "update_map", "carve", "carving_probability", "carving_labels", "proxy_evidence",
    "OccupancyConfig", "OccupancyNet", "PAPER", "SMALL", "preset", "init_model", "count_params", "predict_logits",
    "save_checkpoint", "load_checkpoint",
    "OccupancyBackend", "BACKENDS", "load_backend", "occupancy_fn", "oracle_params", "default_checkpoint",
    "make_online_train_step",
]
