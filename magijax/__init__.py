"""magijax: MAGICIAN active mapping in pure, jit-compiled JAX.

The public API (README.md, docs/) and the few types a user needs; everything else stays importable from its module
(`magijax.planner`, `magijax.imagine`, `magijax.config`, ...). Names load on first use (PEP 562), so importing
one submodule (say `magijax.actions`, pure JAX) does not pull in the others (`magijax.scene` needs trimesh).
Pipeline: sensor -> map -> occupancy -> Gaussians -> render / gain -> plan -> act.
"""

import importlib

_EXPORTS = {
    "Camera": "camera",
    "Scene": "scene", "load_scene": "scene",
    "capture_depth": "sensor", "backproject": "sensor",
    "CoverageTracker": "metrics",
    "Gaussians": "gaussians",
    "Render": "splat", "render": "splat",
    "coverage_gain": "gain", "mark_observed": "gain",
    "ActionSpace": "actions", "drone_grid": "actions", "wheeled": "actions",
    "Plan": "planner", "beam_search": "planner",
    "ExploreConfig": "config",
    "Episode": "explore", "explore": "explore",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    else:
        try:
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise  # a submodule's own missing dependency
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
