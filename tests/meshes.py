"""Analytic test meshes with uv: a UV sphere and an open cylinder, each with the exact
surface point as a function of (u, v), so tests can displace the true surface."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from invrender.scene.mesh import Mesh

Surface = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sphere_point(u: np.ndarray, v: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """``[..., 3]``: ``u`` the longitude (2π u, toward +z from +x), ``v`` the colatitude
    (π v, from +y down), so ``v`` grows downward in the image as in our uv."""
    phi, theta = 2 * math.pi * u, math.pi * v
    return radius * np.stack([np.sin(theta) * np.cos(phi), np.cos(theta),
                              np.sin(theta) * np.sin(phi)], -1)


def cylinder_point(u: np.ndarray, v: np.ndarray, radius: float = 0.5,
                   height: float = 2.0) -> np.ndarray:
    phi = 2 * math.pi * u
    return np.stack([radius * np.cos(phi), height * (0.5 - v), radius * np.sin(phi)], -1)


def grid_mesh(point: Surface, nu: int, nv: int, v_range=(0.0, 1.0)) -> Mesh:
    """A (nu × nv)-quad grid over ``u ∈ [0, 1]``, ``v ∈ v_range`` (seam vertices
    duplicated), faces counter-clockwise seen from outside, normals from the grid."""
    u = np.linspace(0.0, 1.0, nu + 1)
    v = np.linspace(v_range[0], v_range[1], nv + 1)
    uu, vv = np.meshgrid(u, v, indexing="xy")  # [nv+1, nu+1]
    pos = point(uu, vv).reshape(-1, 3)
    faces = []
    for i in range(nv):
        for j in range(nu):
            a, b = i * (nu + 1) + j, i * (nu + 1) + j + 1
            c, d = (i + 1) * (nu + 1) + j + 1, (i + 1) * (nu + 1) + j
            faces += [[a, b, c], [a, c, d]]
    faces = np.array(faces)
    p0, p1, p2 = pos[faces[:, 0]], pos[faces[:, 1]], pos[faces[:, 2]]
    centre = pos.mean(0)
    if np.mean(np.sum(np.cross(p1 - p0, p2 - p0) * (p0 - centre), -1)) < 0:
        faces = faces[:, [0, 2, 1]]
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    return Mesh.from_arrays(pos, faces, uv)
