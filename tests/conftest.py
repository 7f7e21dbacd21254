"""Shared fixtures: small procedural meshes with analytic geometry."""

import os

# the suite's programs are small and their compiles take most of its time: XLA's backend optimisation off
# compiles them in about half the time (test_occupancy_train.py: 124 -> 72 s). Every comparison in the suite
# is between programs compiled alike (the subprocesses a test starts inherit the flag) or against a reference
# with a tolerance; set XLA_FLAGS=--xla_backend_optimization_level=2 (XLA's default) to test the optimised build
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import atexit  # noqa: E402
import shutil
import tempfile

import numpy as np
import pytest
import trimesh

from magijax.scene import load_scene

# the CLI turns on JAX's persistent compilation cache; keep the tests' entries out of the user's cache folder
if not os.environ.get("MAGIJAX_COMPILE_CACHE"):
    os.environ["MAGIJAX_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="magijax-test-cache-")
    atexit.register(shutil.rmtree, os.environ["MAGIJAX_COMPILE_CACHE"], ignore_errors=True)


# and turn the cache on in the test processes too, for every compile however short: the subprocesses a test
# starts (grid workers, the CLI) and the other xdist worker then load what one process compiled
from magijax.config import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
import jax  # noqa: E402

jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

# one JAX device per process in the tests (the CLI and grid workers would split the CPU into one per core,
# `config.use_host_devices`), so that every process a test compares runs the same compiled programs
os.environ.setdefault("MAGIJAX_HOST_DEVICES", "1")


def square_mesh(half: float = 50.0, z: float = 0.0) -> trimesh.Trimesh:
    """Two triangles spanning [-half, half]^2 at height z, normal +Z."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def moves_clear_of(log, skip=None):
    """Float64 reference of the planner's collision test for a logged episode: ``log`` holds, per step,
    (moving, move ``[2, 3]`` (start, end), obstacle points ``[P, 3]``, safety radius). Asserts that every
    translation passes at least the safety radius from every point it approaches (the segment's closest point
    is not its start, `actions.segment_blocked`); returns the steps of the translations tested. A step whose
    move is in ``skip`` (a callable of (t, p0, p1)) is not tested."""
    tested = []
    for t, (moving, (p0, p1), points, safety) in enumerate(log):
        if not moving or np.all(p0 == p1) or (skip is not None and skip(t, p0, p1)) or len(points) == 0:
            continue  # ``skip`` sees every translation, whether or not there are points to test it against
        d = p1 - p0
        u = np.clip((points - p0) @ d / (d @ d), 0.0, 1.0)
        gap = np.linalg.norm(points - (p0 + u[:, None] * d), axis=1)
        assert np.all(gap[u > 0] >= safety * (1 - 1e-5)), t
        tested.append(t)
    return tested


def free_depth64(depth, max_range, pool: int = 1):
    """float64 reference of `ViewMemory.remember`'s free depth: pixels without a hit read the range, cells of
    pool x pool pixels (edge-padded) take their least depth, then each cell the least of it and its 8
    neighbours (edge-clamped)."""
    d = np.where(depth > 0, depth, max_range).astype(np.float64)
    h, w = -(-d.shape[0] // pool), -(-d.shape[1] // pool)
    d = np.pad(d, ((0, h * pool - d.shape[0]), (0, w * pool - d.shape[1])), mode="edge")
    d = d.reshape(h, pool, w, pool).min(axis=(1, 3))
    out = np.empty_like(d)
    for i in range(h):
        for j in range(w):
            out[i, j] = d[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].min()
    return out


def experiment_script(name: str):
    """The module of ``experiments/<name>.py`` (the scripts are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write_mesh(tmp_path, mesh: trimesh.Trimesh, name: str, suffix: str = ".ply", settings=None):
    import json

    path = tmp_path / f"{name}{suffix}"
    mesh.export(path)
    if settings is not None:
        (tmp_path / f"{name}.json").write_text(json.dumps(settings))
    return path


@pytest.fixture(scope="session")
def castle():
    return load_scene("castle_60m")


# the files that take longest, first: xdist (--dist loadfile --no-loadscope-reorder) hands out files in this
# order, so the two workers start on the longest and finish together (longest first by their summed test times
# in a run of the whole suite on the 2-core AMD EPYC, 2026-12-18, code of 4d4f5ab: test_batch 138 s,
# test_explore 98, test_planner 72, test_imagine 71, test_share 69, test_occupancy_train 62, test_ablate 51,
# test_gain 40, test_splat 29, test_properties 19, test_occupancy_backends 16, test_validation 15, test_actions
# 15, test_occupancy_model 12; the rest under 10 s each). Without --no-loadscope-reorder, xdist >= 3.8 hands
# out the files with the most tests first (test_scene, test_validation), and the two workers' loads ended
# 393 s against 338 s
HEAVY_FIRST = ("test_batch", "test_explore", "test_planner", "test_imagine", "test_share", "test_occupancy_train",
               "test_ablate", "test_gain", "test_splat", "test_properties", "test_occupancy_backends",
               "test_validation", "test_actions", "test_occupancy_model")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.module.__name__.rsplit(".", 1)[-1], len(rank)))
