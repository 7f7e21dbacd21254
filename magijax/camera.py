"""Pinhole camera, camera-to-world poses and projection.

Conventions (docs/foundation.md):
- World is Z-up, metres.
- Camera frame is OpenCV: x right, y down, z forward. A pose is a camera-to-world matrix ``c2w: [4, 4]``.
- Pixel (row i, column j) has its centre at image coordinates ``(u, v) = (j + 0.5, i + 0.5)``;
  ``u = fx x / z + cx``, ``v = fy y / z + cy``.
- Azimuth is measured about +Z from +X, elevation above the horizontal plane; there is never roll, so the
  camera's x axis stays horizontal.

Everything here is pure JAX and works under ``jit`` and ``vmap``. Poses are float32.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

NEAR = 0.05  # metres: the near plane of every projection (renderer, novelty marking, carving)


@struct.dataclass
class Camera:
    """Pinhole intrinsics. ``height`` and ``width`` are static (they fix array shapes); ``fx, fy, cx, cy``
    are in pixels and are pytree leaves, so a ``Camera`` can be passed through ``jit``."""

    fx: float
    fy: float
    cx: float
    cy: float
    height: int = struct.field(pytree_node=False, default=36)
    width: int = struct.field(pytree_node=False, default=64)

    @classmethod
    def from_fov(cls, height: int, width: int, fov_y_deg: float) -> "Camera":
        """Square pixels (fx = fy), principal point at the image centre, vertical field of view
        ``fov_y_deg`` spanning the ``height`` side."""
        height, width = int(height), int(width)
        if height <= 0 or width <= 0:
            raise ValueError(f"Camera size must be positive, got height={height}, width={width}")
        if not 0.0 < float(fov_y_deg) < 180.0:
            raise ValueError(f"fov_y_deg must lie in (0, 180), got {fov_y_deg}")
        f = 0.5 * height / math.tan(math.radians(float(fov_y_deg)) / 2.0)
        return cls(fx=f, fy=f, cx=0.5 * width, cy=0.5 * height, height=height, width=width)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def pixel_centres(self) -> jax.Array:
        """``[H, W, 2]`` image coordinates (u, v) of every pixel centre."""
        v, u = jnp.meshgrid(jnp.arange(self.height, dtype=jnp.float32) + 0.5,
                            jnp.arange(self.width, dtype=jnp.float32) + 0.5, indexing="ij")
        return jnp.stack([u, v], axis=-1)

    def pixel_directions(self) -> jax.Array:
        """``[H, W, 3]`` camera-frame ray directions through pixel centres, scaled so that z = 1
        (a point at z-depth d along pixel p is ``d * pixel_directions()[p]``)."""
        uv = self.pixel_centres()
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


# --------------------------------------------------------------------------------------------- poses


def forward_from_angles(elevation_deg, azimuth_deg) -> jax.Array:
    """Unit viewing direction ``[..., 3]`` in the world for elevation / azimuth in degrees."""
    e = jnp.deg2rad(jnp.asarray(elevation_deg, jnp.float32))
    a = jnp.deg2rad(jnp.asarray(azimuth_deg, jnp.float32))
    return jnp.stack([jnp.cos(e) * jnp.cos(a), jnp.cos(e) * jnp.sin(a), jnp.sin(e)], axis=-1)


def c2w_from_angles(position, elevation_deg, azimuth_deg) -> jax.Array:
    """Camera-to-world ``[..., 4, 4]`` from a position ``[..., 3]`` and elevation / azimuth in degrees.

    The camera's z axis is the viewing direction, its x axis (right) is horizontal, ``(sin a, -cos a, 0)``,
    and its y axis (down) is ``z cross x``. The right axis depends on azimuth only, so the pose is well
    defined even when looking straight up or down.
    """
    position = jnp.asarray(position, jnp.float32)
    a = jnp.deg2rad(jnp.asarray(azimuth_deg, jnp.float32))
    z = forward_from_angles(elevation_deg, azimuth_deg)
    x = jnp.stack([jnp.sin(a), -jnp.cos(a), jnp.zeros_like(a)], axis=-1)
    y = jnp.cross(z, x)
    rot = jnp.stack([x, y, z], axis=-1)  # columns are the camera axes in world coordinates
    return pose_matrix(rot, position)


def pose_matrix(rotation, position) -> jax.Array:
    """``[..., 4, 4]`` camera-to-world from ``rotation [..., 3, 3]`` (columns: the camera axes in the world)
    and ``position [..., 3]`` (broadcast to the rotation's batch shape)."""
    rotation = jnp.asarray(rotation, jnp.float32)
    batch = rotation.shape[:-2]
    position = jnp.broadcast_to(jnp.asarray(position, jnp.float32), batch + (3,))
    top = jnp.concatenate([rotation, position[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def angles_from_direction(direction) -> tuple[jax.Array, jax.Array]:
    """(elevation_deg, azimuth_deg) of a viewing direction ``[..., 3]`` (need not be unit)."""
    d = jnp.asarray(direction, jnp.float32)
    horiz = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    elev = jnp.rad2deg(jnp.arctan2(d[..., 2], horiz))
    azim = jnp.rad2deg(jnp.arctan2(d[..., 1], d[..., 0]))
    return elev, azim


def look_at(position, target) -> jax.Array:
    """Camera-to-world ``[..., 4, 4]`` at ``position`` looking at ``target`` with no roll."""
    position = jnp.asarray(position, jnp.float32)
    elev, azim = angles_from_direction(jnp.asarray(target, jnp.float32) - position)
    return c2w_from_angles(position, elev, azim)


def angles_from_c2w(c2w) -> tuple[jax.Array, jax.Array]:
    """(elevation_deg, azimuth_deg) of the viewing direction of a pose ``[..., 4, 4]``."""
    return angles_from_direction(jnp.asarray(c2w)[..., :3, 2])


def invert_c2w(c2w) -> jax.Array:
    """World-to-camera ``[..., 4, 4]`` of a rigid pose (no general matrix inverse)."""
    c2w = jnp.asarray(c2w, jnp.float32)
    rot_t = jnp.swapaxes(c2w[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ij,...j->...i", rot_t, c2w[..., :3, 3])
    top = jnp.concatenate([rot_t, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32), c2w.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


# ----------------------------------------------------------------------------------------- projection


def world_to_camera(c2w, points) -> jax.Array:
    """Points ``[..., 3]`` from world to camera frame of the single pose ``c2w: [4, 4]``."""
    return jnp.stack(_camera_xyz(c2w, points), axis=-1)


def _camera_xyz(c2w, points) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera-frame x, y, z ``[...]`` of world points ``[..., 3]``: ``R^T (p - t)`` written out per
    component (an ``[N, 3] @ [3, 3]`` matmul ran far slower on a CPU: its minor axis of 3 does not
    vectorise)."""
    c2w = jnp.asarray(c2w, jnp.float32)
    rot, t = c2w[:3, :3], c2w[:3, 3]
    p = jnp.asarray(points, jnp.float32)
    d = [p[..., k] - t[k] for k in range(3)]
    return tuple(d[0] * rot[0, j] + d[1] * rot[1, j] + d[2] * rot[2, j] for j in range(3))


def camera_to_world(c2w, points_cam) -> jax.Array:
    """Points ``[..., 3]`` from camera frame of ``c2w: [4, 4]`` to the world."""
    c2w = jnp.asarray(c2w, jnp.float32)
    return jnp.asarray(points_cam, jnp.float32) @ c2w[:3, :3].T + c2w[:3, 3]


def project(cam: Camera, points_cam) -> tuple[jax.Array, jax.Array]:
    """Camera-frame points ``[..., 3]`` -> (image coordinates ``uv: [..., 2]``, z-depth ``[...]``).

    No clipping: points behind the camera (z <= 0) give meaningless uv; callers mask on z. A tiny guard
    keeps z = 0 from producing inf.
    """
    p = jnp.asarray(points_cam, jnp.float32)
    u, v = _project_xyz(cam, p[..., 0], p[..., 1], p[..., 2])
    return jnp.stack([u, v], axis=-1), p[..., 2]


def _project_xyz(cam: Camera, x, y, z) -> tuple[jax.Array, jax.Array]:
    """`project` of camera-frame components: image coordinates (u, v)."""
    zs = jnp.where(jnp.abs(z) < 1e-12, 1e-12, z)
    return cam.fx * x / zs + cam.cx, cam.fy * y / zs + cam.cy


def nearest_pixel(cam: Camera, c2w, points, near: float = NEAR):
    """Each point's nearest pixel in the view ``c2w [4, 4]``: the pixel whose cell contains its projection.

    Returns (row ``[N]`` int32, col ``[N]`` int32, z ``[N]`` camera z-depth, inside ``[N]`` bool). ``inside``:
    in front of the near plane (z > ``near``) and projecting into the image; row and col are clipped into
    the image, so they index a depth map safely whether or not the point is inside. The floor is taken of
    clipped coordinates, so the int32 cast never overflows for points far off-axis.
    """
    x, y, z = _camera_xyz(c2w, points)
    u, v = _project_xyz(cam, x, y, z)
    h, w = cam.height, cam.width
    col = jnp.floor(jnp.clip(u, -1.0, w)).astype(jnp.int32)
    row = jnp.floor(jnp.clip(v, -1.0, h)).astype(jnp.int32)
    inside = (z > near) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1), z, inside


def unproject(cam: Camera, uv, depth) -> jax.Array:
    """Image coordinates ``[..., 2]`` at z-depth ``[...]`` -> camera-frame points ``[..., 3]``."""
    uv = jnp.asarray(uv, jnp.float32)
    depth = jnp.asarray(depth, jnp.float32)
    x = (uv[..., 0] - cam.cx) / cam.fx * depth
    y = (uv[..., 1] - cam.cy) / cam.fy * depth
    return jnp.stack([x, y, depth], axis=-1)


def pixel_rays(cam: Camera, c2w) -> tuple[jax.Array, jax.Array]:
    """World rays through every pixel centre of pose ``c2w: [4, 4]``.

    Returns ``origins: [H, W, 3]`` and ``directions: [H, W, 3]``, the directions scaled so that one unit
    along them advances one unit of camera z-depth (they are not unit vectors).
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    dirs = cam.pixel_directions() @ c2w[:3, :3].T
    origins = jnp.broadcast_to(c2w[:3, 3], dirs.shape)
    return origins, dirs


def depth_to_points(cam: Camera, c2w, depth) -> tuple[jax.Array, jax.Array]:
    """Back-project a z-depth map ``[H, W]`` of pose ``c2w: [4, 4]`` to world points.

    Returns ``points: [H*W, 3]`` and ``valid: [H*W]`` (depth > 0); static shapes, invalid rows are the
    camera centre.
    """
    depth = jnp.asarray(depth, jnp.float32)
    pts_cam = cam.pixel_directions() * depth[..., None]
    pts = camera_to_world(c2w, pts_cam).reshape(-1, 3)
    return pts, (depth > 0).reshape(-1)
