"""Scene data: tangent frames, normal encoding, and mesh file round trips (the height →
normal rule is tested in test_mapping.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.scene import Mesh, load_mesh, make_quad
from invrender.scene.maps import decode_normal, encode_normal
from invrender.scene.mesh import corner_normals, save_obj, vertex_normals

# --------------------------------------------------------------------------- tangents


def test_make_quad_frame():
    q = make_quad(2.0)
    assert torch.allclose(q.tangents, torch.tensor([[1.0, 0.0, 0.0, 1.0]]).expand(4, 4))
    assert torch.allclose(q.normals, torch.tensor([[0.0, 1.0, 0.0]]).expand(4, 3))
    # Bitangent w·N×T is the map's +Y: toward decreasing v, i.e. −z on this quad.
    b = q.tangents[:, 3:] * torch.linalg.cross(q.normals, q.tangents[:, :3])
    assert torch.allclose(b, torch.tensor([[0.0, 0.0, -1.0]]).expand(4, 3))
    assert q.uv_scale() == pytest.approx((2.0, 2.0))
    assert make_quad(3.0).uv_scale() == pytest.approx((3.0, 3.0))


# --------------------------------------------------------------------------- normals


def _angle_weighted_reference(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals face by face and corner by corner, the corner's angle from acos."""
    n = np.zeros_like(p)
    for f in faces:
        fn = np.cross(p[f[1]] - p[f[0]], p[f[2]] - p[f[0]])
        if np.linalg.norm(fn) == 0:
            continue
        for k in range(3):
            a, b = p[f[(k + 1) % 3]] - p[f[k]], p[f[(k + 2) % 3]] - p[f[k]]
            cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
            n[f[k]] += np.arccos(np.clip(cos, -1, 1)) * fn / np.linalg.norm(fn)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_vertex_normals_weigh_faces_by_their_corner_angles():
    rng = np.random.default_rng(3)
    p = rng.standard_normal((30, 3))
    faces = np.array([rng.choice(30, 3, replace=False) for _ in range(60)])
    got = vertex_normals(torch.from_numpy(p), torch.from_numpy(faces)).numpy()
    used = np.unique(faces)
    np.testing.assert_allclose(got[used], _angle_weighted_reference(p, faces)[used],
                               atol=1e-9)
    # a fan of one wide and two thin triangles: area weighting would lean to the wide one
    fan = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.8], [-1, 0.05, 0], [-1, -0.05, 0.3]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    np.testing.assert_allclose(vertex_normals(torch.from_numpy(fan), torch.from_numpy(tris))[0],
                               _angle_weighted_reference(fan, tris)[0], atol=1e-9)


def test_vertex_normals_of_degenerate_faces_stay_finite_with_their_gradients():
    """A face with a zero-length edge and a collinear one add nothing; values and
    gradients stay finite, and a vertex on degenerate faces only gets +y."""
    p = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [2, 0, 0], [5, 5, 5]],
                     dtype=torch.float64, requires_grad=True)
    faces = torch.tensor([[0, 1, 2], [0, 3, 1], [0, 1, 4], [5, 5, 5]])
    n = vertex_normals(p, faces)
    assert torch.isfinite(n).all()
    assert torch.allclose(n[:3], torch.tensor([[0.0, 0, 1]], dtype=torch.float64).expand(3, 3))
    assert torch.equal(n[5], torch.tensor([0.0, 1, 0], dtype=torch.float64))
    (g,) = torch.autograd.grad((n * torch.randn_like(n)).sum(), p)
    assert torch.isfinite(g).all()
    assert torch.isfinite(torch.autograd.grad(corner_normals(p, faces).sum(), p)[0]).all()


def test_vertex_normals_gradcheck():
    rng = np.random.default_rng(4)
    p = torch.tensor(rng.standard_normal((8, 3)), requires_grad=True)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 5, 6], [1, 6, 7]])
    assert torch.autograd.gradcheck(lambda x: vertex_normals(x, faces), (p,))


def rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def quad_with_uv(uvs, rot=None, offset=(0.0, 0.0, 0.0)) -> Mesh:
    rot = np.eye(3) if rot is None else rot
    pos = np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], float) @ rot.T + offset
    return Mesh.from_arrays(pos, [[0, 2, 1], [0, 3, 2]], uvs)


def test_tangent_follows_dpdu_and_sign_flips_with_mirrored_uv():
    rot = rotation(3)
    normal = rot @ np.array([0.0, 1.0, 0.0])
    plain = quad_with_uv([[0, 0], [1, 0], [1, 1], [0, 1]], rot)
    mirrored = quad_with_uv([[1, 0], [0, 0], [0, 1], [1, 1]], rot)  # u runs along −x
    for mesh, tangent, w in ((plain, rot[:, 0], 1.0), (mirrored, -rot[:, 0], -1.0)):
        t = mesh.tangents.double()
        assert torch.allclose(mesh.normals.double(), torch.tensor(normal).expand(4, 3),
                              atol=1e-6)
        assert torch.allclose(t[:, :3], torch.tensor(tangent).expand(4, 3), atol=1e-6)
        assert torch.all(t[:, 3] == w)
        # In both cases w·N×T points toward decreasing v: −∂p/∂v = −(rot @ +z).
        b = t[:, 3:] * torch.linalg.cross(mesh.normals.double(), t[:, :3])
        assert torch.allclose(b, torch.tensor(-rot[:, 2]).expand(4, 3), atol=1e-6)


def test_half_mirrored_mesh_has_both_signs():
    """Two quads side by side, the right one with its uv mirrored in u (a symmetric
    unwrap): per-vertex signs follow their own faces."""
    left = quad_with_uv([[0, 0], [0.5, 0], [0.5, 1], [0, 1]], offset=(-1.0, 0.0, 0.0))
    right = quad_with_uv([[0.5, 0], [0, 0], [0, 1], [0.5, 1]], offset=(1.0, 0.0, 0.0))
    pos = torch.cat([left.positions, right.positions])
    faces = torch.cat([left.faces, right.faces + 4])
    mesh = Mesh.from_arrays(pos.numpy(), faces.numpy(), torch.cat([left.uvs, right.uvs]).numpy())
    assert torch.equal(mesh.tangents[:, 3], torch.tensor([1.0] * 4 + [-1.0] * 4))
    assert torch.allclose(mesh.tangents[:4, 0], torch.ones(4))
    assert torch.allclose(mesh.tangents[4:, 0], -torch.ones(4))


# --------------------------------------------------------------------------- encoding


def test_encode_decode_round_trip():
    g = torch.Generator().manual_seed(0)
    n = torch.randn(500, 3, generator=g, dtype=torch.float64)
    n[:, 2] = n[:, 2].abs()
    n = n / n.norm(dim=-1, keepdim=True)
    enc = encode_normal(n)
    assert enc.min() >= 0 and enc.max() <= 1
    assert torch.allclose(encode_normal(torch.tensor([0.0, 0.0, 1.0])),
                          torch.tensor([0.5, 0.5, 1.0]))
    assert torch.allclose(decode_normal(enc), n, atol=1e-12)
    # Quantised (8-bit) storage still decodes to unit vectors close to the original.
    q = torch.round(enc * 255) / 255
    dec = decode_normal(q)
    assert torch.allclose(dec.norm(dim=-1), torch.ones(500, dtype=torch.float64))
    assert (dec - n).norm(dim=-1).max() < 0.02


# --------------------------------------------------------------------------- files


def wavy_grid(n: int = 4) -> Mesh:
    xs = np.linspace(-1.0, 1.0, n)
    zz, xx = np.meshgrid(xs, xs, indexing="ij")
    pos = np.stack([xx, 0.2 * np.sin(xx), zz], -1).reshape(-1, 3)
    # An affine uv that is not symmetric under v → 1 − v (a missed or doubled flip shows).
    uv = np.stack([0.1 + 0.35 * (xx + 1), 0.05 + 0.3 * (zz + 1)], -1).reshape(-1, 2)
    nrm = np.stack([-0.2 * np.cos(xx), np.ones_like(xx), np.zeros_like(xx)], -1).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j
            faces += [[a, c, b], [a, d, c]]
    return Mesh.from_arrays(pos, faces, uv, nrm)


def test_save_obj_load_mesh_round_trip(tmp_path):
    mesh = wavy_grid()
    path = tmp_path / "grid.obj"
    save_obj(mesh, path)
    text = path.read_text().splitlines()
    vt = [list(map(float, line.split()[1:])) for line in text if line.startswith("vt ")]
    assert len(vt) == len(mesh.uvs)
    # The file stores v up (OBJ): vt = (u, 1 − v).
    assert np.allclose(vt, np.stack([mesh.uvs[:, 0], 1 - mesh.uvs[:, 1]], -1), atol=1e-7)
    back = load_mesh(path)
    assert torch.equal(back.faces, mesh.faces)
    assert torch.allclose(back.positions, mesh.positions, atol=1e-6)
    assert torch.allclose(back.uvs, mesh.uvs, atol=1e-6)  # v down again
    # The file's normals, not recomputed face normals (these differ on the wavy grid).
    assert torch.allclose(back.normals, mesh.normals, atol=1e-6)
    assert not torch.allclose(back.normals, Mesh.from_arrays(
        mesh.positions.numpy(), mesh.faces.numpy(), mesh.uvs.numpy()).normals, atol=1e-3)
    assert torch.allclose(back.tangents, mesh.tangents, atol=1e-5)


def test_load_mesh_without_uv_is_a_one_line_error(tmp_path):
    path = tmp_path / "no_uv.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvn 0 0 1\n"
                    "f 1//1 2//1 3//1\nf 2//1 4//1 3//1\n")
    with pytest.raises(InvrenderError) as err:
        load_mesh(path)
    msg = str(err.value)
    assert "\n" not in msg and "texture coordinates" in msg and "no_uv.obj" in msg


def test_load_mesh_missing_file(tmp_path):
    with pytest.raises(InvrenderError, match="not found"):
        load_mesh(tmp_path / "absent.obj")
