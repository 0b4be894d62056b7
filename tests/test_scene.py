"""Scene data: tangent frames, height → normal (sign conventions), normal encoding, and
mesh file round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.scene import Mesh, load_mesh, make_quad, normal_from_height
from invrender.scene.maps import decode_normal, encode_normal
from invrender.scene.mesh import save_obj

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


# --------------------------------------------------------------------------- height


def tangent_space_surface_normals(height: np.ndarray, scale: float, uv_scale) -> np.ndarray:
    """Geometric normals of the displaced surface, from its points alone: texel (i, j)
    sits at X = (j + ½)Δx, Y = −(i + ½)Δy (the map's +Y is up the image, toward
    decreasing v), Z = scale·h; normal = ∂P/∂X × ∂P/∂Y from exact differences of a
    linear field (so valid at the border too)."""
    H, W = height.shape
    dx, dy = uv_scale[0] / W, uv_scale[1] / H
    i, j = np.indices((H, W), dtype=float)
    P = np.stack([(j + 0.5) * dx, -(i + 0.5) * dy, scale * height], -1)
    # For a linear field one step anywhere is the whole story.
    dP_dX = (P[0, 1] - P[0, 0]) / dx
    dP_dY = (P[0, 0] - P[1, 0]) / dy  # one row up is +Y
    n = np.cross(dP_dX, dP_dY)
    return np.broadcast_to(n / np.linalg.norm(n), (H, W, 3))


@pytest.mark.parametrize("a,b", [(0.0, 0.03), (0.02, 0.0), (-0.015, 0.025)])
def test_linear_ramp_gives_the_analytic_normal_everywhere(a, b):
    H, W = 6, 9
    scale, uv_scale = 0.2, (2.0, 1.5)
    i, j = np.indices((H, W), dtype=float)
    height = 0.3 + a * j + b * i
    got = normal_from_height(torch.tensor(height)[..., None], scale, uv_scale).numpy()
    assert got.shape == (H, W, 3)
    # The closed form from the docstring: n ∝ (−s·a·W/|∂p/∂u|, +s·b·H/|∂p/∂v|, 1).
    closed = np.array([-scale * a * W / uv_scale[0], scale * b * H / uv_scale[1], 1.0])
    closed /= np.linalg.norm(closed)
    assert np.allclose(got, closed, atol=1e-12)  # including the border texels
    assert np.allclose(got, tangent_space_surface_normals(height, scale, uv_scale),
                       atol=1e-12)


def test_height_increasing_with_row_tilts_toward_plus_y():
    """Rows grow with v, +Y points toward decreasing v: a height that rises with the row
    index rises toward −Y, so the surface faces +Y."""
    i = torch.arange(8, dtype=torch.float64)[:, None].expand(8, 8)
    n = normal_from_height((0.05 * i)[..., None], 0.1, (2.0, 2.0))
    assert torch.all(n[..., 1] > 0.01) and torch.all(n[..., 0] == 0)
    j = torch.arange(8, dtype=torch.float64)[None, :].expand(8, 8)
    n = normal_from_height((0.05 * j)[..., None], 0.1, (2.0, 2.0))
    assert torch.all(n[..., 0] < -0.01)  # rising toward +X (along u) faces −X


def test_height_normal_on_the_quad_matches_the_displaced_surface():
    """Through the quad's TBN the tangent-space normal is the world normal of the quad
    displaced along +y by the height (points p + s·h·N at texel centres)."""
    q = make_quad(2.0)
    R = 8
    i, j = np.indices((R, R), dtype=float)
    height = 0.1 * i - 0.04 * j + 0.2
    s = 0.3
    nt = normal_from_height(torch.tensor(height)[..., None], s, q.uv_scale()).numpy()
    T, N = q.tangents[0, :3].double().numpy(), q.normals[0].double().numpy()
    B = q.tangents[0, 3].item() * np.cross(N, T)
    world = nt[..., 0:1] * T + nt[..., 1:2] * B + nt[..., 2:3] * N
    # Displaced points: u → x = 2u − 1, v → z = 2v − 1 at texel centres.
    x, z = 2 * (j + 0.5) / R - 1, 2 * (i + 0.5) / R - 1
    P = np.stack([x, s * height, z], -1)
    d_u = P[:, 1:] - P[:, :-1]  # along +u (columns)
    d_v = P[1:] - P[:-1]  # along +v (rows)
    n = np.cross(d_v[0, 0], d_u[0, 0])  # (∂p/∂v) × (∂p/∂u) faces +y on this quad
    n /= np.linalg.norm(n)
    assert n[1] > 0
    assert np.allclose(world, n, atol=1e-12)
    assert n[2] < 0  # rising toward +z (with the row index) tilts toward −z


def test_repeat_wrap_uses_the_opposite_border():
    H = W = 16
    j = np.arange(W, dtype=float)
    k = 2 * math.pi / W
    height = np.broadcast_to(0.5 + 0.25 * np.sin(k * j + 0.7), (H, W)).copy()
    s, uv_scale = 0.05, (1.0, 1.0)
    got = normal_from_height(torch.tensor(height)[..., None], s, uv_scale, wrap="repeat")
    dx = uv_scale[0] / W
    slope = s * 0.25 * np.cos(k * j + 0.7) * math.sin(k) / dx  # central difference, exact
    want = np.stack([-slope, np.zeros(W), np.ones(W)], -1)
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    assert np.allclose(got.numpy(), np.broadcast_to(want, (H, W, 3)), atol=1e-12)
    clamp = normal_from_height(torch.tensor(height)[..., None], s, uv_scale, wrap="clamp")
    assert not torch.allclose(clamp[:, 0], got[:, 0])  # the border differs ...
    assert torch.allclose(clamp[:, 1:-1], got[:, 1:-1])  # ... the interior does not


def test_normal_from_height_bad_inputs():
    with pytest.raises(ValueError, match="height"):
        normal_from_height(torch.rand(2, 4, 4, 1), 0.1, (1.0, 1.0))
    with pytest.raises(ValueError, match="wrap"):
        normal_from_height(torch.rand(4, 4, 1), 0.1, (1.0, 1.0), wrap="mirror")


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
