"""Pinhole cameras in the OpenGL/Blender frame (looks down ``-z``, ``+y`` up).

``camera_to_world`` is the NeRF ``transform_matrix``. Image pixel ``(row, col)``
has its centre at ``(col + 0.5, row + 0.5)``; row 0 is the top of the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from invrender.scene.pixel_filter import BOX, PixelFilter


@dataclass
class Camera:
    """A pinhole camera.

    Attributes:
        camera_to_world: ``[4, 4]`` float64 array, OpenGL camera axes.
        width, height: image size in pixels.
        fl_x, fl_y: focal lengths in pixels.
        cx, cy: principal point in pixels (``width/2, height/2`` when centred).
        pixel_filter: the film's reconstruction filter the sensor's images are made with
            (:mod:`invrender.scene.pixel_filter`; Mitsuba's film belongs to its sensor).
    """

    camera_to_world: np.ndarray
    width: int
    height: int
    fl_x: float
    fl_y: float
    cx: float
    cy: float
    pixel_filter: PixelFilter = BOX

    @staticmethod
    def from_fov(camera_to_world, width: int, height: int, fov_x_deg: float) -> Camera:
        """A centred camera with horizontal field of view ``fov_x_deg`` (square pixels)."""
        f = 0.5 * width / math.tan(0.5 * math.radians(fov_x_deg))
        return Camera(np.asarray(camera_to_world, dtype=np.float64), int(width), int(height),
                      f, f, width / 2.0, height / 2.0)

    @property
    def position(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.width / self.fl_x))

    def world_to_camera(self) -> np.ndarray:
        """``[4, 4]`` inverse of ``camera_to_world``."""
        return np.linalg.inv(self.camera_to_world)

    def projection(self, near: float = 0.01, far: float = 100.0) -> np.ndarray:
        """``[4, 4]`` OpenGL projection (camera → clip), NDC ``y`` up.

        The rasterizer maps NDC ``y = +1`` to the top row of the image.
        """
        w, h = self.width, self.height
        return np.array([
            [2 * self.fl_x / w, 0, 1 - 2 * self.cx / w, 0],
            [0, 2 * self.fl_y / h, 2 * self.cy / h - 1, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ], dtype=np.float64)

    def world_to_clip(self, near: float = 0.01, far: float = 100.0) -> np.ndarray:
        """``[4, 4]`` projection @ world_to_camera."""
        return self.projection(near, far) @ self.world_to_camera()

    def scaled(self, factor: int) -> Camera:
        """The same camera with an image ``factor`` times larger in each axis."""
        return Camera(self.camera_to_world.copy(), self.width * factor, self.height * factor,
                      self.fl_x * factor, self.fl_y * factor, self.cx * factor,
                      self.cy * factor, self.pixel_filter)


def clip_range(nearest: float, farthest: float) -> tuple[float, float]:
    """``(near, far)`` for :meth:`Camera.projection` that keep everything at view depths
    ``[nearest, farthest]`` (along ``-z`` in camera space; what lies behind the camera,
    ``nearest < 0``, is clipped at ``near``), with a 1 % margin and ``near`` at least
    ``1e-5 far`` for the depth's precision. Set from the scene, never in absolute
    units, so a dataset in millimetres or in kilometres rasterizes as one in metres."""
    far = max(farthest, 0.0) * 1.01
    if not far > 0:  # nothing in front of the camera: any range clips it all
        return 1.0, 2.0
    return max(max(nearest, 0.0) * 0.99, 1e-5 * far), far


def points_clip_range(camera: Camera, points: np.ndarray) -> tuple[float, float]:
    """:func:`clip_range` of the view depths of world ``points [N, 3]`` in ``camera``:
    near and far planes that keep every point in view (none in view for no point)."""
    w2c = camera.world_to_camera()
    depth = -(np.asarray(points, dtype=np.float64).reshape(-1, 3) @ w2c[2, :3] + w2c[2, 3])
    return clip_range(float(depth.min(initial=np.inf)), float(depth.max(initial=-np.inf)))


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenGL camera-to-world ``[4, 4]`` at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking along up: pick another up
        right = np.cross(np.array([0.0, 0.0, -1.0]), back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, eye
    return m


def orbit_point(center, radius: float, azimuth: float, elevation: float) -> np.ndarray:
    """``[3]`` the point at ``radius`` from ``center`` in the direction of ``azimuth``
    (radians about ``+y``, 0 toward ``+z``, π/2 toward ``+x``) and ``elevation`` (radians
    above the ``xz`` plane)."""
    return np.asarray(center, dtype=np.float64) + radius * np.array(
        [math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
         math.cos(elevation) * math.cos(azimuth)])


def orbit_angles(offset) -> tuple[float, float, float]:
    """``(radius, azimuth, elevation)`` of ``offset [3]`` from an orbit's centre (the
    inverse of :func:`orbit_point`; radius 1 for a zero offset)."""
    offset = np.asarray(offset, dtype=np.float64)
    radius = float(np.linalg.norm(offset)) or 1.0
    return (radius, math.atan2(offset[0], offset[2]),
            math.asin(float(np.clip(offset[1] / radius, -1.0, 1.0))))


def orbit_cameras(count: int, radius: float, elevations_deg: list[float], width: int,
                  height: int, fov_x_deg: float, azimuth_offset_deg: float = 0.0,
                  target=(0.0, 0.0, 0.0)) -> list[Camera]:
    """``count`` cameras on a hemisphere around ``target`` (``+y`` up).

    Azimuths are spread by the golden angle so that any prefix covers the circle;
    elevations cycle through ``elevations_deg``.
    """
    cams = []
    golden = 180.0 * (3.0 - math.sqrt(5.0))
    for i in range(count):
        az = math.radians(azimuth_offset_deg + i * golden)
        el = math.radians(elevations_deg[i % len(elevations_deg)])
        eye = orbit_point(target, radius, az, el)
        cams.append(Camera.from_fov(look_at(eye, target), width, height, fov_x_deg))
    return cams


def pixel_rays(camera: Camera, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space ray origin ``[3]`` and unit directions ``[H, W, 3]`` through pixel centres."""
    j = torch.arange(camera.width, dtype=torch.float64) + 0.5
    i = torch.arange(camera.height, dtype=torch.float64) + 0.5
    ii, jj = torch.meshgrid(i, j, indexing="ij")
    d = torch.stack([(jj - camera.cx) / camera.fl_x, -(ii - camera.cy) / camera.fl_y,
                     -torch.ones_like(ii)], dim=-1)
    c2w = torch.as_tensor(camera.camera_to_world)
    d = torch.nn.functional.normalize(d @ c2w[:3, :3].T, dim=-1)
    return c2w[:3, 3].to(dtype), d.to(dtype)
