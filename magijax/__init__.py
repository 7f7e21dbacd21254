"""magijax: MAGICIAN active mapping in pure, jit-compiled JAX.

The public API (DESIGN.md). Work lives in the submodules; this file only re-exports.
Pipeline: sensor -> map -> occupancy -> Gaussians -> render / gain -> plan -> act.
"""

from .actions import ActionSpace, DronePose, WheeledPose, drone_grid, legal_moves, scene_action_space, wheeled
from .camera import Camera, c2w_from_angles, look_at
from .explore import PRESETS, Episode, ExploreConfig, explore
from .gain import coverage_gain, mark_observed
from .gaussians import Gaussians, opacity_from_occupancy, radii_from_knn, sample_proxies
from .metrics import CoverageTracker, auc, completeness, surface_samples
from .occupancy import MapState, init_map, load_backend, update_map
from .planner import Plan, PlannerConfig, PlanState, beam_search, make_plan_step, refresh_occupancy
from .scene import Scene, load_scene
from .sensor import backproject, capture_depth
from .splat import Render, RenderStats, render, render_stats

__all__ = [
    "Camera", "c2w_from_angles", "look_at",
    "Scene", "load_scene",
    "capture_depth", "backproject",
    "CoverageTracker", "surface_samples", "auc", "completeness",
    "Gaussians", "sample_proxies", "radii_from_knn", "opacity_from_occupancy",
    "Render", "RenderStats", "render", "render_stats", "coverage_gain", "mark_observed",
    "ActionSpace", "DronePose", "WheeledPose", "drone_grid", "wheeled", "legal_moves", "scene_action_space",
    "Plan", "PlannerConfig", "PlanState", "beam_search", "make_plan_step", "refresh_occupancy",
    "MapState", "init_map", "update_map", "load_backend",
    "Episode", "ExploreConfig", "PRESETS", "explore",
]
