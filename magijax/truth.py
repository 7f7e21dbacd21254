"""Ground-truth occupancy of a scene's true mesh (host-side; numpy / trimesh / scipy, never traced).

The labels the occupancy model is trained on (`occupancy.data`) and the ``oracle`` backend's answers
(`occupancy.backends.oracle_params`): *occupied = inside the solid OR within a shell of* ``SHELL_FRACTION x S``
*of the true surface*. Meshes are open (one-sided walls, open bottoms), so "inside" is the paper's rule: x is
behind all six axis-aligned depth maps, i.e. the rays from x along +-X, +-Y, +-Z all hit the mesh
(`scene.axis_hits`); for indoor scenes (rooms whose normals face inwards) x is inside the solid unless all six
rays hit front faces (then it is in a room). The distance to the surface is the distance to 0.2-shell-spaced
area-weighted surface samples (error below a fifth of the shell). Reads the true mesh: never for the agent.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .scene import Scene, axis_hits

SHELL_FRACTION = 0.015     # occupied shell around the true surface, x S; also the carving tolerance


def mesh_occupancy(scene: Scene, seed=0) -> Callable[[np.ndarray], np.ndarray]:
    """Ground-truth occupancy ``[M, 3] -> [M]`` bool of an open mesh: six-axis inside rule (outdoor; indoor:
    not in a room) or within ``SHELL_FRACTION x S`` of the surface (module docstring). ``seed``: an int or a
    numpy Generator (for the surface samples behind the distance test)."""
    rng = np.random.default_rng(seed)
    shell = SHELL_FRACTION * scene.scale
    spacing = 0.2 * shell
    n_dense = int(np.clip(scene.mesh.area / spacing ** 2, 20_000, 1_500_000))
    dense, _ = trimesh.sample.sample_surface(scene.mesh, n_dense, seed=rng)
    tree = cKDTree(np.concatenate([dense, scene.mesh.vertices]))
    intersector = scene.intersector

    def occupied(p):
        p = np.asarray(p, np.float64).reshape(-1, 3)
        hit, back = axis_hits(intersector, p)
        if scene.kind == "indoor":
            inside = ~(hit.all(1) & ~back.any(1))
        else:
            inside = hit.all(1)
        near = tree.query(p, k=1, distance_upper_bound=shell)[0] <= shell
        return inside | near

    return occupied
