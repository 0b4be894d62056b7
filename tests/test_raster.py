"""``rasterize`` / ``interpolate`` against the per-pixel loop reference and against
properties that need no reference (exact single coverage of tilings and closed meshes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import Delaunay

from invrender.ops import raster
from invrender.ops.raster import Rasterization, interpolate, rasterize
from invrender.scene import Camera, look_at
from invrender.scene.camera import pixel_rays
from tests.reference.raster_reference import rasterize_reference


def clip_from_screen(sx, sy, z_ndc, w, height: int, width: int) -> torch.Tensor:
    """Clip coordinates ``[V, 4]`` (float64) of screen positions (pixels, y down), NDC
    depth and clip ``w``."""
    sx, sy, z_ndc, w = (np.asarray(a, dtype=np.float64) for a in (sx, sy, z_ndc, w))
    ndc_x = sx / (0.5 * width) - 1.0
    ndc_y = 1.0 - sy / (0.5 * height)
    return torch.tensor(np.stack([ndc_x * w, ndc_y * w, z_ndc * w, w], -1))


def random_soup(seed: int, n_tris: int, height: int, width: int):
    """Overlapping triangles of a few pixels to a third of the image, random depths and
    perspective ``w``, random winding, plus a degenerate one and one behind the eye."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform([-2, -2], [width + 2, height + 2], (n_tris, 1, 2))
    radius = rng.uniform(2.0, 0.3 * max(height, width), (n_tris, 1)) * rng.uniform(
        0.6, 1.0, (n_tris, 3))
    turn = np.where(rng.random((n_tris, 1)) < 0.5, 1.0, -1.0)  # both windings
    angle = rng.uniform(0, 2 * np.pi, (n_tris, 1)) + turn * (
        np.arange(3) * 2 * np.pi / 3 + rng.uniform(-0.5, 0.5, (n_tris, 3)))
    xy = centre + radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    z = rng.uniform(-0.95, 0.95, (n_tris, 3))
    w = rng.uniform(0.4, 3.0, (n_tris, 3))
    xy[0, 2] = 0.5 * (xy[0, 0] + xy[0, 1])  # zero area
    # A vertex behind the eye (w < 0, outside the near plane z = −w, inside the far one as
    # any projection puts it): the triangle is clipped at the near plane.
    w[1, 1], z[1, 1] = -0.5, 1.6  # clip z = −0.8
    clip = clip_from_screen(xy[..., 0].ravel(), xy[..., 1].ravel(), z.ravel(), w.ravel(),
                            height, width)
    tris = torch.arange(3 * n_tris).view(n_tris, 3)
    return clip, tris


def assert_matches_reference(clip, tris, height, width, cull=False):
    rast = rasterize(clip[None], tris, (height, width), cull_backfaces=cull)
    ref_id, ref_bary, ref_depth = rasterize_reference(clip.numpy(), tris.numpy(), height,
                                                      width, cull_backfaces=cull)
    got_id = rast.tri_id[0].numpy()
    assert np.array_equal(got_id, ref_id), f"{int((got_id != ref_id).sum())} pixels differ"
    assert np.abs(rast.bary[0].detach().numpy() - ref_bary).max() <= 1e-6
    assert np.abs(rast.depth[0].detach().numpy() - ref_depth).max() <= 1e-6 * max(
        1.0, np.abs(ref_depth).max())
    return rast, ref_id


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("cull", [False, True])
def test_random_soup_matches_reference(seed, cull):
    H, W = 20, 28
    clip, tris = random_soup(seed, 30, H, W)
    _, ref_id = assert_matches_reference(clip, tris, H, W, cull)
    covered = ref_id >= 0
    assert covered.mean() > (0.2 if cull else 0.5)
    assert len(np.unique(ref_id[covered])) >= 8  # many triangles are visible
    # Overlaps were resolved by the depth test, not by drawing order alone: somewhere a
    # higher-index triangle is in front of a lower-index one that also covers the pixel.
    ids_alone = [rasterize(clip[None], tris[f:f + 1], (H, W), cull_backfaces=cull
                           ).tri_id[0].numpy() >= 0 for f in range(len(tris))]
    counts = np.sum(ids_alone, axis=0)
    assert (counts >= 2).sum() >= 10
    lower_hidden = [(ids_alone[f] & (ref_id > f)).any() for f in range(len(tris))]
    assert any(lower_hidden)


def grid_mesh(n: int, step: int, seed: int, size: int):
    """An ``n × n`` grid of ``step``-pixel cells with vertices at pixel centres (ties on
    every edge: horizontal, vertical and both diagonals) in a ``size²`` image, random
    windings and power-of-two ``w``. With a power-of-two ``size`` the screen positions
    are exact (exact ties); otherwise they are off by rounding (near-ties)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n + 1)
    gx, gy = np.meshgrid(0.5 + step * k, 0.5 + step * k)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
            pair = [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, b, d], [b, c, d]]
            for t in pair:
                faces.append(t if rng.random() < 0.5 else t[::-1])
    w = 2.0 ** rng.integers(-1, 2, gx.size)
    z = rng.uniform(-0.5, 0.5, gx.size)
    return clip_from_screen(gx.ravel(), gy.ravel(), z, w, size, size), torch.tensor(faces)


def coverage_counts(clip, tris, size):
    """How many triangles cover each pixel, each triangle rasterized alone."""
    counts = np.zeros((size, size), int)
    for f in range(len(tris)):
        counts += rasterize(clip[None], tris[f:f + 1], (size, size)).mask[0].numpy()
    return counts


@pytest.mark.parametrize("seed", [0, 1])
def test_grid_mesh_shared_edges_exact_tiling(seed):
    n, step, size = 4, 4, 32
    clip, tris = grid_mesh(n, step, seed, size)
    _, ref_id = assert_matches_reference(clip, tris, size, size)
    # Each triangle alone: every pixel whose centre lies in [0.5, 0.5 + n·step) in both
    # axes (top and left borders in, bottom and right out) is covered exactly once.
    counts = coverage_counts(clip, tris, size)
    want = np.zeros((size, size), int)
    want[: n * step, : n * step] = 1
    assert np.array_equal(counts, want)
    assert np.array_equal(ref_id >= 0, want == 1)


@pytest.mark.parametrize("seed", range(6))
def test_grid_mesh_watertight_under_rounding(seed):
    """Pixel centres on shared edges up to rounding (image size 18: screen positions
    are not exact): still no pixel missed or covered twice inside the grid."""
    n, step, size = 4, 4, 18
    clip, tris = grid_mesh(n, step, seed, size)
    counts = coverage_counts(clip, tris, size)
    inner = counts[1: n * step, 1: n * step]  # the outer border itself is a near-tie
    assert (inner == 1).all(), f"missed {(inner == 0).sum()}, double {(inner > 1).sum()}"
    assert counts.max() == 1
    full = rasterize(clip[None], tris, (size, size)).mask[0].numpy()
    assert full[1: n * step, 1: n * step].all()


def test_depth_ties_go_to_the_lower_index():
    H = W = 12
    # Two identical triangles at the same depth (NDC z = 0 exactly), listed twice.
    sx, sy = [1.0, 11.0, 2.0], [1.0, 3.0, 10.0]
    tri = clip_from_screen(sx, sy, [0.0] * 3, [1.0, 2.0, 0.5], H, W)
    clip = torch.cat([tri, tri])
    tris = torch.tensor([[3, 4, 5], [0, 1, 2]])
    rast, ref_id = assert_matches_reference(clip, tris, H, W)
    assert (ref_id[ref_id >= 0] == 0).all() and (ref_id >= 0).sum() > 10


@pytest.mark.parametrize("scene", ["soup", "grid", "grid near-ties"])
def test_native_coverage_equals_the_pytorch_spans(scene, monkeypatch):
    """The native extension's coverage loop (``raster_kernel.cpp``) and the PyTorch spans
    give the same buffers bit for bit, over several views at once."""
    if raster._coverage_kernel() is None:
        pytest.skip("the native extension is unavailable (no compiler)")
    if scene == "soup":
        H = W = 72
        tris = random_soup(0, 300, H, W)[1]
        clip = torch.stack([random_soup(seed, 300, H, W)[0] for seed in (7, 8, 9)])
    else:
        H = W = 64 if scene == "grid" else 61
        parts = [grid_mesh(12, 5, seed, H) for seed in (1, 2)]
        clip, tris = torch.stack([c for c, _ in parts]), parts[0][1]
    native = rasterize(clip, tris, (H, W))
    monkeypatch.setattr(raster, "_coverage_kernel", lambda: None)
    spans = rasterize(clip, tris, (H, W))
    assert int(native.mask.sum()) > H * W // 4
    assert torch.equal(native.tri_id, spans.tri_id)
    for name in ("bary", "depth", "bary_grad"):
        assert torch.equal(getattr(native, name), getattr(spans, name)), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_barycentrics_equal_the_differentiable_ones(dtype):
    """Without a gradient to the clip coordinates the barycentrics, depth and their
    screen derivatives come from the native loop: the same values as the PyTorch
    expressions that carry the gradient, bit for bit, in float32 and float64."""
    if raster._coverage_kernel() is None:
        pytest.skip("the native extension is unavailable (no compiler)")
    H, W = 50, 70  # not powers of two: the pixel-to-NDC factors round
    clip = torch.stack([random_soup(seed, 200, H, W)[0] for seed in (3, 4)]).to(dtype)
    tris = random_soup(3, 200, H, W)[1]
    native = rasterize(clip, tris, (H, W))
    traced = rasterize(clip.clone().requires_grad_(True), tris, (H, W))
    assert traced.bary.requires_grad and not native.bary.requires_grad
    for name in ("bary", "depth", "bary_grad"):
        assert torch.equal(getattr(native, name), getattr(traced, name).detach()), name


def closed_mesh_clip(mesh: trimesh.Trimesh, eye, size: int):
    cam = Camera.from_fov(look_at(eye), size, size, 40.0)
    v = np.concatenate([mesh.vertices, np.ones((len(mesh.vertices), 1))], 1)
    clip = torch.tensor(v @ cam.world_to_clip().T)
    return clip, torch.tensor(np.asarray(mesh.faces))


@pytest.mark.parametrize("name", ["icosphere", "box"])
def test_closed_mesh_covers_silhouette_exactly_once(name):
    mesh = (trimesh.creation.icosphere(subdivisions=1) if name == "icosphere"
            else trimesh.creation.box(extents=(1.2, 1.0, 1.4)))
    size = 40
    clip, tris = closed_mesh_clip(mesh, [1.9, 1.3, 2.7], size)
    ndc = (clip[:, :2] / clip[:, 3:]).numpy()
    screen = np.stack([(ndc[:, 0] + 1) * 0.5 * size, (1 - ndc[:, 1]) * 0.5 * size], 1)
    rows, cols = np.indices((size, size))
    centres = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], 1)
    inside = (Delaunay(screen).find_simplex(centres) >= 0).reshape(size, size)
    assert inside.sum() > 200

    front = np.zeros((size, size), int)
    every = np.zeros((size, size), int)
    for f in range(len(tris)):
        one = tris[f:f + 1]
        front += rasterize(clip[None], one, (size, size), cull_backfaces=True).mask[0].numpy()
        every += rasterize(clip[None], one, (size, size)).mask[0].numpy()
    assert np.array_equal(front, inside.astype(int)), "front faces: missed or double pixels"
    assert np.array_equal(every, 2 * inside.astype(int)), "front + back: not exactly twice"

    full = rasterize(clip[None], tris, (size, size))
    culled = rasterize(clip[None], tris, (size, size), cull_backfaces=True)
    assert np.array_equal(full.mask[0].numpy(), inside)
    # The visible surface is the front one (outward winding, counter-clockwise = front).
    assert torch.equal(full.tri_id, culled.tri_id)
    assert torch.allclose(full.depth, culled.depth)
    assert_matches_reference(clip, tris, size, size)
    assert_matches_reference(clip, tris, size, size, cull=True)


def test_cull_backfaces_keeps_counter_clockwise():
    H = W = 16
    ccw = clip_from_screen([2.0, 2.0, 14.0], [2.0, 14.0, 8.0], [0.1] * 3, [1.0] * 3, H, W)
    # screen (y down) order top → bottom → right is counter-clockwise with NDC y up
    a, b = (ccw[1, :2] - ccw[0, :2]).numpy(), (ccw[2, :2] - ccw[0, :2]).numpy()
    assert a[0] * b[1] - a[1] * b[0] > 0
    cw = ccw.flip(0)
    for clip, visible in ((ccw, True), (cw, False)):
        tris = torch.tensor([[0, 1, 2]])
        culled = rasterize(clip, tris, (H, W), cull_backfaces=True)
        plain = rasterize(clip, tris, (H, W))
        assert plain.mask.sum() > 30
        assert bool(culled.mask.any()) == visible
        if visible:
            assert torch.equal(culled.tri_id, plain.tri_id)


def test_batch_equals_single_views():
    H, W = 14, 18
    c0, tris = random_soup(5, 12, H, W)
    c1, _ = random_soup(6, 12, H, W)
    both = rasterize(torch.stack([c0, c1]), tris, (H, W))
    for b, c in enumerate((c0, c1)):
        one = rasterize(c[None], tris, (H, W))
        assert torch.equal(both.tri_id[b], one.tri_id[0])
        assert torch.equal(both.bary[b], one.bary[0])
    assert torch.equal(rasterize(c0, tris, (H, W)).tri_id, both.tri_id[:1])  # [V, 4] form
    assert not torch.equal(both.tri_id[0], both.tri_id[1])


def test_bad_shapes_raise_value_error():
    clip = torch.rand(1, 3, 4) + torch.tensor([0.0, 0.0, 0.0, 1.0])
    tris = torch.tensor([[0, 1, 2]])
    with pytest.raises(ValueError, match="clip_pos"):
        rasterize(torch.rand(1, 3, 3), tris, (4, 4))
    with pytest.raises(ValueError, match="clip_pos"):
        rasterize(torch.rand(1, 1, 3, 4), tris, (4, 4))
    with pytest.raises(ValueError, match="tris"):
        rasterize(clip, torch.tensor([[0, 1, 2, 0]]), (4, 4))
    with pytest.raises(ValueError, match="tris"):
        rasterize(clip, torch.tensor([0, 1, 2]), (4, 4))
    with pytest.raises(ValueError, match="outside"):
        rasterize(clip, torch.tensor([[0, 1, 3]]), (4, 4))
    with pytest.raises(ValueError, match="outside"):
        rasterize(clip, torch.tensor([[0, -1, 2]]), (4, 4))
    with pytest.raises(ValueError, match="resolution"):
        rasterize(clip, tris, (0, 4))
    rast = rasterize(clip, tris, (4, 4))
    with pytest.raises(ValueError, match="attr"):
        interpolate(torch.rand(2, 3, 2), rast, tris)  # batch 2 ≠ 1
    with pytest.raises(ValueError, match="attr"):
        interpolate(torch.rand(3), rast, tris)


def test_bary_gradients_match_finite_differences():
    H, W = 10, 12
    sx, sy = [1.3, 10.7, 4.1], [0.8, 3.9, 9.6]
    clip = clip_from_screen(sx, sy, [0.2, -0.3, 0.5], [1.3, 2.1, 0.7], H, W)
    tris = torch.tensor([[0, 1, 2]])
    rast = rasterize(clip[None], tris, (H, W))
    _, ref_bary, _ = rasterize_reference(clip.numpy(), tris.numpy(), H, W)
    b = np.concatenate([ref_bary, 1 - ref_bary.sum(-1, keepdims=True)], -1)
    well_inside = (rast.mask[0].numpy()) & (b.min(-1) > 0.08)
    pix = np.argwhere(well_inside)[:: max(1, well_inside.sum() // 4)][:4]
    assert len(pix) >= 3
    rows, cols = torch.tensor(pix[:, 0]), torch.tensor(pix[:, 1])

    def f(c):
        r = rasterize(c[None], tris, (H, W))
        return torch.cat([r.bary[0, rows, cols].reshape(-1), r.depth[0, rows, cols]])

    x = clip.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-7, rtol=1e-5)
    # And the gradient is not trivially zero.
    g = torch.autograd.grad(f(x)[0], x)[0]
    assert g.abs().max() > 1e-3


def test_interpolate_is_the_barycentric_combination():
    H, W = 16, 20
    clip, tris = random_soup(3, 15, H, W)
    rast = rasterize(clip[None], tris, (H, W))
    attr = torch.randn(clip.shape[0], 5, dtype=torch.float64)
    out = interpolate(attr, rast, tris)
    assert out.shape == (1, H, W, 5)
    tid = rast.tri_id[0]
    for i in range(H):
        for j in range(W):
            t = int(tid[i, j])
            if t < 0:
                assert torch.all(out[0, i, j] == 0)
                continue
            b0, b1 = rast.bary[0, i, j]
            v = tris[t]
            want = b0 * attr[v[0]] + b1 * attr[v[1]] + (1 - b0 - b1) * attr[v[2]]
            assert torch.allclose(out[0, i, j], want, atol=1e-12)
    assert (tid >= 0).sum() > 30
    # A batched attribute [B, V, C] gives the same.
    assert torch.equal(interpolate(attr[None], rast, tris), out)


def test_interpolated_position_lies_on_the_pixel_ray():
    """Perspective correctness without a reference: interpolating world positions and
    projecting them back lands on the pixel centre; the depth is the point's clip w."""
    cam = Camera.from_fov(look_at([0.7, 0.9, 2.4]), 24, 18, 60.0)
    pos = torch.tensor([[-1.5, -0.5, -1.2], [1.6, 0.2, -0.5], [-0.4, 0.9, 1.5]],
                       dtype=torch.float64)
    m = torch.tensor(cam.world_to_clip())
    clip = torch.cat([pos, torch.ones(3, 1, dtype=torch.float64)], 1) @ m.T
    tris = torch.tensor([[0, 1, 2]])
    rast = rasterize(clip[None], tris, (cam.height, cam.width))
    p = interpolate(pos, rast, tris)[0][rast.mask[0]]
    assert p.shape[0] > 40
    c = torch.cat([p, torch.ones(len(p), 1, dtype=torch.float64)], 1) @ m.T
    sx = (c[:, 0] / c[:, 3] + 1) * 0.5 * cam.width
    sy = (1 - c[:, 1] / c[:, 3]) * 0.5 * cam.height
    rows, cols = torch.nonzero(rast.mask[0], as_tuple=True)
    assert torch.allclose(sx, cols.double() + 0.5, atol=1e-9)
    assert torch.allclose(sy, rows.double() + 0.5, atol=1e-9)
    assert torch.allclose(rast.depth[0][rast.mask[0]], c[:, 3], rtol=1e-12)


# --------------------------------------------------------------------------- clipping


def _box_room(subdivisions: int = 1) -> trimesh.Trimesh:
    """A closed box, subdivided so that clipped triangles share clipped edges."""
    mesh = trimesh.creation.box(extents=(4.0, 3.0, 5.0))
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    return mesh


@pytest.mark.parametrize("near", [0.01, 0.6])
def test_camera_inside_closed_box_sees_every_pixel_once(near):
    """From inside a closed box every pixel ray leaves it exactly once, so the triangles
    (many of which cross the near plane and reach behind the eye) cover every pixel
    exactly once, each rasterized alone: clipping keeps the mesh watertight."""
    mesh = _box_room()
    size = 20
    cam = Camera.from_fov(look_at([0.3, 0.2, 0.4], [1.0, -0.4, -1.5]), size, size, 100.0)
    v = np.concatenate([mesh.vertices, np.ones((len(mesh.vertices), 1))], 1)
    clip = torch.tensor(v @ cam.world_to_clip(near=near).T)
    tris = torch.tensor(np.asarray(mesh.faces))
    w = clip[:, 3][tris]
    crossing = ((clip[:, 2] + clip[:, 3] < 0)[tris].any(1) & (clip[:, 2] + clip[:, 3] >= 0)[
        tris].any(1))
    assert int(crossing.sum()) >= 8 and bool((w < 0).any())  # clipping is exercised
    counts = coverage_counts(clip, tris, size)
    assert counts.min() == 1 and counts.max() == 1, (
        f"missed {(counts == 0).sum()}, double {(counts > 1).sum()}")
    rast, _ = assert_matches_reference(clip, tris, size, size)
    assert rast.mask.all()
    # Depth is the view distance of the hit along the camera axis, at least `near`.
    assert float(rast.depth.min()) >= near * (1 - 1e-9)


def test_ground_plane_clipped_at_the_near_plane_matches_ray_casting():
    """A ground quad that runs under and behind the camera, with a far-away near plane
    that cuts its visible part: covered pixels are those whose ray meets the quad at a
    view depth ≥ near; positions and depth are the ray hits."""
    H, W = 24, 32
    near = 1.5
    cam = Camera.from_fov(look_at([0.0, 1.0, 0.0], [0.0, 0.2, -3.0]), W, H, 90.0)
    n = 4
    g = np.linspace(-8.0, 8.0, n + 1)
    X, Z = np.meshgrid(g, g)
    pos = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = np.concatenate([np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(),
                                      idx[1:, 1:].ravel()], 1),
                            np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(),
                                      idx[:-1, 1:].ravel()], 1)])
    clip = torch.tensor(np.concatenate([pos, np.ones((len(pos), 1))], 1)
                        @ cam.world_to_clip(near=near).T)
    tris = torch.tensor(faces)
    rast, ref_id = assert_matches_reference(clip, tris, H, W)
    assert bool((clip[:, 3] < 0).any())  # part of the plane lies behind the eye
    # Ray casting through the pixel centres.
    eye, d = pixel_rays(cam, torch.float64)
    t = -eye[1] / d[..., 1]
    hit = eye + t[..., None] * d
    fwd = -torch.as_tensor(cam.camera_to_world[:3, 2])
    depth = (hit - eye) @ fwd
    inside = (d[..., 1] < 0) & (hit[..., 0].abs() < 8) & (hit[..., 2].abs() < 8)
    want = (inside & (depth >= near)).numpy()
    got = rast.mask[0].numpy()
    # Agreement everywhere but on pixels within rounding of the near-plane line.
    differ = got != want
    on_line = (np.abs(depth.numpy() - near) < 1e-9)
    assert not (differ & ~on_line).any(), f"{int(differ.sum())} pixels differ"
    assert want.sum() > 150 and (~want & inside.numpy()).sum() > 60  # the cut is visible
    p = interpolate(torch.tensor(pos), rast, tris)[0]
    m = rast.mask[0]
    assert torch.allclose(p[m], hit[m], atol=1e-9)
    assert torch.allclose(rast.depth[0][m], depth[m], rtol=1e-12)


# --------------------------------------------------------------------------- derivatives


def _shifted(clip: torch.Tensor, dx: float, dy: float, height: int, width: int):
    """Clip coordinates of the geometry moved by (−dx, −dy) pixels on screen, i.e. pixel
    centres sampling the original image at (x + dx, y + dy)."""
    c = clip.clone()
    c[..., 0] -= dx * (2.0 / width) * c[..., 3]
    c[..., 1] += dy * (2.0 / height) * c[..., 3]
    return c


def _sphere_scene(size: int = 48):
    from tests.test_render_mitsuba import uv_sphere

    mesh = uv_sphere(16, 32)
    cam = Camera.from_fov(look_at([1.1, 1.4, 2.4]), size + 8, size, 45.0)
    ph = torch.cat([mesh.positions.double(), torch.ones(len(mesh.positions), 1,
                                                        dtype=torch.float64)], 1)
    clip = ph @ torch.tensor(cam.world_to_clip()).T
    return mesh, cam, clip


def test_bary_grad_matches_subpixel_finite_differences():
    """The analytic derivatives are those of the rasterized barycentrics (and uv) at the
    pixel centre: central differences over ±1e-4 px agree to ~1e-7 relative."""
    mesh, cam, clip = _sphere_scene()
    H, W = cam.height, cam.width
    tris = mesh.faces
    rast = rasterize(clip[None], tris, (H, W))
    uv, uv_grad = interpolate(mesh.uvs.double(), rast, tris, with_grad=True)
    assert uv_grad.shape == (1, H, W, 4) and rast.bary_grad.shape == (1, H, W, 4)
    h = 1e-4
    worst = {}
    for axis, (dx, dy) in enumerate([(h, 0.0), (0.0, h)]):
        plus = rasterize(_shifted(clip, dx, dy, H, W)[None], tris, (H, W))
        minus = rasterize(_shifted(clip, -dx, -dy, H, W)[None], tris, (H, W))
        same = (plus.tri_id == rast.tri_id) & (minus.tri_id == rast.tri_id) & rast.mask
        fd_bary = (plus.bary - minus.bary) / (2 * h)
        an_bary = rast.bary_grad[..., 2 * axis:2 * axis + 2]
        fd_uv = (interpolate(mesh.uvs.double(), plus, tris)
                 - interpolate(mesh.uvs.double(), minus, tris)) / (2 * h)
        an_uv = uv_grad[..., 2 * axis:2 * axis + 2]
        for name, fd, an in (("bary", fd_bary, an_bary), ("uv", fd_uv, an_uv)):
            err = (fd - an)[same].abs().max() / an[same].abs().max()
            worst[f"{name}_{'xy'[axis]}"] = float(err)
        assert same.sum() > 0.9 * rast.mask.sum()
    print(f"\nsub-pixel FD relative errors: {worst}")
    assert max(worst.values()) < 1e-6
    assert torch.all(rast.bary_grad[~rast.mask] == 0) and torch.all(uv_grad[~rast.mask] == 0)


@pytest.mark.parametrize("scene", ["quad", "sphere"])
def test_uv_grad_matches_neighbour_differences(scene, record_property):
    """Central differences of the interpolated uv between the left/right (up/down)
    neighbours vs the analytic ∂uv/∂x (∂uv/∂y) at pixels whose neighbours lie on the same
    triangle: they differ by the third-order term only."""
    from invrender.scene import make_quad

    if scene == "quad":  # a strongly foreshortened quad: uv is far from affine
        mesh = make_quad()
        cam = Camera.from_fov(look_at([0.4, 0.9, 1.9], [0.0, 0.0, -0.2]), 64, 48, 70.0)
        ph = torch.cat([mesh.positions.double(), torch.ones(len(mesh.positions), 1,
                                                            dtype=torch.float64)], 1)
        clip = ph @ torch.tensor(cam.world_to_clip()).T
    else:
        mesh, cam, clip = _sphere_scene(64)
    H, W = cam.height, cam.width
    rast = rasterize(clip[None], mesh.faces, (H, W))
    uv, g = interpolate(mesh.uvs.double(), rast, mesh.faces, with_grad=True)
    uv, g, tid = uv[0], g[0], rast.tri_id[0]
    c = tid[1:-1, 1:-1]
    same = ((tid[1:-1, 2:] == c) & (tid[1:-1, :-2] == c) & (tid[2:, 1:-1] == c)
            & (tid[:-2, 1:-1] == c) & (c >= 0))
    fd_x = 0.5 * (uv[1:-1, 2:] - uv[1:-1, :-2])
    fd_y = 0.5 * (uv[2:, 1:-1] - uv[:-2, 1:-1])
    an_x, an_y = g[1:-1, 1:-1, 0:2], g[1:-1, 1:-1, 2:4]
    scale = torch.cat([an_x[same], an_y[same]]).abs().max()
    err = max(float((fd_x - an_x)[same].abs().max()), float((fd_y - an_y)[same].abs().max()))
    rel = err / float(scale)
    # Second differences: how far from affine uv is over the stencil (FD error bound).
    curv = max(float((uv[1:-1, 2:] - 2 * uv[1:-1, 1:-1] + uv[1:-1, :-2])[same].abs().max()),
               float((uv[2:, 1:-1] - 2 * uv[1:-1, 1:-1] + uv[:-2, 1:-1])[same].abs().max()))
    print(f"\n[{scene}] {int(same.sum())} px: max |FD − analytic| = {err:.2e} uv/px "
          f"({rel:.2e} of max |∂uv|), max second difference {curv:.2e}")
    record_property(f"{scene}_uv_grad_fd_rel_err", rel)
    assert same.sum() > 300
    assert curv > 1e-4  # not affine: the test can tell
    assert rel < 1e-2
    assert err < 0.1 * curv  # a third-order residue, not a first- or second-order one


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("per_view", [False, True], ids=["shared", "per view"])
def test_native_interpolation_equals_the_differentiable_one(dtype, per_view):
    """Without a gradient to the attributes or the barycentrics, interpolate runs the
    native loop: the same values and screen derivatives as the PyTorch expressions,
    over several views, with one attribute set for all or one per view."""
    if raster._coverage_kernel() is None:
        pytest.skip("the native extension is unavailable (no compiler)")
    H, W = 30, 44
    clip = torch.stack([random_soup(seed, 40, H, W)[0] for seed in (5, 6, 7)])
    tris = random_soup(5, 40, H, W)[1]
    rast = rasterize(clip, tris, (H, W))
    g = torch.Generator().manual_seed(0)
    shape = (3, clip.shape[1], 5) if per_view else (clip.shape[1], 5)
    attr = torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype)
    out, grad = interpolate(attr, rast, tris, with_grad=True)
    plain = interpolate(attr, rast, tris)
    traced, traced_grad = interpolate(attr.clone().requires_grad_(True), rast, tris,
                                      with_grad=True)
    assert traced.requires_grad and not out.requires_grad
    torch.testing.assert_close(out, traced.detach(), rtol=0, atol=0)
    torch.testing.assert_close(plain, out, rtol=0, atol=0)
    torch.testing.assert_close(grad, traced_grad.detach(), rtol=0, atol=0)
    assert bool(rast.mask.any()) and not bool(out[~rast.mask].any())
    # no pixels (a G-buffer of a view that sees nothing): empty results on both paths
    empty = Rasterization(rast.tri_id[:, :0], rast.bary[:, :0], rast.depth[:, :0],
                          rast.bary_grad[:, :0])
    none, none_grad = interpolate(attr, empty, tris, with_grad=True)
    assert none.shape == (3, 0, W, 5) and none_grad.shape == (3, 0, W, 10)


def test_interpolate_with_grad_returns_value_and_derivatives():
    H, W = 16, 20
    clip, tris = random_soup(4, 15, H, W)
    rast = rasterize(clip[None], tris, (H, W))
    attr = torch.randn(clip.shape[0], 3, dtype=torch.float64)
    plain = interpolate(attr, rast, tris)
    assert isinstance(plain, torch.Tensor)
    out, grad = interpolate(attr, rast, tris, with_grad=True)
    assert torch.equal(out, plain) and grad.shape == (1, H, W, 6)
    # Layout: (∂a/∂x for each channel, then ∂a/∂y for each channel).
    b = rast.bary_grad[0]
    f = tris[rast.tri_id[0].clamp_min(0)]
    a0, a1, a2 = attr[f[..., 0]], attr[f[..., 1]], attr[f[..., 2]]
    want_x = b[..., 0:1] * (a0 - a2) + b[..., 1:2] * (a1 - a2)
    want_y = b[..., 2:3] * (a0 - a2) + b[..., 3:4] * (a1 - a2)
    m = rast.mask[0]
    assert torch.allclose(grad[0][m][:, :3], want_x[m]) and torch.allclose(
        grad[0][m][:, 3:], want_y[m])
    # Differentiable with respect to the attributes and to clip_pos.
    x = clip.clone().requires_grad_(True)
    a = attr.clone().requires_grad_(True)
    r = rasterize(x[None], tris, (H, W))
    _, gr = interpolate(a, r, tris, with_grad=True)
    gr.square().sum().backward()
    assert x.grad.abs().max() > 0 and a.grad.abs().max() > 0
    stale = Rasterization(rast.tri_id, rast.bary, rast.depth)
    with pytest.raises(ValueError, match="bary_grad"):
        interpolate(attr, stale, tris, with_grad=True)
