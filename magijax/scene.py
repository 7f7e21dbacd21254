"""Scenes: a true mesh plus the boxes, pose grid and start poses of an exploration task.

`load_scene(name_or_path)` accepts a bundled scene name (`magijax scenes` lists them), the name of a scene in
a folder given by ``scenes_dir=`` or the ``MAGIJAX_SCENES`` environment variable, or a path to any mesh file
trimesh reads (.ply .obj .glb .gltf .off .stl).

Settings come from an optional JSON file beside the mesh, looked up in this order: ``<stem>.json``,
``<stem>_settings.json``, ``settings.json`` (the last is the Macarons per-scene-folder layout). Two layouts
are understood:

magijax layout (Z-up, metres; every key optional)::

    {
      "kind": "outdoor" | "indoor",
      "up_axis": "z" | "y",                 # "y": the mesh and every box below are Y-up, converted on load
      "scene_box":  {"min": [x, y, z], "max": [x, y, z]},   # where the true surface is sampled
      "camera_box": {"min": [x, y, z], "max": [x, y, z]},   # where the agent may fly
      "pose_grid": [nx, ny, nz],            # cell-centre positions over the camera box
      "start_poses": [[ix, iy, iz, i_elev, i_azim], ...],   # grid indices
      "ground_clearance": 1.0               # metres, lowest camera height above the scene box floor
    }

Macarons layout (``{"scene": {"x_min", "x_max", ...}, "camera": {"x_min", "x_max", "pose_l", "pose_w",
"pose_h", "pose_n_theta", "pose_n_azim", "start_positions"}}``), which is Y-up: the mesh is rotated to Z-up by
(x, y, z) -> (x, -z, y); boxes and grid indices are converted with it (Macarons' pose_l / pose_w / pose_h run
along x / y(up) / z). Azimuth indices are kept as they are (our azimuth is about +Z from +X).

Anything not given is derived from the mesh bounds (see `derive_settings`): scene box = mesh bounds;
S = mean extent of the scene box; outdoor camera box = scene box grown by ``0.2 S`` sideways and above,
floor at the ground clearance ``max(0.5 m, 0.02 S)``; indoor camera box = scene box shrunk by the clearance;
pose grid with cells of about ``S / 4`` (outdoor) or ``S / 10`` (indoor); 5 seeded start poses at grid
cells clear of geometry. "Indoor" is detected when the mesh seen from outside its bounds shows mostly back
faces (normals pointing into rooms, see `detect_kind`).

Checks on load (one-line ValueErrors naming the file and the field): unknown settings keys, wrong types,
boxes that are not finite with min < max, a pose grid above `MAX_GRID_CELLS`, a camera box farther than one
scene size from the scene box, given start poses inside geometry, degenerate meshes. A mesh far from the
origin is recentred (`FAR_FROM_ORIGIN_M`; the offset goes in ``settings["offset"]``) and a mesh detected indoor
without a cell inside a room is taken for an object with inverted normals, each with a `SceneWarning`.

The drone pose grid has elevations {-60, -30, 0, 30, 60} deg and 10 azimuth steps of 36 deg (the paper); its
constants and the derived grid shape belong to the action space (`actions.ELEVATIONS_DEG`, `actions.N_AZIMUTH`,
`actions.grid_shape`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .actions import ELEVATIONS_DEG, N_AZIMUTH, grid_shape, scene_action_space

BUNDLED_DIR = Path(__file__).parent / "data" / "scenes"
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")
# The benchmark splits (docs/foundation.md, "Splits"). dev: tune, train and diagnose here (the occupancy model also
# trains on other dev meshes, `occupancy.data.TRAIN_SCENES`). test: the benchmark meshes of ../shared/scenes
# nothing is tuned or trained on (load them with --scenes-dir); report on them once settings are chosen.
SPLITS = {
    "dev": ("castle_60m", "bullring_arena", "gothic_cathedral", "arras_belfry", "vizdoom_my_way_home",
            "openarena_oa_dm4"),
    "test": ("armadillo_statue_30m", "cruiser_cg57", "dragon_statue_40m", "fzk_haus", "samurai_monastery"),
}
N_START_POSES = 5
CAMERA_MARGIN_FRACTION = 0.2     # outdoor camera box grows the scene box by this fraction of S
CLEARANCE_FRACTION = 0.02        # ground clearance / indoor wall margin as a fraction of S ...
MIN_CLEARANCE_M = 0.5            # ... but at least this many metres
SETTINGS_KEYS = ("kind", "up_axis", "scene_box", "camera_box", "pose_grid", "start_poses", "ground_clearance",
                 "offset", "description", "comment")  # the last two are free text, ignored
MAX_GRID_CELLS = 32_768          # pose-grid positions (x 50 orientations); the action space's tables scale with it
FAR_FROM_ORIGIN_M = 1_000.0      # a mesh whose centre is farther than this (and 10 extents) is recentred:
                                 # float32 poses and depths lose centimetres at 1e6 m


class SceneWarning(UserWarning):
    """Something about a scene that was fixed on load (recentred, normals flipped) or that empties a run."""


def _y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def _box_y_up_to_z_up(lo, hi) -> np.ndarray:
    a, b = _y_up_to_z_up(np.asarray(lo)), _y_up_to_z_up(np.asarray(hi))
    return np.stack([np.minimum(a, b), np.maximum(a, b)])


@dataclasses.dataclass
class Scene:
    """A true mesh and its exploration task. Host-side (numpy / trimesh), never traced.

    Attributes:
      name: scene name (file stem for paths).
      path: the mesh file.
      mesh: the true surface, Z-up metres.
      kind: "outdoor" or "indoor".
      scene_box: ``[2, 3]`` min / max corners of the region whose surface counts for coverage.
      camera_box: ``[2, 3]`` min / max corners of where the camera may be.
      grid_shape: (nx, ny, nz) number of cell-centre positions per axis of the camera box.
      start_indices: ``[K, 5]`` int start poses (ix, iy, iz, i_elev, i_azim).
      ground_clearance: metres.
      settings_source: "json", "macarons" or "derived" (what each field came from is in ``settings``).
      settings: the resolved settings as a JSON-able dict (magijax layout).
      intersector: the embree ray caster of the true mesh (`make_intersector`; built from ``mesh`` when not
        given).
    """

    name: str
    path: Path
    mesh: trimesh.Trimesh
    kind: str
    scene_box: np.ndarray
    camera_box: np.ndarray
    grid_shape: tuple[int, int, int]
    start_indices: np.ndarray
    ground_clearance: float
    settings_source: str
    settings: dict

    intersector: Any = dataclasses.field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.intersector is None:
            self.intersector = make_intersector(self.mesh)

    @property
    def scale(self) -> float:
        """S: mean extent of the scene box (the paper); d_th = S / 2."""
        return float(np.mean(self.scene_box[1] - self.scene_box[0]))

    def pose_c2w(self, index) -> np.ndarray:
        """Camera-to-world ``[..., 4, 4]`` float32 of pose indices ``[..., 5]``: the drone action space's
        `DroneGrid.c2w` (`actions.scene_action_space`), the very poses the agent flies."""
        space = scene_action_space(self, "drone")
        return np.asarray(space.c2w(space.state(np.asarray(index))))

    @property
    def start_c2w(self) -> np.ndarray:
        """``[K, 4, 4]`` start poses."""
        return self.pose_c2w(self.start_indices)

    def summary(self) -> dict:
        ext = self.mesh.bounds[1] - self.mesh.bounds[0]
        return {"name": self.name, "kind": self.kind, "faces": int(len(self.mesh.faces)),
                "size_m": [round(float(e), 1) for e in ext], "scale_S": round(self.scale, 2),
                "grid": list(self.grid_shape), "settings": self.settings_source}


def make_intersector(mesh: trimesh.Trimesh):
    """trimesh's embree ray caster (embreex); never the pure-Python fallback."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    return RayMeshIntersector(mesh)


# ------------------------------------------------------------------------------------------- lookup


def bundled_scenes() -> list[str]:
    """Names of the scenes shipped inside the package."""
    return sorted(p.stem for p in BUNDLED_DIR.glob("*") if p.suffix.lower() in MESH_SUFFIXES)


def _mesh_in(folder: Path, name: str) -> Path | None:
    for suffix in MESH_SUFFIXES:
        p = folder / f"{name}{suffix}"
        if p.is_file():
            return p
    sub = folder / name
    if sub.is_dir():  # Macarons layout: one folder per scene holding a mesh and settings.json
        meshes = sorted(p for p in sub.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if len(meshes) == 1:
            return meshes[0]
        if len(meshes) > 1:
            raise ValueError(f"scene folder {sub} holds several meshes {[m.name for m in meshes]}; "
                             "pass the mesh path itself")
    return None


def scene_folders(scenes_dir: str | os.PathLike | None = None) -> list[Path]:
    """Folders searched for scene names, in order: ``scenes_dir``, ``$MAGIJAX_SCENES``, the bundled scenes."""
    return [Path(d) for d in (scenes_dir, os.environ.get("MAGIJAX_SCENES")) if d] + [BUNDLED_DIR]


def find_scene(name_or_path: str | os.PathLike, scenes_dir: str | os.PathLike | None = None) -> Path:
    """Resolve a scene name or mesh path to a mesh file.

    Raises FileNotFoundError for a path that does not exist and ValueError for an unknown name.
    """
    s = str(name_or_path)
    p = Path(s).expanduser()
    looks_like_path = (os.sep in s or p.suffix.lower() in MESH_SUFFIXES or s.startswith("."))
    if p.is_file():
        return p
    if p.is_dir():
        found = _mesh_in(p.parent, p.name)
        if found is not None:
            return found
        raise FileNotFoundError(f"no mesh file ({', '.join(MESH_SUFFIXES)}) in scene folder {p}")
    if looks_like_path:
        raise FileNotFoundError(f"mesh file not found: {p}")
    folders = scene_folders(scenes_dir)
    for folder in folders:
        if folder.is_dir():
            found = _mesh_in(folder, s)
            if found is not None:
                return found
    raise ValueError(f"unknown scene {s!r}: not a file, and not found in {[str(f) for f in folders]}. "
                     f"Bundled scenes: {', '.join(bundled_scenes())}. Pass a mesh path, --scenes-dir "
                     "or set MAGIJAX_SCENES.")


def read_mesh(path: Path) -> trimesh.Trimesh:
    """Read any mesh trimesh understands as one triangle mesh, with clear errors naming the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds for a bad file
        raise ValueError(f"could not read mesh file {path}: {type(e).__name__}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(getattr(mesh, "faces", ())) == 0:
        raise ValueError(f"mesh file {path} holds no triangles (empty mesh); check the file or export "
                         "it again with faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh file {path} has non-finite vertex coordinates")
    mesh.remove_unreferenced_vertices()
    if not mesh.area > 0 or not np.max(mesh.extents) > 0:
        raise ValueError(f"mesh file {path} is degenerate (total area {mesh.area:.3g} m^2, extents "
                         f"{np.round(mesh.extents, 6).tolist()} m): its triangles have no area")
    return mesh


def settings_file(mesh_path: Path) -> Path | None:
    """The settings JSON `load_scene` reads for a mesh (``<stem>.json``, ``<stem>_settings.json``, then
    ``settings.json``), or None."""
    for cand in (mesh_path.with_suffix(".json"), mesh_path.with_name(mesh_path.stem + "_settings.json"),
                 mesh_path.with_name("settings.json")):
        if cand.is_file():
            return cand
    return None


def _read_settings(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"could not read scene settings {path}: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"scene settings {path} must hold a JSON object")
    return data


def _check_settings(data: dict, path: Path) -> dict:
    """The magijax-layout settings of ``path`` with their types checked (boxes are checked by `_box`); one
    ValueError naming the file and the field for the first problem."""
    import difflib

    unknown = [k for k in data if k not in SETTINGS_KEYS]
    if unknown:
        hints = {k: difflib.get_close_matches(k, SETTINGS_KEYS, n=1) for k in unknown}
        said = ", ".join(f"{k!r}" + (f" (did you mean {h[0]!r}?)" if h else "") for k, h in hints.items())
        raise ValueError(f"scene settings {path}: unknown field {said}; the fields are {', '.join(SETTINGS_KEYS)}")

    def integral(v) -> bool:
        return (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, float) and v.is_integer())

    def ints(value, what, shape):
        a = np.asarray(value, dtype=object)
        if shape == (None, 5) and a.ndim == 1:  # one start pose
            a = a.reshape(1, -1)
        if a.ndim != len(shape) or any(n is not None and a.shape[i] != n for i, n in enumerate(shape)) or \
                a.size == 0 or not all(integral(v) for v in a.ravel()):
            want = "3 integers [nx, ny, nz]" if shape == (3,) else "a list of [ix, iy, iz, i_elev, i_azim] integer lists"
            raise ValueError(f"scene settings {path}: {what} must be {want}, got {value!r}")
        return a.astype(np.float64).astype(np.int64)

    out = {k: v for k, v in data.items() if v is not None and k not in ("description", "comment")}  # null: derive
    if "kind" in out and out["kind"] not in ("outdoor", "indoor"):
        raise ValueError(f"scene settings {path}: kind must be 'outdoor' or 'indoor', got {out['kind']!r}")
    if "up_axis" in out and out["up_axis"] not in ("z", "y"):
        raise ValueError(f"scene settings {path}: up_axis must be 'z' or 'y', got {out['up_axis']!r}")
    if "pose_grid" in out:
        out["pose_grid"] = ints(out["pose_grid"], "pose_grid", (3,)).tolist()
    if "start_poses" in out:
        out["start_poses"] = ints(out["start_poses"], "start_poses", (None, 5))
    if "ground_clearance" in out:
        c = out["ground_clearance"]
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not (np.isfinite(c) and c > 0):
            raise ValueError(f"scene settings {path}: ground_clearance must be a finite number of metres > 0, "
                             f"got {c!r}")
    for key in ("scene_box", "camera_box"):
        if key in out:
            out[key] = _box(out[key], key, path)
    if "offset" in out:
        o = np.asarray(out["offset"], dtype=object)
        if o.shape != (3,) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                                      for v in o):
            raise ValueError(f"scene settings {path}: offset must be 3 finite numbers (metres), got {out['offset']!r}")
        out["offset"] = o.astype(np.float64)
    return out


def _from_macarons(data: dict, path: Path) -> dict:
    """Convert the Macarons (Y-up) settings layout into the magijax layout (Z-up)."""
    try:
        sc, cam = data["scene"], data["camera"]
        out = {"up_axis": "y",
               "scene_box": _box(_box_y_up_to_z_up(*_box([sc["x_min"], sc["x_max"]], "scene x_min / x_max", path)),
                                 "scene x_min / x_max", path),
               "camera_box": _box(_box_y_up_to_z_up(*_box([cam["x_min"], cam["x_max"]], "camera x_min / x_max",
                                                         path)), "camera x_min / x_max", path)}
        nl, nw, nh = int(cam["pose_l"]), int(cam["pose_w"]), int(cam["pose_h"])
        if int(cam.get("pose_n_theta", 5)) != len(ELEVATIONS_DEG) or int(cam.get("pose_n_azim", 10)) != N_AZIMUTH:
            raise ValueError("only pose_n_theta = 5 and pose_n_azim = 10 are supported")
        out["pose_grid"] = [nl, nh, nw]
        starts = np.asarray(cam["start_positions"], np.int64).reshape(-1, 5)
        out["start_poses"] = np.stack([starts[:, 0], nh - 1 - starts[:, 2], starts[:, 1],
                                       starts[:, 3], starts[:, 4]], axis=1)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"scene settings {path} look like the Macarons layout but are malformed: {e}") from e
    return out


def _box(value, what: str, path) -> np.ndarray:
    try:
        if isinstance(value, dict):
            box = np.array([value["min"], value["max"]], np.float64)
        else:
            box = np.asarray(value, np.float64)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
            raise ValueError("need finite min < max, 3 numbers each")
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{what} in {path} is invalid ({e}); expected {{'min': [x, y, z], 'max': [x, y, z]}}")
    return box


# -------------------------------------------------------------------------------------- derivation


def cast_rays(intersector, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one ray-casting core: embree finds the first triangle along each ray (in float32), the hit is then
    recomputed in float64 as the exact intersection with that triangle's plane.

    Args:
      intersector: `make_intersector` of the mesh.
      origins, dirs: ``[M, 3]`` float64 rays; ``dirs`` need not be unit (embree normalises them itself).
    Returns:
      ``t: [M]`` float64 ray parameter of the plane intersection (``origin + t dir``; inf where nothing is
      hit), ``tri: [M]`` int hit face (-1 where none), ``facing: [M]`` float64 ``n . dir`` of the hit face's
      normal (0 where none; > 0: a back face). Grazing hits (``|n . dir| < 1e-12``) divide by
      ``+-1e-12``, keeping the sign.
    """
    tri = intersector.intersects_first(origins, dirs)
    t = np.full(len(origins), np.inf)
    facing = np.zeros(len(origins))
    hit = np.flatnonzero(tri >= 0)
    if len(hit):
        mesh = intersector.mesh
        n = mesh.face_normals[tri[hit]]
        p0 = mesh.triangles[tri[hit], 0]
        denom = (n * dirs[hit]).sum(axis=1)
        num = (n * (p0 - origins[hit])).sum(axis=1)
        t[hit] = num / np.where(np.abs(denom) < 1e-12, np.copysign(1e-12, denom), denom)
        facing[hit] = denom
    return t, tri, facing


def first_hits(intersector, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast along unit ``dirs [M, 3]``: (distance to the first hit, inf where none; whether the hit face
    is a back face, i.e. its normal points along the ray). See `cast_rays`."""
    t, _, facing = cast_rays(intersector, origins, dirs)
    return np.abs(t), facing > 0


def floor_below(scene, point) -> float:
    """z of the first surface straight below ``point [3]`` that faces up at it: the floor a wheeled robot
    started at ``point`` stands on. The scene box's floor where nothing is hit or the first hit is a back
    face (the point is inside geometry or under an overhang seen from inside)."""
    p = np.asarray(point, np.float64).reshape(1, 3)
    dist, back = first_hits(scene.intersector, p, np.array([[0.0, 0.0, -1.0]]))
    return float(p[0, 2] - dist[0]) if np.isfinite(dist[0]) and not back[0] else float(scene.scene_box[0][2])


_AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)


def axis_hits(intersector, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[M, 6]`` hit and back-face flags of the six axis rays from each point."""
    dist, back = first_hits(intersector, np.repeat(points, 6, axis=0), np.tile(_AXES, (len(points), 1)))
    return np.isfinite(dist).reshape(-1, 6), back.reshape(-1, 6)


def detect_kind(mesh: trimesh.Trimesh, intersector, seed: int = 0) -> str:
    """"indoor" when the mesh, seen from outside its bounds, mostly shows back faces.

    Indoor meshes (rooms, game maps) have normals pointing into the rooms, so rays cast inward from above
    and from the four sides first hit back faces; outdoor meshes (buildings, statues) show front faces.
    Measured on the 17 benchmark meshes: back-face share 0.87-1.0 for the game maps, <= 0.27 otherwise.
    """
    lo, hi = mesh.bounds
    rng = np.random.default_rng(seed)
    n = 256
    origins, dirs = [], []
    for axis, sign in ((2, 1), (0, 1), (0, -1), (1, 1), (1, -1)):
        pts = lo + rng.random((n, 3)) * (hi - lo)
        pts[:, axis] = hi[axis] + 1.0 if sign > 0 else lo[axis] - 1.0
        d = np.zeros((n, 3))
        d[:, axis] = -sign
        origins.append(pts)
        dirs.append(d)
    dist, back = first_hits(intersector, np.concatenate(origins), np.concatenate(dirs))
    hit = np.isfinite(dist)
    return "indoor" if hit.any() and back[hit].mean() > 0.5 else "outdoor"


_DISTANCE_TREES: dict = {}


def distance_to_mesh(mesh: trimesh.Trimesh, points, n: int = 400_000) -> tuple[np.ndarray, float]:
    """(``[M]`` distance in metres of each point ``[M, 3]`` to the nearest of ``n`` area-weighted surface
    samples and the vertices, the samples' spacing ``sqrt(area / n)``): the distance to the mesh from above,
    too large by at most about the spacing. The samples are drawn once per mesh (seed 0)."""
    key = (id(mesh), n)
    if key not in _DISTANCE_TREES:  # the mesh is kept beside its tree, so its id stays its own
        _DISTANCE_TREES[key] = (mesh, _surface_tree(mesh, n))
    tree = _DISTANCE_TREES[key][1]
    dist = tree.query(np.asarray(points, np.float64).reshape(-1, 3))[0]
    return np.asarray(dist, np.float64), float(np.sqrt(mesh.area / n))


def segment_clearance(mesh: trimesh.Trimesh, a, b, n: int = 32) -> tuple[np.ndarray, float]:
    """(``[...]`` the smallest `distance_to_mesh` of ``n`` points evenly spaced along each segment ``a -> b``
    (``[..., 3]`` each) ahead of its start, ``a`` itself left out as `actions.segment_blocked` leaves out
    ``t = 0``; the samples' spacing): how close a straight move comes to the mesh."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    along = a[..., None, :] + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a)[..., None, :]
    dist, spacing = distance_to_mesh(mesh, along)
    return dist.reshape(along.shape[:-1]).min(-1), spacing


def _surface_tree(mesh: trimesh.Trimesh, n: int):
    """A kd-tree of ``n`` area-weighted surface samples (seed 0) and the mesh's vertices."""
    from scipy.spatial import cKDTree

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return cKDTree(np.concatenate([pts, mesh.vertices]))


def _surface_kdtree(mesh: trimesh.Trimesh, spacing: float):
    return _surface_tree(mesh, int(np.clip(mesh.area / max(spacing, 1e-9) ** 2, 2_000, 400_000)))


def clear_of_geometry(scene_like, points: np.ndarray, clearance: float) -> np.ndarray:
    """``[M]`` bool: points at least ``clearance`` from the surface (dense surface samples; their spacing is
    far below the clearance) and, for outdoor scenes, not enclosed by geometry; indoor points must be
    inside a room (not in the void around or between rooms)."""
    mesh, intersector, kind = scene_like
    tree = _surface_kdtree(mesh, clearance / 4.0)
    far = tree.query(points, k=1)[0] >= clearance
    hit, back = axis_hits(intersector, points)
    if kind == "indoor":  # inside a room: walls, floor and ceiling all around, seen from their front
        return far & hit.all(axis=1) & ~back.any(axis=1)
    inside = hit.all(axis=1)
    if mesh.is_watertight:
        inside |= mesh.contains(points)
    return far & ~inside


def derive_settings(mesh: trimesh.Trimesh, intersector, given: dict, seed: int = 0) -> dict:
    """Fill every setting not in ``given`` from the mesh bounds (see the module docstring).

    The normals are not trusted blindly: a kind detected as indoor (not given) under which no pose-grid
    cell lies inside a room is taken for an object with inverted normals, and the scene is derived as
    outdoor instead, with a `SceneWarning`."""
    if given.get("kind") is None and given.get("start_poses") is None:
        kind = detect_kind(mesh, intersector, seed)
        try:
            return _derive(mesh, intersector, {**given, "kind": kind}, seed)
        except _NoFreeCell:
            if kind != "indoor":
                raise
        import warnings

        warnings.warn("the mesh shows mostly back faces from outside (indoor), but no pose-grid cell lies inside "
                      "a room: taken for an outdoor object with inverted normals (set \"kind\" in its settings "
                      "JSON to decide)", SceneWarning, stacklevel=3)
        return _derive(mesh, intersector, {**given, "kind": "outdoor"}, seed)
    return _derive(mesh, intersector, given, seed)


class _NoFreeCell(ValueError):
    """No pose-grid cell of the camera box is clear of geometry."""


def _derive(mesh: trimesh.Trimesh, intersector, given: dict, seed: int = 0) -> dict:
    out = dict(given)
    lo, hi = mesh.bounds
    scene_box = out.get("scene_box")
    if scene_box is None:
        scene_box = np.stack([lo, hi]).astype(np.float64)
    out["scene_box"] = scene_box
    S = float(np.mean(scene_box[1] - scene_box[0]))
    kind = out.get("kind") or detect_kind(mesh, intersector, seed)
    if kind not in ("outdoor", "indoor"):
        raise ValueError(f"scene kind must be 'outdoor' or 'indoor', got {kind!r}")
    out["kind"] = kind
    clearance = float(out.get("ground_clearance", max(MIN_CLEARANCE_M, CLEARANCE_FRACTION * S)))
    out["ground_clearance"] = clearance
    if out.get("camera_box") is None:
        if kind == "outdoor":
            m = CAMERA_MARGIN_FRACTION * S
            cam_lo = scene_box[0] - np.array([m, m, 0.0])
            cam_lo[2] = scene_box[0][2] + clearance
            cam_hi = scene_box[1] + m
        else:
            cam_lo = scene_box[0] + clearance
            cam_hi = scene_box[1] - clearance
        out["camera_box"] = np.stack([cam_lo, np.maximum(cam_hi, cam_lo + 1e-3)])
    cam_box = out["camera_box"]
    if out.get("pose_grid") is None:
        out["pose_grid"] = list(grid_shape(cam_box[1] - cam_box[0], S, kind))
    grid = np.asarray(out["pose_grid"], np.int64)
    if grid.shape != (3,) or np.any(grid < 1):
        raise ValueError(f"pose_grid must be 3 positive integers, got {out['pose_grid']}")
    if int(np.prod(grid)) > MAX_GRID_CELLS:
        raise ValueError(f"pose_grid {grid.tolist()} has {int(np.prod(grid))} positions, more than the "
                         f"{MAX_GRID_CELLS} the action space holds in memory; use coarser cells")
    reach = S  # the camera must see the scene: its box within one scene size of the scene box
    if np.any(cam_box[0] > scene_box[1] + reach) or np.any(cam_box[1] < scene_box[0] - reach):
        raise ValueError(f"camera_box {np.round(cam_box, 2).tolist()} is farther than one scene size "
                         f"({S:.1f} m) from the scene_box {np.round(scene_box, 2).tolist()}; check its units / axes")
    if out.get("start_poses") is None:
        out["start_poses"] = _derive_starts(mesh, intersector, kind, cam_box, grid, scene_box, clearance, seed)
    starts = np.asarray(out["start_poses"], np.int64).reshape(-1, 5)
    limits = np.array([*grid, len(ELEVATIONS_DEG), N_AZIMUTH])
    if len(starts) == 0 or np.any(starts < 0) or np.any(starts >= limits):
        raise ValueError(f"start_poses must be grid indices below {limits.tolist()}, got {starts.tolist()}")
    out["start_poses"] = starts
    return out


def _cell_centres(cam_box, grid, idx) -> np.ndarray:
    """``[M, 3]`` float64 centres of pose-grid cells ``idx [M, 3]`` over the camera box (the host-side twin of
    the action space's position table, used before a scene exists)."""
    return cam_box[0] + (np.asarray(idx) + 0.5) * ((cam_box[1] - cam_box[0]) / np.asarray(grid))


def _derive_starts(mesh, intersector, kind, cam_box, grid, scene_box, clearance, seed) -> np.ndarray:
    cell = (cam_box[1] - cam_box[0]) / grid
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in grid], indexing="ij"), -1).reshape(-1, 3)
    pos = _cell_centres(cam_box, grid, idx)
    ok = clear_of_geometry((mesh, intersector, kind), pos, max(clearance, 0.25 * float(cell.min())))
    free = np.flatnonzero(ok)
    if len(free) == 0:
        hint = (" Indoor cells must lie inside a room (walls, floor and ceiling all round, seen from their front "
                "faces): for an object or building, set \"kind\": \"outdoor\"." if kind == "indoor" else "")
        raise _NoFreeCell("no pose-grid cell of the camera box is clear of geometry; give camera_box / "
                          f"start_poses in the scene's settings JSON.{hint}")
    rng = np.random.default_rng(seed)
    order = rng.permutation(free)
    centre = 0.5 * (scene_box[0] + scene_box[1])
    azim_step = 360.0 / N_AZIMUTH
    starts = []
    for j in range(N_START_POSES):  # fewer free cells than starts: reuse cells with other headings
        c, turn = order[j % len(order)], j // len(order)
        p = pos[c]
        if kind == "outdoor":  # face the scene centre, level
            d = centre - p
            ia = (int(np.round(np.degrees(np.arctan2(d[1], d[0])) / azim_step)) + 3 * turn) % N_AZIMUTH
        else:  # look down the longest free horizontal direction (the next longest on reuse)
            a = np.radians(np.arange(N_AZIMUTH) * azim_step)
            dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
            dist, _ = first_hits(intersector, np.repeat(p[None], N_AZIMUTH, 0), dirs)
            ia = int(np.argsort(-np.minimum(dist, 1e9), kind="stable")[turn % N_AZIMUTH])
        starts.append([*idx[c], ELEVATIONS_DEG.index(0.0), ia])
    return np.asarray(starts, np.int64)


# -------------------------------------------------------------------------------------------- load


def _far_offset(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The translation that brings a far-from-origin mesh home (its bounds' centre in x, y, its floor in
    z), or None when the mesh is near enough (`FAR_FROM_ORIGIN_M`, and 10 extents)."""
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    if np.linalg.norm(centre) <= max(FAR_FROM_ORIGIN_M, 10.0 * float(np.max(hi - lo))):
        return None
    return np.array([centre[0], centre[1], lo[2]])


def _check_given_starts(mesh, intersector, s: dict, path) -> None:
    """Refuse start poses from a settings file that lie inside geometry (or, indoors, outside every
    room), naming them."""
    box, grid = s["camera_box"], np.asarray(s["pose_grid"])
    starts = s["start_poses"]
    pos = _cell_centres(box, grid, starts[:, :3])
    ok = clear_of_geometry((mesh, intersector, s["kind"]), pos, 0.5 * s["ground_clearance"])
    if not ok.all():
        bad = starts[~ok].tolist()
        raise ValueError(f"scene settings {path}: start_poses {bad} (at {np.round(pos[~ok], 2).tolist()} m) are "
                         f"inside or within {0.5 * s['ground_clearance']:.2f} m of geometry; pick other grid cells")


def load_scene(name_or_path: str | os.PathLike, scenes_dir: str | os.PathLike | None = None,
               seed: int = 0) -> Scene:
    """Load a scene by bundled name, by name in ``scenes_dir`` / ``$MAGIJAX_SCENES``, or from a mesh path.

    ``seed`` only affects derived settings (start poses); settings from JSON are used as they are.
    """
    path = find_scene(name_or_path, scenes_dir)
    mesh = read_mesh(path)
    settings_path = settings_file(path)
    given, source = {}, "derived"
    if settings_path is not None:
        raw = _read_settings(settings_path)
        if "camera" in raw and "scene" in raw:
            given, source = _from_macarons(raw, settings_path), "macarons"
        else:
            given, source = _check_settings(raw, settings_path), "json"
            if given.get("up_axis", "z") == "y":
                for key in ("scene_box", "camera_box"):
                    if key in given:
                        given[key] = _box_y_up_to_z_up(*given[key])
    if given.get("up_axis") == "y":  # a proper rotation: face winding and normals stay consistent
        mesh.vertices = _y_up_to_z_up(mesh.vertices)
    offset = given.pop("offset", None)
    if offset is not None:  # given (e.g. the settings a recentred scene recorded): boxes are in its frame already
        mesh.apply_translation(-offset)
    elif (offset := _far_offset(mesh)) is not None:
        import warnings

        mesh.apply_translation(-offset)
        for key in ("scene_box", "camera_box"):
            if key in given:
                given[key] = given[key] - offset
        warnings.warn(f"{path.name}: mesh centre {np.round(offset, 1).tolist()} m is far from the origin "
                      f"(float32 poses and depths would lose precision); recentred by -offset, recorded in "
                      f"settings['offset']", SceneWarning, stacklevel=2)
    scene_box = given.get("scene_box")
    if scene_box is not None and not np.any(np.all((mesh.vertices >= scene_box[0]) &
                                                   (mesh.vertices <= scene_box[1]), axis=1)):
        raise ValueError(f"scene_box of {settings_path} contains no vertex of {path}")
    intersector = make_intersector(mesh)
    try:
        s = derive_settings(mesh, intersector, given, seed)
    except ValueError as e:
        where = settings_path if settings_path is not None else path
        raise ValueError(f"{where}: {e}") from None
    if "start_poses" in given:  # derived starts are clear by construction; given ones are checked
        _check_given_starts(mesh, intersector, s, settings_path)
    settings = {"kind": s["kind"], "scene_box": {"min": s["scene_box"][0].tolist(), "max": s["scene_box"][1].tolist()},
                "camera_box": {"min": s["camera_box"][0].tolist(), "max": s["camera_box"][1].tolist()},
                "pose_grid": [int(v) for v in s["pose_grid"]], "start_poses": s["start_poses"].tolist(),
                "ground_clearance": s["ground_clearance"]}
    if offset is not None:
        settings["offset"] = offset.tolist()
    scene = Scene(name=path.stem, path=path, mesh=mesh,
                  kind=s["kind"], scene_box=s["scene_box"], camera_box=s["camera_box"],
                  grid_shape=tuple(int(v) for v in s["pose_grid"]), start_indices=s["start_poses"],
                  ground_clearance=s["ground_clearance"], settings_source=source, settings=settings,
                  intersector=intersector)  # reuse the caster built for derivation
    return scene
