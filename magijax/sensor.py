"""The simulated depth camera: exact depth (and shaded RGB) of the true mesh by ray casting.

Host-side (numpy + trimesh's embree ray caster, embreex). The planner never calls this: it only sees what
the sensor returned. Embree finds the first triangle along each pixel ray (in float32); the depth is then
recomputed in float64 as the exact intersection with that triangle's plane, so it is exact up to float64
rounding wherever embree picked the right triangle.

Depth is z-depth in the OpenCV camera frame (distance along the optical axis, not along the ray), 0 where the
ray hits nothing or the hit lies beyond ``max_range``.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .camera import Camera, depth_to_points
from .checks import check_c2w
from .scene import Scene, cast_rays, first_hits

DEFAULT_MAX_RANGE_FRACTION = 3.0  # max range = this x S unless given
AMBIENT = 0.25
DEFAULT_ALBEDO = np.array([0.8, 0.8, 0.8])


def _as_poses(c2w) -> tuple[np.ndarray, bool]:
    c2w = np.asarray(check_c2w(c2w), np.float64)
    return c2w.reshape(-1, 4, 4), c2w.ndim == 2


def _face_albedo(scene: Scene) -> np.ndarray:
    """``[F, 3]`` face colours in [0, 1]: the mesh's own colours where it has them, else light grey."""
    mesh = scene.mesh
    visual = getattr(mesh, "visual", None)
    try:
        if visual is not None and visual.kind in ("face", "vertex"):
            return np.asarray(visual.face_colors[:, :3], np.float64) / 255.0
    except Exception:  # texture visuals and exotic materials: fall back to grey
        pass
    return np.broadcast_to(DEFAULT_ALBEDO, (len(mesh.faces), 3))


@functools.lru_cache(maxsize=16)
def _pixel_directions(height: int, width: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``[H*W, 3]`` float64 camera-frame directions with z = 1 (cached: the same camera every step)."""
    cam = Camera(fx=fx, fy=fy, cx=cx, cy=cy, height=height, width=width)
    dirs = np.asarray(cam.pixel_directions(), np.float64).reshape(-1, 3)
    dirs.setflags(write=False)
    return dirs


def _camera_directions(cam: Camera) -> np.ndarray:
    return _pixel_directions(cam.height, cam.width, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))


def cast_views(scene: Scene, cams, c2w) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cast one ray per pixel of every camera in ``cams`` for each pose, all in one embree call.

    Args:
      cams: a sequence of `Camera`; c2w: ``[B, 4, 4]`` poses.
    Returns: per camera, ``depth: [B, H, W]`` float64 z-depth (inf where nothing is hit) and ``tri: [B, H, W]``
      hit face index (-1 where nothing is hit).
    """
    rot, origin = c2w[:, :3, :3], c2w[:, :3, 3]
    dirs, origins, sizes = [], [], []
    for cam in cams:
        dirs_cam = _camera_directions(cam)  # z = 1
        dirs.append(np.matmul(dirs_cam[None], np.swapaxes(rot, 1, 2)).reshape(-1, 3))  # matmul: einsum is 5x slower
        origins.append(np.repeat(origin, len(dirs_cam), axis=0))
        sizes.append(len(c2w) * len(dirs_cam))
    t, tri, _ = cast_rays(scene.intersector, np.concatenate(origins), np.concatenate(dirs))
    depth = np.where(t > 0, t, np.inf)  # dirs have unit camera-z, so the ray parameter is the z-depth
    out, at = [], 0
    for cam, n in zip(cams, sizes):
        shape = (len(c2w), cam.height, cam.width)
        out.append((depth[at:at + n].reshape(shape), tri[at:at + n].reshape(shape)))
        at += n
    return out


def cast(scene: Scene, cam: Camera, c2w) -> tuple[np.ndarray, np.ndarray]:
    """`cast_views` of one camera: ``depth [B, H, W]`` (inf = no hit) and ``tri [B, H, W]`` (-1 = no hit)."""
    return cast_views(scene, [cam], c2w)[0]


def _sensor_depth(depth: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(float32 depth with 0 where nothing is hit within ``max_range``, the kept mask)."""
    keep = np.isfinite(depth) & (depth <= max_range)
    return np.where(keep, depth, 0.0).astype(np.float32), keep


def capture_depths(scene: Scene, cams, c2w, max_range: float | None = None) -> list[np.ndarray]:
    """`capture_depth` of several cameras at the same poses, in one embree call: per camera ``[B, H, W]``
    float32 (or ``[H, W]`` for one ``[4, 4]`` pose), 0 = no hit."""
    poses, single = _as_poses(c2w)
    max_range = DEFAULT_MAX_RANGE_FRACTION * scene.scale if max_range is None else max_range
    out = [_sensor_depth(d, max_range)[0] for d, _ in cast_views(scene, cams, poses)]
    return [d[0] for d in out] if single else out


def capture_depth(scene: Scene, cam: Camera, c2w, max_range: float | None = None,
                  return_rgb: bool = False):
    """Exact z-depth of the true mesh seen from ``c2w``.

    Args:
      scene: the scene (its true mesh is ray cast).
      cam: intrinsics; one ray through each pixel centre.
      c2w: ``[4, 4]`` or ``[B, 4, 4]`` camera-to-world poses; many poses go to embree in one call.
      max_range: metres; hits farther than this read 0. Default ``3 S``.
      return_rgb: also return a shaded image.
    Returns:
      ``depth: [H, W]`` (or ``[B, H, W]``) float32 metres, 0 = no hit; with ``return_rgb`` also
      ``rgb: [H, W, 3]`` (or ``[B, H, W, 3]``) float32 in [0, 1]: Lambert shading of face colours under a
      headlight, ``albedo * (0.25 + 0.75 |n . view|)``, black where nothing is hit.
    """
    poses, single = _as_poses(c2w)
    if max_range is None:
        max_range = DEFAULT_MAX_RANGE_FRACTION * scene.scale
    depth, tri = cast(scene, cam, poses)
    out, keep = _sensor_depth(depth, max_range)
    if not return_rgb:
        return out[0] if single else out
    dirs_cam = _camera_directions(cam).reshape(cam.height, cam.width, 3)
    view = np.einsum("bij,hwj->bhwi", poses[:, :3, :3], dirs_cam)
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    t = np.where(keep, tri, 0)
    normals = scene.mesh.face_normals[t]
    shade = AMBIENT + (1.0 - AMBIENT) * np.abs(np.einsum("...i,...i->...", normals, view))
    rgb = (_face_albedo(scene)[t] * shade[..., None] * keep[..., None]).astype(np.float32)
    return (out[0], rgb[0]) if single else (out, rgb)


def backproject_each(cam: Camera, c2w, depth) -> list[np.ndarray]:
    """World points ``[M_i, 3]`` (float32) of the pixels with depth > 0 of each of many depth maps, one
    array per map, from one device call.

    Args:
      c2w: ``[4, 4]`` or ``[B, 4, 4]``; depth: ``[H, W]`` or ``[B, H, W]`` z-depth.
    """
    poses, _ = _as_poses(c2w)
    depth = np.asarray(depth, np.float32).reshape(len(poses), cam.height, cam.width)
    pts, valid = jax.vmap(depth_to_points, (None, 0, 0))(cam, poses.astype(np.float32), depth)
    pts, valid = np.asarray(pts).reshape(len(poses), -1, 3), np.asarray(valid).reshape(len(poses), -1)
    return [p[v] for p, v in zip(pts, valid)]


def backproject(cam: Camera, c2w, depth) -> np.ndarray:
    """World points ``[M, 3]`` (float32) of the pixels with depth > 0 of one or many depth maps, concatenated
    (`backproject_each`)."""
    return np.concatenate(backproject_each(cam, c2w, depth))


def segment_hits_mesh(scene: Scene, start, end, margin: float = 0.0) -> np.ndarray:
    """Whether the straight move ``start -> end`` (``[M, 3]`` each, or ``[3]``) meets the true mesh.

    The simulator's collision check (never used by the planner): a move is blocked when the first surface
    along the segment lies closer than ``|end - start| + margin``, so a pose never ends inside geometry or
    within ``margin`` of a surface straight ahead. Zero-length moves (pure rotations) are never blocked.
    Returns ``[M]`` bool (or a bool for ``[3]`` inputs).
    """
    p0 = np.atleast_2d(np.asarray(start, np.float64))
    p1 = np.atleast_2d(np.asarray(end, np.float64))
    if p0.shape != p1.shape or p0.shape[1] != 3:
        raise ValueError(f"start and end must both be [M, 3], got {p0.shape} and {p1.shape}")
    delta = p1 - p0
    length = np.linalg.norm(delta, axis=1)
    moving = length > 0
    blocked = np.zeros(len(p0), bool)
    if moving.any():
        dist, _ = first_hits(scene.intersector, p0[moving], delta[moving] / length[moving, None])
        blocked[moving] = dist < length[moving] + margin
    return blocked if np.ndim(start) > 1 else bool(blocked[0])
