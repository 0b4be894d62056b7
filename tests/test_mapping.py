"""``invrender.mapping``: the tangent frame, the per-texel surface metric of a uv layout,
height → normal (sign conventions, borders, charts, curved meshes against the truly
displaced surface, float64 gradcheck) and the techniques' PyTorch twins."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from invrender.mapping.frame import perturb_normal, surface_frame, to_tangent
from invrender.mapping.height import height_slopes, normal_from_height
from invrender.mapping.metric import affine_metric, texel_metric, vertex_uv_metric
from invrender.mapping.techniques import TECHNIQUES, SurfaceQuery, get_technique, parallax_uv
from invrender.ops.metrics import angular_error_deg
from invrender.scene import Mesh, make_quad
from tests.meshes import cylinder_point, grid_mesh, sphere_point


def affine(uv_scale, shape):
    """The metric of an axis-aligned affine layout at a map of ``shape[:2]``."""
    return affine_metric(uv_scale, tuple(shape[:2]), dtype=torch.float64)


# --------------------------------------------------------------------------- height (affine)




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
    got = normal_from_height(torch.tensor(height)[..., None], scale,
                             affine(uv_scale, height.shape)).numpy()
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
    n = normal_from_height((0.05 * i)[..., None], 0.1, affine((2.0, 2.0), (8, 8)))
    assert torch.all(n[..., 1] > 0.01) and torch.all(n[..., 0] == 0)
    j = torch.arange(8, dtype=torch.float64)[None, :].expand(8, 8)
    n = normal_from_height((0.05 * j)[..., None], 0.1, affine((2.0, 2.0), (8, 8)))
    assert torch.all(n[..., 0] < -0.01)  # rising toward +X (along u) faces −X


def test_height_normal_on_the_quad_matches_the_displaced_surface():
    """Through the quad's TBN the tangent-space normal is the world normal of the quad
    displaced along +y by the height (points p + s·h·N at texel centres)."""
    q = make_quad(2.0)
    R = 8
    i, j = np.indices((R, R), dtype=float)
    height = 0.1 * i - 0.04 * j + 0.2
    s = 0.3
    nt = normal_from_height(torch.tensor(height)[..., None], s,
                            affine(q.uv_scale(), height.shape)).numpy()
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
    got = normal_from_height(torch.tensor(height)[..., None], s, affine(uv_scale, height.shape),
                             wrap="repeat")
    dx = uv_scale[0] / W
    slope = s * 0.25 * np.cos(k * j + 0.7) * math.sin(k) / dx  # central difference, exact
    want = np.stack([-slope, np.zeros(W), np.ones(W)], -1)
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    assert np.allclose(got.numpy(), np.broadcast_to(want, (H, W, 3)), atol=1e-12)
    clamp = normal_from_height(torch.tensor(height)[..., None], s,
                               affine(uv_scale, height.shape), wrap="clamp")
    assert not torch.allclose(clamp[:, 0], got[:, 0])  # the border differs ...
    assert torch.allclose(clamp[:, 1:-1], got[:, 1:-1])  # ... the interior does not


def test_normal_from_height_bad_inputs():
    with pytest.raises(ValueError, match="height"):
        normal_from_height(torch.rand(2, 4, 4, 1), 0.1, affine((1.0, 1.0), (4, 4)))
    with pytest.raises(ValueError, match="wrap"):
        normal_from_height(torch.rand(4, 4, 1), 0.1, affine((1.0, 1.0), (4, 4)), wrap="mirror")
    with pytest.raises(ValueError, match="metric"):
        normal_from_height(torch.rand(4, 4, 1), 0.1, affine((1.0, 1.0), (5, 4)))




# --------------------------------------------------------------------------- metric


def displaced_tangent_normals(point, normal_of, height_fn, s: float, u: np.ndarray,
                              v: np.ndarray, mesh_sign: float = 1.0) -> np.ndarray:
    """Tangent-space normals ``[..., 3]`` of the surface ``p + s·h·N`` at ``(u, v)``,
    from central differences of the exact displaced points, in the base surface's frame
    ``T = ∂p/∂u``, ``B`` toward decreasing ``v``, ``N`` outward."""
    e = 1e-5

    def disp(uu, vv):
        return point(uu, vv) + s * height_fn(uu, vv)[..., None] * normal_of(uu, vv)

    du = (disp(u + e, v) - disp(u - e, v)) / (2 * e)
    dv = (disp(u, v + e) - disp(u, v - e)) / (2 * e)
    n = np.cross(du, dv) * mesh_sign
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    pu = (point(u + e, v) - point(u - e, v)) / (2 * e)
    pv = (point(u, v + e) - point(u, v - e)) / (2 * e)
    N = normal_of(u, v)
    T = pu - N * np.sum(pu * N, -1, keepdims=True)
    T /= np.linalg.norm(T, axis=-1, keepdims=True)
    B = np.cross(N, T)
    B *= np.sign(np.sum(B * -pv, -1, keepdims=True))  # toward decreasing v
    return np.stack([np.sum(n * T, -1), np.sum(n * B, -1), np.sum(n * N, -1)], -1)


def _height(u, v):
    return 0.5 + 0.5 * np.sin(2 * np.pi * 3 * u) * np.sin(2 * np.pi * 2 * v)


@pytest.mark.parametrize("surface", ["sphere", "cylinder"])
def test_per_texel_metric_matches_the_truly_displaced_surface(surface):
    """On a UV sphere |∂p/∂u| shrinks with the latitude; on a cylinder it is constant
    (and the surface curves along u). The normal map from the height with each texel's own
    metric matches the normals of the displaced surface; one global uv_scale (the
    area-weighted mean) does not where the metric departs from the mean."""
    if surface == "sphere":
        mesh = grid_mesh(sphere_point, 96, 48)
        point, normal_of = sphere_point, sphere_point
    else:
        mesh = grid_mesh(cylinder_point, 96, 16)
        point = cylinder_point

        def normal_of(u, v):
            p = cylinder_point(u, v)
            return np.stack([p[..., 0], 0 * p[..., 1], p[..., 2]], -1) / 0.5
    R, s = 64, 0.05
    t = (np.arange(R) + 0.5) / R
    u, v = np.meshgrid(t, t, indexing="xy")
    h = torch.tensor(_height(u, v), dtype=torch.float64)[..., None]
    metric = texel_metric(mesh, (R, R)).to(dtype=torch.float64)
    assert bool(metric.covered[1:-1].all())  # (the pole rows' triangles are degenerate)
    got = normal_from_height(h, s, metric)
    want = torch.tensor(displaced_tangent_normals(point, normal_of, _height, s, u, v))
    flat = normal_from_height(h, s, affine(mesh.uv_scale(), (R, R)))
    rows = slice(7, R - 7) if surface == "sphere" else slice(0, R)  # 20°–160° latitude
    cols = slice(1, R - 1)  # the seam columns use one-sided differences
    err = angular_error_deg(got[rows, cols], want[rows, cols])
    err_flat = angular_error_deg(flat[rows, cols], want[rows, cols])
    assert float(err.mean()) < 0.3 and float(err.max()) < 1.5, (float(err.mean()),
                                                                 float(err.max()))
    if surface == "sphere":  # the cylinder's layout is affine: both rules agree there
        assert float(err_flat.mean()) > 3 * float(err.mean())


def test_metric_of_a_skewed_affine_layout_is_exact():
    """A plane with uv sheared and scaled: slopes from P^T (∂h/∂u, ∂h/∂v) equal the
    displaced plane's, for a height linear in the surface coordinates."""
    pos = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 1], [0, 0, 1]], float)
    a = np.array([[0.8 / 2, -0.1 / 1], [0.2 / 2, 0.6 / 1]])  # uv = a @ (x, z) + c
    c = np.array([0.1, 0.1])
    uv = pos[:, [0, 2]] @ a.T + c
    mesh = Mesh.from_arrays(pos, [[0, 2, 1], [0, 3, 2]], uv, normals=[[0, 1, 0]] * 4)
    R = 32
    metric = texel_metric(mesh, (R, R)).to(dtype=torch.float64)
    # height linear in the world position: h = g · (x, z)
    g = np.array([0.3, -0.5])
    t = (np.arange(R) + 0.5) / R
    uu, vv = np.meshgrid(t, t, indexing="xy")
    xz = np.linalg.solve(a, np.stack([uu - c[0], vv - c[1]], -1)[..., None])[..., 0]
    h = torch.tensor(xz @ g)[..., None]
    d_x, d_y = height_slopes(h, 1.0, metric)
    T = mesh.tangents[0, :3].double().numpy()
    B = mesh.tangents[0, 3].item() * np.cross(mesh.normals[0].double().numpy(), T)
    grad = np.array([g[0], 0.0, g[1]])
    inside = metric.covered
    assert torch.allclose(d_x[inside], torch.tensor(grad @ T, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(d_y[inside], torch.tensor(grad @ B, dtype=torch.float64), atol=1e-9)


def test_differences_do_not_cross_charts():
    """Two charts side by side in uv, far apart on the surface: the slope at a chart's
    edge is one-sided (it does not see the other chart's heights)."""
    left = make_quad(2.0)
    pos = torch.cat([left.positions, left.positions + torch.tensor([5.0, 0.0, 0.0])])
    uv_l = left.uvs * torch.tensor([0.5, 1.0])
    uv = torch.cat([uv_l, uv_l + torch.tensor([0.5, 0.0])])
    faces = torch.cat([left.faces, left.faces + 4])
    mesh = Mesh.from_arrays(pos.numpy(), faces.numpy(), uv.numpy())
    R = 16
    metric = texel_metric(mesh, (R, R))
    assert metric.chart[:, : R // 2].unique().numel() == 1
    assert bool((metric.chart[:, : R // 2] != metric.chart[:, R // 2:]).all())
    h = torch.zeros(R, R, 1, dtype=torch.float64)
    h[:, R // 2:] = 1.0  # a step exactly at the chart border
    d_x, _ = height_slopes(h, 0.1, metric.to(dtype=torch.float64))
    assert torch.allclose(d_x, torch.zeros_like(d_x))


def test_normal_from_height_gradcheck_float64():
    mesh = grid_mesh(sphere_point, 12, 8)
    metric = texel_metric(mesh, (6, 6)).to(dtype=torch.float64)
    h = torch.rand(6, 6, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: normal_from_height(x, 0.3, metric), (h,))
    assert torch.autograd.gradcheck(
        lambda x: normal_from_height(x, 0.3, affine((1.0, 2.0), (6, 6)), wrap="repeat"), (h,))


def test_vertex_metric_interpolates_the_texel_metric():
    mesh = grid_mesh(sphere_point, 48, 24)
    p = vertex_uv_metric(mesh).reshape(-1, 2, 2).double()
    # at the equator: Δu = a / (2π r), Δv = -b / (π r)  (B toward decreasing v)
    uv = mesh.uvs.double()
    eq = (uv[:, 1] - 0.5).abs() < 1e-6
    want = torch.tensor([[1 / (2 * math.pi), 0.0], [0.0, -1 / math.pi]], dtype=torch.float64)
    assert torch.allclose(p[eq], want.expand_as(p[eq]), atol=2e-3)


# --------------------------------------------------------------------------- frame + techniques


def test_frame_and_normal_mapping_round_trip():
    g = torch.Generator().manual_seed(0)
    n = torch.randn(50, 3, generator=g)
    t = torch.cat([torch.randn(50, 3, generator=g), torch.sign(torch.randn(50, 1, generator=g))], 1)
    fr = surface_frame(n, t)
    assert torch.allclose((fr.normal * fr.tangent).sum(-1), torch.zeros(50), atol=1e-6)
    nt = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=-1)
    world = perturb_normal(fr, nt)
    assert torch.allclose(to_tangent(fr, world), nt, atol=1e-5)
    assert torch.allclose(perturb_normal(fr, torch.tensor([0.0, 0.0, 1.0]).expand(50, 3)),
                          fr.normal, atol=1e-6)


def test_technique_registry_and_parallax_twin():
    assert {"none", "normal", "parallax"} <= set(TECHNIQUES)
    assert get_technique("parallax").needs_height
    with pytest.raises(Exception, match="parallax"):
        get_technique("bogus")
    q = make_quad(2.0)
    fr = surface_frame(q.normals[:1].double().expand(5, 3), q.tangents[:1].double().expand(5, 4))
    view = torch.nn.functional.normalize(torch.tensor([[0.3, 1.0, 0.2]],
                                                      dtype=torch.float64).expand(5, 3), dim=-1)
    uv = torch.rand(5, 2, dtype=torch.float64)
    p = affine(q.uv_scale(), (1, 1)).uv_per_world[0, 0].expand(5, 2, 2)

    def height(x):
        return 0.5 + 0.1 * x[:, :1]

    query = SurfaceQuery(uv, fr, view, lambda x: torch.tensor([[0.0, 0.0, 1.0]]).expand(len(x), 3),
                         height, p, height_scale=0.04, parallax_bias=0.01)
    v_ts = to_tangent(fr, view)
    hn = 0.04 * height(uv) - 0.01
    # the lecture notes' rule: du = offset.x / |dp/du|, dv = -offset.y / |dp/dv|
    want = uv + torch.cat([hn * v_ts[:, :1] / 2.0, -hn * v_ts[:, 1:2] / 2.0], 1)
    assert torch.allclose(parallax_uv(query), want, atol=1e-12)
    hit = TECHNIQUES["parallax"].surface(query)
    got_uv, got_n = hit.uv, hit.normal
    assert torch.allclose(got_uv, want) and torch.allclose(got_n, fr.normal.to(got_n.dtype))
