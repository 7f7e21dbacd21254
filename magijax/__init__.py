"""magijax: MAGICIAN active mapping in pure, jit-compiled JAX.

The public API (README.md, docs/) and the few types a user needs; everything else stays importable from its
module (`magijax.planner`, `magijax.imagine`, `magijax.config`, ...). This file only re-exports.
Pipeline: sensor -> map -> occupancy -> Gaussians -> render / gain -> plan -> act.
"""

from .actions import ActionSpace, drone_grid, wheeled
from .camera import Camera
from .config import ExploreConfig
from .explore import Episode, explore, explore_batch
from .gain import coverage_gain, mark_observed
from .gaussians import Gaussians
from .metrics import CoverageTracker
from .planner import Plan, beam_search
from .scene import Scene, load_scene
from .sensor import backproject, capture_depth
from .splat import Render, render

__all__ = [
    "Camera", "Scene", "load_scene", "capture_depth", "backproject", "CoverageTracker",
    "Gaussians", "Render", "render", "coverage_gain", "mark_observed",
    "ActionSpace", "drone_grid", "wheeled", "Plan", "beam_search",
    "ExploreConfig", "Episode", "explore", "explore_batch",
]
