"""Training examples for the occupancy model, from bundled scenes and procedural shapes only.

An example is one simulated map state and labelled queries:
1. ``n_views`` depth views, exact depth (`sensor.capture_depth`, range 3 S), drawn one of two ways
   (`DataConfig.views`):
   - ``"walk"`` (`WALK_DATA`, the model in ``checkpoints/walk``): the agent's own views, a random walk of
     single moves on the scene's drone pose grid (`actions.scene_action_space`: cell centres, 5 elevations x 10 azimuths)
     from a start pose or a random clear cell, 1 to 100 views (half of the examples 1-20), blind views
     (sky) kept, the closed loop's map sizes (C = 16384) and carving tolerance (2 median proxy radii);
   - ``"targets"`` (the shipped model's): 1 to 32 views (half of the examples 1-6) from random camera positions clear of geometry
     in the scene's camera box, each looking at a random true-surface point (70 %) or box point (30 %); in
     half of the examples the views cluster within 0.3 S of an anchor, as along a trajectory.
2. The views go through `mapping.update_map`, the very function of the closed loop (``points_per_view``
   random pixels each, reservoir buffer, camera history, carving of the queries), so the model trains on
   the inputs it will see.
3. Queries: half uniform in the scene box, half near the true surface (area-weighted surface samples plus
   isotropic Gaussian noise of 0.02 S).
4. Labels from the true geometry, *occupied = inside the solid OR within a shell of* ``SHELL_FRACTION x S``
   *of the true surface*:
   - procedural shapes are unions of boxes, cylinders and spheres with exact signed distances:
     occupied iff ``min_i sdf_i(x) <= shell``;
   - bundled meshes are open (one-sided walls, open bottoms), so "inside" is the paper's rule: x is behind
     all six axis-aligned depth maps, i.e. the rays from x along +-X, +-Y, +-Z all hit the mesh; for indoor
     scenes (rooms whose normals face inwards) x is inside the solid unless all six rays hit front faces
     (then it is in a room). The distance to the surface is the distance to 0.2-shell-spaced area-weighted
     surface samples (error below a fifth of the shell). This is `truth.mesh_occupancy`, the scene's ground
     truth (also the ``oracle`` occupancy backend's).
   The shell makes thin open surfaces (roof sheets, single walls: most of our meshes) occupied, which is what
   the planner needs from a Gaussian's opacity (it must occlude), and matches the carving labels, which call
   a proxy within ``tolerance`` of observed depth occupied. Use ``tolerance = shell`` for carving.
5. Everything is stored in the scene-box frame (`features`), together with the multi-scale neighbour
   indices and the global subset chosen by `features`' own sampling functions, so training needs no kNN
   and can rotate examples about Z (neighbour sets do not change under rotation).

`generate_split` caches the examples as ``.npz`` shards under a cache folder (default ``runs/occupancy_data``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..actions import DRONE_DELTAS, grid_shape, scene_action_space
from ..camera import Camera, look_at
from ..gaussians import median_proxy_radius
from ..scene import Scene, clear_of_geometry, load_scene, make_intersector
from ..sensor import DEFAULT_MAX_RANGE_FRACTION, capture_depth
from ..truth import SHELL_FRACTION, mesh_occupancy
from . import features as F
from .mapping import init_map, update_map

NEAR_SIGMA_FRACTION = 0.02 # std of the near-surface query noise, x S
VIEW_KINDS = ("targets", "walk")
WALK_PERSIST = 0.5          # "walk" views: chance of repeating the previous move when it is legal


# The data settings of "walk" examples: the closed loop's map (`explore`'s surface capacity, up to 100 views,
# carving tolerance of ExploreConfig.tolerance_radii = 2 median proxy radii at 20k proxies) at the planning
# image size (the sensor's 128 x 228 costs 4x the ray casts for the same 512 pixels kept per view).
WALK_DATA = dict(views="walk", max_views=100, history=128, capacity=16384, image=(64, 112), tolerance_radii=2.0)


def data_camera(dcfg: "DataConfig") -> Camera:
    """The depth camera of the examples (60 deg vertical field of view, the agent's)."""
    h, w = dcfg.image
    return Camera.from_fov(int(h), int(w), 60.0)

# Validation scenes are never trained on (castle_60m is the demo scene: it measures generalisation honestly).
VAL_SCENES = ("castle_60m", "gothic_cathedral", "vizdoom_my_way_home")
TRAIN_SCENES = ("arch_bridge_5span", "arras_belfry", "bullring_arena", "castle_walls_250m", "freedoom2_map01",
                "hallgrimskirkja", "highrise_block", "openarena_oa_dm4", "tv_tower_130m")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Sizes of generated examples (static: they fix array shapes)."""

    capacity: int = 12288        # surface buffer C of an example
    history: int = 32            # camera slots K (= max views)
    points_per_view: int = 512
    n_queries: int = 2048        # per example, half uniform / half near the surface
    min_views: int = 1
    max_views: int = 32
    global_points: int = 256     # must match the model config
    local_k: int = 16
    local_scales: int = 3
    downsample: int = 4
    # how the views are drawn: "targets" (random clear positions looking at surface or box points) or "walk"
    # (the agent's own: a random walk of single moves on the scene's drone pose grid, module docstring)
    views: str = "targets"
    image: tuple[int, int] = (48, 84)   # depth image (height, width) of the views
    # carving tolerance: 0 = the labels' shell (SHELL_FRACTION x S); > 0 = that many median proxy radii of
    # `tolerance_proxies` uniform proxies in the scene box, the rule of `explore` (ExploreConfig.tolerance_radii)
    tolerance_radii: float = 0.0
    tolerance_proxies: int = 20000

    def __post_init__(self):
        if self.views not in VIEW_KINDS:
            raise ValueError(f"DataConfig.views must be one of {VIEW_KINDS}, got {self.views!r}")
        if self.max_views > self.history:
            raise ValueError(f"DataConfig.max_views ({self.max_views}) must not exceed history ({self.history}): "
                             f"the camera ring would forget views the map kept")
        if not 1 <= self.min_views <= self.max_views:
            raise ValueError(f"DataConfig needs 1 <= min_views <= max_views, got {self.min_views}, {self.max_views}")
        if self.tolerance_radii < 0:
            raise ValueError(f"DataConfig.tolerance_radii must be >= 0, got {self.tolerance_radii}")
        object.__setattr__(self, "image", tuple(int(x) for x in self.image))  # a JSON list -> hashable
        if len(self.image) != 2 or min(self.image) < 1:
            raise ValueError(f"DataConfig.image must be (height, width) >= 1, got {self.image}")
        if self.tolerance_radii > 0 and self.tolerance_proxies < 2:
            raise ValueError(f"DataConfig.tolerance_proxies must be >= 2, got {self.tolerance_proxies}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------ procedural


def _sdf_box(p, centre, half, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    d = p - centre
    q = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    e = np.abs(q) - half
    return np.linalg.norm(np.maximum(e, 0.0), axis=1) + np.minimum(e.max(1), 0.0)


def _sdf_cylinder(p, centre, radius, half_h):
    d = p - centre
    e = np.stack([np.hypot(d[:, 0], d[:, 1]) - radius, np.abs(d[:, 2]) - half_h], 1)
    return np.linalg.norm(np.maximum(e, 0.0), axis=1) + np.minimum(e.max(1), 0.0)


def _sdf_sphere(p, centre, radius):
    return np.linalg.norm(p - centre, axis=1) - radius


@dataclasses.dataclass
class Primitive:
    kind: str           # box | cylinder | sphere
    centre: np.ndarray  # [3]
    size: np.ndarray    # box: half extents [3]; cylinder: (radius, half height); sphere: (radius,)
    yaw: float = 0.0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        if self.kind == "box":
            return _sdf_box(p, self.centre, self.size, self.yaw)
        if self.kind == "cylinder":
            return _sdf_cylinder(p, self.centre, self.size[0], self.size[1])
        return _sdf_sphere(p, self.centre, self.size[0])

    def mesh(self) -> trimesh.Trimesh:
        if self.kind == "box":
            m = trimesh.creation.box(extents=2 * self.size)
            m.apply_transform(trimesh.transformations.rotation_matrix(self.yaw, [0, 0, 1]))
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.size[0], height=2 * self.size[1], sections=24)
        else:
            m = trimesh.creation.icosphere(subdivisions=2, radius=self.size[0])
        m.apply_translation(self.centre)
        return m


def _grounded(rng, kind, lo_xy, hi_xy, size_scale):
    """A primitive standing on z = 0 somewhere in an XY rectangle."""
    if kind == "box":
        half = rng.uniform(0.08, 0.35, 3) * size_scale
        half[2] = rng.uniform(0.05, 0.5) * size_scale
        c = np.array([*rng.uniform(lo_xy, hi_xy), half[2]])
        return Primitive("box", c, half, float(rng.uniform(0, np.pi)))
    if kind == "cylinder":
        r, h = rng.uniform(0.05, 0.25) * size_scale, rng.uniform(0.1, 0.6) * size_scale
        return Primitive("cylinder", np.array([*rng.uniform(lo_xy, hi_xy), h]), np.array([r, h]))
    r = rng.uniform(0.08, 0.25) * size_scale
    return Primitive("sphere", np.array([*rng.uniform(lo_xy, hi_xy), r * rng.uniform(0.3, 1.5)]), np.array([r]))


def procedural_primitives(kind: str, rng: np.random.Generator) -> list[Primitive]:
    """Primitives of one procedural scene (metres, ground at z = 0).

    kinds: ``blocks`` (1-6 boxes, some stacked), ``towers`` (cylinders and boxes), ``mixed`` (unions of all
    three, some floating), ``room`` (a closed room of wall slabs with partitions and pillars; indoor).
    """
    size = float(rng.uniform(20.0, 80.0))
    half = 0.5 * size
    prims: list[Primitive] = []
    if rng.random() < 0.4 and kind != "room":  # a ground slab: the floor is solid underneath
        prims.append(Primitive("box", np.array([0.0, 0.0, -0.02 * size]), np.array([half, half, 0.02 * size])))
    if kind in ("blocks", "towers", "mixed"):
        n = int(rng.integers(1, 7))
        kinds = {"blocks": ["box"], "towers": ["cylinder", "cylinder", "box"],
                 "mixed": ["box", "cylinder", "sphere"]}[kind]
        for _ in range(n):
            p = _grounded(rng, str(rng.choice(kinds)), [-0.6 * half] * 2, [0.6 * half] * 2, size)
            prims.append(p)
            if p.kind == "box" and rng.random() < 0.3:  # stack a smaller block on top
                top = p.centre[2] + p.size[2]
                h2 = p.size * rng.uniform(0.3, 0.8, 3)
                prims.append(Primitive("box", np.array([*p.centre[:2], top + h2[2]]), h2, p.yaw))
            if kind == "mixed" and rng.random() < 0.25:  # something floating (balconies, bridges)
                q = _grounded(rng, "box", [-0.6 * half] * 2, [0.6 * half] * 2, size)
                q.centre = q.centre + np.array([0.0, 0.0, rng.uniform(0.2, 0.6) * size])
                prims.append(q)
        return prims
    if kind == "room":
        ext = np.array([rng.uniform(0.6, 1.0) * size, rng.uniform(0.6, 1.0) * size, rng.uniform(3.0, 8.0)])
        t = float(rng.uniform(0.2, 0.6))  # wall thickness
        hx, hy, hz = ext / 2
        zc = hz
        prims += [Primitive("box", np.array([0, 0, -t / 2]), np.array([hx + t, hy + t, t / 2])),         # floor
                  Primitive("box", np.array([0, 0, ext[2] + t / 2]), np.array([hx + t, hy + t, t / 2])),  # ceiling
                  Primitive("box", np.array([hx + t / 2, 0, zc]), np.array([t / 2, hy + t, hz])),
                  Primitive("box", np.array([-hx - t / 2, 0, zc]), np.array([t / 2, hy + t, hz])),
                  Primitive("box", np.array([0, hy + t / 2, zc]), np.array([hx, t / 2, hz])),
                  Primitive("box", np.array([0, -hy - t / 2, zc]), np.array([hx, t / 2, hz]))]
        for _ in range(int(rng.integers(0, 4))):  # partitions with a gap (doorway) so the room stays connected
            along_x = rng.random() < 0.5
            pos = rng.uniform(-0.6, 0.6) * (hy if along_x else hx)
            length = rng.uniform(0.3, 0.7) * (2 * hx if along_x else 2 * hy)
            start = rng.uniform(-1.0, 1.0) * ((2 * hx if along_x else 2 * hy) / 2 - length / 2)
            if along_x:
                prims.append(Primitive("box", np.array([start, pos, zc]), np.array([length / 2, t / 2, hz])))
            else:
                prims.append(Primitive("box", np.array([pos, start, zc]), np.array([t / 2, length / 2, hz])))
        for _ in range(int(rng.integers(0, 5))):  # pillars, crates
            if rng.random() < 0.5:
                r = rng.uniform(0.15, 0.6)
                prims.append(Primitive("cylinder", np.array([*rng.uniform(-0.8, 0.8, 2) * [hx, hy], hz]),
                                       np.array([r, hz])))
            else:
                hb = rng.uniform(0.2, 1.2, 3)
                prims.append(Primitive("box", np.array([*rng.uniform(-0.8, 0.8, 2) * [hx, hy], hb[2]]), hb,
                                       float(rng.uniform(0, np.pi))))
        return prims
    raise ValueError(f"unknown procedural kind {kind!r}")


PROCEDURAL_KINDS = ("blocks", "towers", "mixed", "room")


# -------------------------------------------------------------------------------------------- tasks


@dataclasses.dataclass
class Task:
    """One labelled scene: its `Scene` (for the sensor), a ground-truth occupancy function and samplers."""

    scene: Scene
    occupied: Callable[[np.ndarray], np.ndarray]   # [M, 3] world -> [M] bool
    surface: np.ndarray                            # [n, 3] area-weighted true-surface samples
    camera_pool: np.ndarray                        # [m, 3] camera positions clear of geometry
    clear: Callable[[np.ndarray], np.ndarray] | None = None  # [M, 3] world -> [M] bool: a camera may be there
    _tolerances: dict = dataclasses.field(default_factory=dict, repr=False)  # carving tolerance per setting
    _grid_clear: np.ndarray | None = dataclasses.field(default=None, repr=False)  # walk_views: clear grid cells

    def tolerance(self, dcfg: "DataConfig") -> float:
        """The carving tolerance of this task's examples (`carving_tolerance`, computed once per setting)."""
        key = (dcfg.tolerance_radii, dcfg.tolerance_proxies)
        if key not in self._tolerances:
            self._tolerances[key] = carving_tolerance(self, dcfg)
        return self._tolerances[key]

    @property
    def shell(self) -> float:
        return SHELL_FRACTION * self.scene.scale


def _box_surface_samples(mesh: trimesh.Trimesh, box, n: int, rng) -> np.ndarray:
    lo, hi = box
    pts, _ = trimesh.sample.sample_surface(mesh, 3 * n, seed=rng)
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    return pts[:n] if len(pts) >= n else np.concatenate([pts, pts[rng.integers(0, max(len(pts), 1), n - len(pts))]])


def _camera_pool(scene: Scene, clear: Callable[[np.ndarray], np.ndarray], rng, n: int = 4000) -> np.ndarray:
    lo, hi = scene.camera_box
    pts = lo + rng.random((n, 3)) * (hi - lo)
    ok = clear(pts)
    if ok.sum() < 8:
        raise ValueError(f"scene {scene.name}: fewer than 8 of {n} random camera positions are clear of geometry")
    return pts[ok]


def mesh_task(scene: Scene, seed: int = 0) -> Task:
    """A task from a (bundled) open mesh, labelled by `mesh_occupancy`."""
    rng = np.random.default_rng(seed)
    occupied = mesh_occupancy(scene, rng)  # same generator: the stream the shipped data was drawn with
    clearance = max(scene.ground_clearance, 2.0 * SHELL_FRACTION * scene.scale)
    def clear(p):
        return clear_of_geometry((scene.mesh, scene.intersector, scene.kind), p, clearance)

    pool = _camera_pool(scene, clear, rng)
    return Task(scene, occupied, _box_surface_samples(scene.mesh, scene.scene_box, 20_000, rng), pool, clear)


def procedural_task(kind: str, seed: int) -> Task:
    """A procedural scene of ``kind`` (`PROCEDURAL_KINDS`) with exact signed-distance labels."""
    rng = np.random.default_rng(seed)
    prims = procedural_primitives(kind, rng)
    mesh = trimesh.util.concatenate([p.mesh() for p in prims])  # overlaps are fine for ray casting

    def sdf(p):
        return np.min(np.stack([q.sdf(np.asarray(p, np.float64)) for q in prims]), axis=0)

    lo, hi = mesh.bounds
    if kind == "room":  # the task is the inside of the room
        floor = max(q.centre[2] + q.size[2] for q in prims[:1])
        ceil = prims[1].centre[2] - prims[1].size[2]
        scene_box = np.array([[lo[0], lo[1], floor], [hi[0], hi[1], ceil]])
        S = float(np.mean(scene_box[1] - scene_box[0]))
        clearance = min(max(0.3, 0.03 * S), 0.2 * (ceil - floor))  # rooms are low: keep a band to fly in
        camera_box = np.stack([scene_box[0] + clearance, scene_box[1] - clearance])
        scene_kind = "indoor"
    else:
        scene_box = np.array([[lo[0], lo[1], max(lo[2], 0.0)], hi])
        S = float(np.mean(scene_box[1] - scene_box[0]))
        m = 0.3 * S
        clearance = max(0.5, 0.02 * S)
        camera_box = np.array([[lo[0] - m, lo[1] - m, clearance], [hi[0] + m, hi[1] + m, hi[2] + m]])
        scene_kind = "outdoor"
    shape = grid_shape(camera_box[1] - camera_box[0], S, scene_kind)  # the pose grid `derive_settings` would give
    scene = Scene(name=f"procedural_{kind}_{seed}", path=None, mesh=mesh, kind=scene_kind, scene_box=scene_box,
                  camera_box=camera_box, grid_shape=shape, start_indices=np.zeros((1, 5), np.int64),
                  ground_clearance=clearance, settings_source="procedural", settings={},
                  intersector=make_intersector(mesh))
    shell = SHELL_FRACTION * scene.scale
    margin = clearance if kind == "room" else 2.0 * max(clearance, shell)
    def clear(p):
        return sdf(p) > margin

    pool = _camera_pool(scene, clear, rng)
    return Task(scene, lambda p: sdf(p) <= shell, _box_surface_samples(mesh, scene_box, 20_000, rng), pool, clear)


# ----------------------------------------------------------------------------------------- examples


def sample_views(task: Task, n: int, rng: np.random.Generator, clustered: bool) -> np.ndarray:
    """``[n, 4, 4]`` c2w poses looking at random surface (70 %) or box (30 %) points."""
    pool = task.camera_pool
    if clustered:
        anchor = pool[rng.integers(len(pool))]
        d = np.linalg.norm(pool - anchor, axis=1)
        near = np.flatnonzero(d <= 0.3 * task.scene.scale)
        pos = pool[rng.choice(near, n)]
    else:
        pos = pool[rng.integers(0, len(pool), n)]
    lo, hi = task.scene.scene_box
    targets = np.where(rng.random((n, 1)) < 0.7, task.surface[rng.integers(0, len(task.surface), n)],
                       lo + rng.random((n, 3)) * (hi - lo))
    same = np.linalg.norm(targets - pos, axis=1) < 1e-3
    targets[same] += np.array([1.0, 0.0, 0.0])
    out = []
    for i in range(0, n, 32):  # fixed batch of 32: one compiled look_at whatever n is
        p, t = np.zeros((32, 3)), np.ones((32, 3))
        p[:len(pos[i:i + 32])], t[:len(pos[i:i + 32])] = pos[i:i + 32], targets[i:i + 32]
        out.append(np.asarray(look_at(p, t), np.float32)[:len(pos[i:i + 32])])
    return np.concatenate(out)


def walk_views(task: Task, n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n, 4, 4]`` c2w poses of a random walk on the scene's drone pose grid (`actions.scene_action_space`):
    the agent's own views. The walk starts at one of the scene's start poses (half of the walks, scenes with
    starts) or at a random clear cell with random angles; each step makes one of the ten moves of the
    grid, repeating the previous one with probability `WALK_PERSIST` when it is legal and otherwise
    drawing uniformly among the legal ones (inside the grid, destination cell centre clear of geometry by
    the task's clearance). A pose with no legal move stays (the agent stays when refused)."""
    space = scene_action_space(task.scene)
    shape = space.shape
    lim = np.array(shape + (len(space.elevations_deg), space.n_azimuth))
    if task._grid_clear is None:  # per task, once
        ii = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, 3)
        task._grid_clear = (np.asarray(task.clear(space.cell_centres(ii)), bool).reshape(shape)
                            if task.clear is not None else np.ones(shape, bool))
    clear = task._grid_clear
    if not clear.any():
        raise ValueError(f"scene {task.scene.name}: no cell of its pose grid {shape} is clear of geometry")
    starts = np.asarray(task.scene.start_indices)
    starts = starts[[bool(np.all(x < lim)) and bool(clear[tuple(x[:3])]) for x in starts]] if len(starts) else starts
    if len(starts) and task.scene.settings_source != "procedural" and rng.random() < 0.5:
        pose = starts[rng.integers(len(starts))].astype(np.int64)
    else:
        cells = np.argwhere(clear)
        pose = np.concatenate([cells[rng.integers(len(cells))], [rng.integers(lim[3]), rng.integers(lim[4])]])
    poses, prev = [pose.copy()], -1
    for _ in range(n - 1):
        nxt = pose[None] + DRONE_DELTAS
        nxt[:, 4] %= lim[4]
        ok = np.all((nxt[:, :4] >= 0) & (nxt[:, :4] < lim[:4]), 1)
        ok[ok] = clear[tuple(nxt[ok, :3].T)]
        if ok.any():
            a = prev if prev >= 0 and ok[prev] and rng.random() < WALK_PERSIST else int(rng.choice(np.flatnonzero(ok)))
            pose, prev = nxt[a], a
        poses.append(pose.copy())
    idx = np.stack(poses)
    pad = -(-len(idx) // 128) * 128  # `DroneGrid.c2w` on a fixed number of poses: one compiled program
    full = np.concatenate([idx, np.repeat(idx[:1], pad - len(idx), 0)])
    return np.asarray(space.c2w(space.state(full)), np.float32)[:len(idx)]


def _n_views(dcfg: DataConfig, rng) -> int:
    """Half of the examples have few views (up to 6 of 32 for "targets", up to a fifth of ``max_views`` for
    "walk"), the other half up to ``max_views``."""
    few = 6 if dcfg.views == "targets" else max(1, dcfg.max_views // 5)
    few = min(max(few, dcfg.min_views), dcfg.max_views)
    if rng.random() < 0.5 or few >= dcfg.max_views:
        return int(rng.integers(dcfg.min_views, few + 1))
    return int(rng.integers(few + 1, dcfg.max_views + 1))


def carving_tolerance(task: Task, dcfg: DataConfig) -> float:
    """The carving tolerance of an example (`DataConfig.tolerance_radii`)."""
    if dcfg.tolerance_radii == 0:
        return task.shell
    lo, hi = task.scene.scene_box
    return dcfg.tolerance_radii * median_proxy_radius(lo, hi, dcfg.tolerance_proxies, seed=0)


def draw_queries(task: Task, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(queries ``[n, 3]`` world, near ``[n]`` bool): half uniform in the scene box, half near the surface."""
    lo, hi = task.scene.scene_box
    n_near = n // 2
    uni = lo + rng.random((n - n_near, 3)) * (hi - lo)
    near = task.surface[rng.integers(0, len(task.surface), n_near)]
    near = near + rng.normal(0.0, NEAR_SIGMA_FRACTION * task.scene.scale, near.shape)
    return np.concatenate([uni, near]), np.arange(n) >= n - n_near


@functools.partial(jax.jit, static_argnames=("capacity", "history", "points_per_view"))
def _build_map(cam, depths, c2ws, view_ok, queries, scene_box, tolerance, max_range, seed_key, *, capacity,
               history, points_per_view):
    """`update_map` over the views (a scan; views with ``view_ok`` False leave the state unchanged)."""
    state = init_map(capacity, history, queries.shape[0], scene_box, points_per_view)

    def step(st, x):
        depth, c2w, ok, i = x
        new = update_map(st, cam, c2w, depth, queries, tolerance, max_range, jax.random.fold_in(seed_key, i))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, st), None

    state, _ = jax.lax.scan(step, state, (depths, c2ws, view_ok, jnp.arange(depths.shape[0])))
    return state


@functools.partial(jax.jit, static_argnames=("n_scales", "downsample", "k", "n_global"))
def _sampling_rows(points, valid, *, n_scales, downsample, k, n_global):
    """The hash subsampling `model.predict_logits` makes: per-scale rows + masks, global rows + mask."""
    return F.multiscale_rows(points, valid, n_scales, downsample, k), F.global_rows(points, valid, n_global)


def neighbours_host(points, valid, queries, n_scales: int, downsample: int, k: int, n_global: int):
    """Neighbour rows ``[Q, S, k]`` + mask, global rows ``[G]`` + mask of ``points: [C, 3]`` (scene-box frame).

    The same sets as `model.predict_logits`: the subsampling is `features`' own (jitted); the exact kNN within
    each scale is scipy's cKDTree (an exact kNN like `features.knn`, 20x faster on the host for caching)."""
    scale_rows, (g, gm) = _sampling_rows(jnp.asarray(points), jnp.asarray(valid), n_scales=n_scales,
                                         downsample=downsample, k=k, n_global=n_global)
    q = np.asarray(queries, np.float64)
    rows_all = np.zeros((len(q), n_scales, k), np.int64)
    mask_all = np.zeros((len(q), n_scales, k), bool)
    for s, (rows, mask) in enumerate(scale_rows):
        rows = np.asarray(rows)[np.asarray(mask)]
        if len(rows) == 0:
            continue
        _, idx = cKDTree(np.asarray(points, np.float64)[rows]).query(q, k=k)
        idx = idx.reshape(len(q), k)
        ok = idx < len(rows)
        rows_all[:, s] = np.where(ok, rows[np.minimum(idx, len(rows) - 1)], 0)
        mask_all[:, s] = ok
    return rows_all, mask_all, np.asarray(g), np.asarray(gm)


def make_example(task: Task, dcfg: DataConfig, rng: np.random.Generator) -> dict:
    """One example (module docstring) as a dict of numpy arrays, coordinates in the scene-box frame."""
    scene = task.scene
    cam = data_camera(dcfg)
    n = _n_views(dcfg, rng)
    if dcfg.views == "walk":  # the agent's views as they come, blind ones included (looking at the sky)
        c2w = walk_views(task, n, rng)
        depth = capture_depth(scene, cam, c2w, max_range=DEFAULT_MAX_RANGE_FRACTION * scene.scale)
    else:
        clustered = rng.random() < 0.5
        c2w = sample_views(task, n, rng, clustered)
        depth = capture_depth(scene, cam, c2w, max_range=DEFAULT_MAX_RANGE_FRACTION * scene.scale)
        for _ in range(5):  # replace views that see almost nothing
            bad = np.flatnonzero((depth > 0).mean(axis=(1, 2)) < 0.02)
            if len(bad) == 0:
                break
            c2w[bad] = sample_views(task, len(bad), rng, False)
            depth[bad] = capture_depth(scene, cam, c2w[bad], max_range=DEFAULT_MAX_RANGE_FRACTION * scene.scale)
    queries, near = draw_queries(task, dcfg.n_queries, rng)
    labels = task.occupied(queries)
    vmax = dcfg.max_views
    depths = np.zeros((vmax, cam.height, cam.width), np.float32)
    poses = np.tile(np.eye(4, dtype=np.float32), (vmax, 1, 1))
    depths[:n], poses[:n] = depth, c2w
    ok = np.arange(vmax) < n
    state = _build_map(cam, depths, poses, ok, queries.astype(np.float32), scene.scene_box.astype(np.float32),
                       np.float32(task.tolerance(dcfg)), np.float32(DEFAULT_MAX_RANGE_FRACTION * scene.scale),
                       jax.random.PRNGKey(int(rng.integers(2 ** 31))), capacity=dcfg.capacity,
                       history=dcfg.history, points_per_view=dcfg.points_per_view)
    centre, radius = np.asarray(state.centre), float(state.radius)
    pts = (np.asarray(state.points) - centre) / radius
    valid = np.asarray(state.valid)
    q_n = ((queries - centre) / radius).astype(np.float32)
    nb, nbm, g, gm = neighbours_host(pts, valid, q_n, dcfg.local_scales, dcfg.downsample, dcfg.local_k,
                                     dcfg.global_points)
    return {"points": pts.astype(np.float32), "valid": valid,
            "cameras": ((np.asarray(state.cameras) - centre) / radius).astype(np.float32),
            "camera_valid": np.asarray(state.camera_valid),
            "queries": q_n, "labels": labels.astype(np.uint8), "near": near,
            "n_free": np.asarray(state.n_free).astype(np.int16), "n_surface": np.asarray(state.n_surface).astype(np.int16),
            "seen": np.asarray(state.seen_at) > 0,
            "nb_idx": np.asarray(nb).astype(np.int16), "nb_mask": np.asarray(nbm), "g_idx": np.asarray(g).astype(np.int16),
            "g_mask": np.asarray(gm), "n_views": np.int32(n), "radius": np.float32(radius)}


def stack_examples(examples: list[dict]) -> dict:
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


# ------------------------------------------------------------------------------------------- splits


def split_tasks(split: str, seed: int, n_procedural: int = 0) -> list[Task]:
    """Tasks of a split: ``train`` = TRAIN_SCENES + ``n_procedural`` procedural scenes; ``val`` = VAL_SCENES."""
    if split == "train":
        tasks = [mesh_task(load_scene(name), seed) for name in TRAIN_SCENES]
        for i in range(n_procedural):
            kind = PROCEDURAL_KINDS[i % len(PROCEDURAL_KINDS)]
            for attempt in range(10):  # a draw with no room to fly: draw again (deterministically)
                try:
                    tasks.append(procedural_task(kind, seed * 100_003 + i + 1_000_000 * attempt))
                    break
                except ValueError:
                    continue
            else:
                raise ValueError(f"no usable procedural {kind} scene for index {i}")
        return tasks
    if split == "val":
        return [mesh_task(load_scene(name), seed + 1) for name in VAL_SCENES]
    raise ValueError(f"unknown split {split!r}")


def generate_split(split: str, n_examples: int, dcfg: DataConfig, cache_dir="runs/occupancy_data", seed: int = 0,
                   n_procedural: int = 0, shard: int = 250, progress: bool = True) -> dict:
    """Generate (or load from the cache) ``n_examples`` examples of a split, round-robin over its tasks.

    Shards of ``shard`` examples are written as ``<cache_dir>/<split>_<hash>_<i>.npz`` as they complete, so an
    interrupted run resumes where it stopped. Returns the stacked arrays (`stack_examples`) plus ``task``
    (``[E]`` int task index) and ``task_names``.
    """
    from tqdm import tqdm

    key = json.dumps({"split": split, "n": n_examples, "cfg": dcfg.to_dict(), "seed": seed,
                      "n_procedural": n_procedural, "shell": SHELL_FRACTION, "v": 5}, sort_keys=True)
    tag = hashlib.sha256(key.encode()).hexdigest()[:10]
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    n_shards = -(-n_examples // shard)
    paths = [cache / f"{split}_{tag}_{i:03d}.npz" for i in range(n_shards)]
    tasks = None
    shards = []
    bar = tqdm(total=n_examples, desc=f"occupancy data {split}", disable=not progress, mininterval=5.0)
    for i, path in enumerate(paths):
        size = min(shard, n_examples - i * shard)
        if path.exists():
            with np.load(path) as z:
                shards.append({k: z[k] for k in z.files})
            bar.update(size)
            continue
        if tasks is None:
            t0 = time.time()
            tasks = split_tasks(split, seed, n_procedural)
            bar.write(f"{split}: {len(tasks)} tasks ready in {time.time() - t0:.1f} s")
        rng = np.random.default_rng([seed, i, 17 if split == "train" else 29])
        exs, tid = [], []
        n_mesh = len(TRAIN_SCENES) if split == "train" else len(tasks)
        n_proc = len(tasks) - n_mesh
        for j in range(size):
            e = i * shard + j
            if n_proc:  # half of the examples from the bundled meshes, half from procedural shapes
                t = (e // 2) % n_mesh if e % 2 == 0 else n_mesh + (e // 2) % n_proc
            else:
                t = e % n_mesh
            exs.append(make_example(tasks[t], dcfg, rng))
            tid.append(t)
            bar.update(1)
        data = stack_examples(exs)
        data["task"] = np.asarray(tid, np.int32)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **data)
        tmp.replace(path)
        shards.append(data)
    bar.close()
    out = {k: np.concatenate([s[k] for s in shards]) for k in shards[0]}
    names = [t.scene.name for t in tasks] if tasks is not None else None
    if names is None:
        names = (list(TRAIN_SCENES) + [f"procedural_{PROCEDURAL_KINDS[i % 4]}_{seed * 100_003 + i}"
                                       for i in range(n_procedural)]) if split == "train" else list(VAL_SCENES)
    out["task_names"] = np.asarray(names)
    return out
