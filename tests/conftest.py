"""Shared fixtures: small procedural meshes with analytic geometry."""

import atexit
import os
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


# one JAX device per process in the tests (the CLI and grid workers would split the CPU into one per core,
# `config.use_host_devices`), so that every process a test compares runs the same compiled programs
os.environ.setdefault("MAGIJAX_HOST_DEVICES", "1")


def square_mesh(half: float = 50.0, z: float = 0.0) -> trimesh.Trimesh:
    """Two triangles spanning [-half, half]^2 at height z, normal +Z."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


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
