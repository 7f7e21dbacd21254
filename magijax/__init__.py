"""magijax: MAGICIAN active mapping in pure, jit-compiled JAX.

The public API (DESIGN.md). Work lives in the submodules; this file only re-exports.
"""

from .camera import Camera, c2w_from_angles, look_at
from .metrics import CoverageTracker, auc, completeness, surface_samples
from .scene import Scene, load_scene
from .sensor import backproject, capture_depth

__all__ = [
    "Camera", "c2w_from_angles", "look_at",
    "Scene", "load_scene",
    "capture_depth", "backproject",
    "CoverageTracker", "surface_samples", "auc", "completeness",
]
