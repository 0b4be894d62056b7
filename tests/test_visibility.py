"""Which meshes can shadow themselves (render/visibility.can_self_shadow): the answer
is the same whether every vertex is tested or only the convex hull's."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from invrender.render import visibility
from invrender.render.visibility import can_self_shadow
from invrender.scene.mesh import Mesh, make_quad
from tests.meshes import cylinder_point, grid_mesh, sphere_point


def torus_point(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    phi, theta = 2 * math.pi * u, 2 * math.pi * v
    r = 0.6 + 0.25 * np.cos(theta)
    return np.stack([r * np.cos(phi), 0.25 * np.sin(theta), r * np.sin(phi)], -1)


def folded_quads() -> Mesh:
    """Two quads meeting at a concave 90° fold (a valley), faces up."""
    pos = [[-1, 1, 0], [0, 0, 0], [0, 0, 1], [-1, 1, 1], [1, 1, 0], [1, 1, 1]]
    uv = [[0, 0], [0.5, 0], [0.5, 1], [0, 1], [1, 0], [1, 1]]
    faces = [[0, 2, 1], [0, 3, 2], [1, 2, 5], [1, 5, 4]]
    return Mesh.from_arrays(pos, faces, uv)


MESHES = {
    "quad": (make_quad, False),
    "sphere": (lambda: grid_mesh(sphere_point, 32, 16), False),
    "open cylinder": (lambda: grid_mesh(cylinder_point, 32, 4), False),  # convex, faces out
    "torus": (lambda: grid_mesh(torus_point, 32, 16), True),
    "valley": (folded_quads, True),
}


@pytest.mark.parametrize("name", list(MESHES))
@pytest.mark.parametrize("hull", [False, True], ids=["every vertex", "hull"])
def test_can_self_shadow(name, hull, monkeypatch):
    make, expected = MESHES[name]
    monkeypatch.setattr(visibility, "_HULL_ABOVE", 0 if hull else 1 << 62)
    assert can_self_shadow(make()) is expected


def test_a_small_mesh_needs_no_convex_hull():
    """Below the pair count where the hull pays, scipy is not consulted."""
    code = ("import sys; from invrender.render.visibility import can_self_shadow; "
            "from invrender.scene.mesh import make_quad; "
            "assert not can_self_shadow(make_quad()); "
            "assert 'scipy.spatial' not in sys.modules, 'scipy.spatial imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
