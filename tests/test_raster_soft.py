"""``soft_rasterize`` / ``soft_aggregate`` against the per-pixel SoftRas reference, against
finite differences of the vertex positions, and in the limits that need no reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from invrender.ops import raster, soft_raster
from invrender.ops.raster import rasterize
from invrender.ops.soft_raster import soft_aggregate, soft_rasterize
from invrender.scene import Camera, look_at
from tests.reference.raster_reference import soft_rasterize_reference
from tests.test_raster import clip_from_screen, random_soup


def small_mesh_clip(size: int = 16, subdivisions: int = 1, eye=(1.6, 1.1, 2.3)):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.9)
    cam = Camera.from_fov(look_at(list(eye)), size + 4, size, 45.0)
    v = np.concatenate([mesh.vertices, np.ones((len(mesh.vertices), 1))], 1)
    clip = torch.tensor(v @ cam.world_to_clip().T)
    return clip, torch.tensor(np.asarray(mesh.faces)), cam


@pytest.mark.parametrize("case", ["soup", "sphere", "sphere_culled"])
def test_matches_per_pixel_reference(case):
    if case == "soup":
        H, W = 12, 15
        clip, tris = random_soup(7, 10, H, W)
        # the reference drops triangles that cross the near plane (the fast path clips
        # them: tested against the hard rasterizer below)
        tris = tris[~((clip[tris, 2] + clip[tris, 3]) < 0).any(1)]
        sigma, gamma, k = 2e-3, 1e-2, 2
    else:
        clip, tris, cam = small_mesh_clip()
        H, W = cam.height, cam.width
        sigma, gamma, k = 1e-3, 1e-3, 4
    cull = case == "sphere_culled"
    soft = soft_rasterize(clip[None], tris, (H, W), sigma=sigma, gamma=gamma,
                          faces_per_pixel=k, z_near=0.5, z_far=10.0, cull_backfaces=cull)
    ref = soft_rasterize_reference(clip.numpy(), tris.numpy(), H, W, sigma, gamma, k,
                                   z_near=0.5, z_far=10.0, cull_backfaces=cull)
    assert soft.face_ids.shape == (1, H, W, k)
    got_ids = soft.face_ids[0].numpy()
    assert (got_ids >= 0).sum() > 0.3 * H * W
    if case != "sphere_culled":
        assert (got_ids[..., -1] >= 0).sum() > 5  # some pixels fill all K slots
    # Several triangles can tie (a pixel whose closest point is a shared vertex: same
    # depth, D and attribute); their order, and which enter at the K-th slot, is free.
    # So: face ids agree outside ties, and every value agrees.
    ref_ids = ref["face_ids"]
    dd = np.abs(ref["depth"][..., :, None] - ref["depth"][..., None, :])
    tied = ((dd < 1e-9) & (ref_ids[..., :, None] >= 0) & (ref_ids[..., None, :] >= 0)
            & ~np.eye(k, dtype=bool)).any(-1)
    full = (ref_ids >= 0).all(-1, keepdims=True)
    assert np.array_equal(got_ids >= 0, ref_ids >= 0)
    assert np.array_equal(got_ids[~tied & ~full], ref_ids[~tied & ~full])
    assert (got_ids == ref_ids).mean() > 0.9
    for name in ("prob", "depth", "weights"):
        got = getattr(soft, name)[0].detach().numpy()
        assert np.abs(np.sort(got, -1) - np.sort(ref[name], -1)).max() <= 1e-9, name
    for name in ("alpha", "bg_weight"):
        assert np.abs(getattr(soft, name)[0].numpy() - ref[name]).max() <= 1e-9, name
    attr = torch.randn(clip.shape[0], 2, dtype=torch.float64, generator=torch.Generator(
        ).manual_seed(1))
    got = soft_aggregate(attr, soft, tris, background=0.5)[0].numpy()
    a = attr.numpy()[tris.numpy()[np.maximum(ref_ids, 0)]]  # [H, W, K, 3, C]
    want = (ref["weights"][..., None] * (ref["bary"][..., None] * a).sum(-2)).sum(-2) + (
        0.5 * ref["bg_weight"][..., None])
    assert np.abs(got - want).max() <= 1e-9
    total = soft.weights.sum(-1) + soft.bg_weight
    assert torch.allclose(total, torch.ones_like(total))
    # Slots run from near to far (ordered by float32 depth).
    d = soft.depth[0]
    filled = soft.face_ids[0] >= 0
    assert bool(((d[..., 1:] >= d[..., :-1] * (1 - 1e-7)) | ~filled[..., 1:]).all())


def test_small_blocks_and_chunks_give_the_same(monkeypatch):
    """The running top-K merges blocks and the pairs are evaluated (and recomputed in
    backward) in chunks: tiny budgets give the same selection, values and gradients."""
    clip, tris, cam = small_mesh_clip(20, 2)
    res = (cam.height, cam.width)
    attr = torch.rand(clip.shape[0], 2, dtype=torch.float64)

    def run():
        x = clip.clone().requires_grad_(True)
        soft = soft_rasterize(x[None], tris, res, sigma=1e-4, faces_per_pixel=3)
        (soft.alpha.sum() + soft.aggregate(attr, tris).square().sum()).backward()
        return soft, x.grad

    want, g_want = run()
    monkeypatch.setattr(soft_raster, "_CANDIDATE_BUDGET", 37)
    monkeypatch.setattr(soft_raster._TopK, "budget", 101)
    monkeypatch.setattr(soft_raster, "_PAIR_CHUNK", 53)
    got, g_got = run()
    assert torch.equal(got.face_ids, want.face_ids)
    assert torch.allclose(got.alpha, want.alpha, rtol=0, atol=1e-14)
    assert torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-12) and g_want.abs().max() > 0


def test_probability_is_the_sigmoid_of_the_squared_distance():
    """One large triangle: D at pixels left of its vertical edge x = 10 is
    sigmoid(−d²/σ) with d the horizontal distance in NDC units (2/min(H, W) per px)."""
    H, W = 20, 24
    clip = clip_from_screen([10.0, 22.0, 10.0], [-40.0, 10.0, 60.0], [0.2] * 3, [1.0] * 3,
                            H, W)
    sigma = 4e-3
    soft = soft_rasterize(clip[None], torch.tensor([[0, 1, 2]]), (H, W), sigma=sigma,
                          faces_per_pixel=2)
    scale = 2.0 / min(H, W)
    row = 10
    for col in range(6, 14):
        d = (col + 0.5 - 10.0) * scale
        want = 1 / (1 + np.exp(-np.sign(d) * d * d / sigma))
        got = float(soft.prob[0, row, col, 0]) if soft.face_ids[0, row, col, 0] >= 0 else 0.0
        if want >= 1e-4:
            assert abs(got - want) < 1e-6, (col, got, want)
        else:
            assert got == 0.0
    assert float(soft.alpha[0, row, 15]) > 1 - 1e-12  # deep inside: fully covered


def test_sharp_limit_matches_the_hard_rasterizer():
    clip, tris, cam = small_mesh_clip(48, 2)
    res = (cam.height, cam.width)
    hard = rasterize(clip[None], tris, res)
    soft = soft_rasterize(clip[None], tris, res, sigma=1e-7, gamma=1e-6)
    differ = (soft.alpha > 0.5) != hard.mask
    assert differ.sum() <= 2  # only pixel centres within rounding of the silhouette
    # With a sharp depth softmax the blended attribute is the visible triangle's.
    attr = torch.randn(clip.shape[0], 2, dtype=torch.float64)
    blended = soft_aggregate(attr, soft, tris)
    interp = raster.interpolate(attr, hard, tris)
    inner = hard.mask & (soft.alpha > 1 - 1e-9)
    # Interior pixels near an edge blend the two faces that share it (as SoftRas does).
    err = (blended - interp)[inner].abs()
    assert inner.sum() > 300 and (err < 1e-6).float().mean() > 0.8


def world_loss(clip_m: torch.Tensor, tris: torch.Tensor, res, colours: torch.Tensor,
               weights_img: torch.Tensor):
    def f(pos: torch.Tensor) -> torch.Tensor:
        ph = torch.cat([pos, torch.ones(len(pos), 1, dtype=pos.dtype)], 1)
        soft = soft_rasterize((ph @ clip_m.T)[None], tris, res, sigma=2e-3, gamma=5e-2,
                              faces_per_pixel=4, z_near=0.5, z_far=10.0)
        rgb = soft.aggregate(colours, tris, background=torch.tensor([0.2, 0.1, 0.0],
                                                                    dtype=pos.dtype))
        return torch.cat([(soft.alpha[0] * weights_img).sum()[None],
                          (rgb[0] * weights_img[..., None]).sum((0, 1))])
    return f


def test_gradients_match_finite_differences_of_vertex_positions(record_property):
    """d(silhouette, blended colour)/d(world vertex positions) through the camera, against
    central differences: gradcheck (1e-6) and the worst relative error printed."""
    mesh = trimesh.creation.icosphere(subdivisions=0, radius=0.8)
    cam = Camera.from_fov(look_at([1.4, 1.0, 2.2]), 14, 12, 45.0)
    clip_m = torch.tensor(cam.world_to_clip())
    tris = torch.tensor(np.asarray(mesh.faces))
    pos = torch.tensor(mesh.vertices).requires_grad_(True)
    gen = torch.Generator().manual_seed(0)
    colours = torch.rand(len(pos), 3, generator=gen, dtype=torch.float64)
    weights_img = torch.rand(cam.height, cam.width, generator=gen, dtype=torch.float64)
    f = world_loss(clip_m, tris, (cam.height, cam.width), colours, weights_img)
    assert torch.autograd.gradcheck(f, (pos,), eps=1e-6, atol=1e-6, rtol=1e-4)
    # The same comparison, reported.
    out = f(pos)
    jac = torch.stack([torch.autograd.grad(out[i], pos, retain_graph=True)[0]
                       for i in range(out.numel())])
    fd = torch.zeros_like(jac)
    h = 1e-6
    with torch.no_grad():
        for vi in range(len(pos)):
            for c in range(3):
                p1, p0 = pos.clone(), pos.clone()
                p1[vi, c] += h
                p0[vi, c] -= h
                fd[:, vi, c] = (f(p1) - f(p0)) / (2 * h)
    rel = float((jac - fd).abs().max() / fd.abs().max())
    print(f"\nsoft rasterizer: max |autograd − FD| / max |FD| = {rel:.2e} "
          f"({jac.numel()} Jacobian entries, max |J| = {float(fd.abs().max()):.3g})")
    record_property("soft_fd_rel_err", rel)
    assert rel < 1e-5 and float(jac.abs().max()) > 1e-2


def test_gradient_moves_the_silhouette_outwards():
    """Growing a triangle raises alpha at the pixels just outside its edges: the gradient
    of Σ alpha with respect to the vertex positions points away from the centroid."""
    H = W = 24
    clip = clip_from_screen([6.0, 18.0, 12.0], [6.0, 8.0, 19.0], [0.1] * 3, [1.0] * 3, H, W)
    x = clip.clone().requires_grad_(True)
    soft = soft_rasterize(x[None], torch.tensor([[0, 1, 2]]), (H, W), sigma=1e-3)
    soft.alpha.sum().backward()
    g = x.grad[:, :2].numpy() * np.array([1.0, -1.0])  # NDC y up → screen y down
    centre = np.array([12.0, 11.0])
    pts = np.array([[6.0, 6.0], [18.0, 8.0], [12.0, 19.0]])
    assert (((pts - centre) * g).sum(1) > 0).all()


def test_bad_inputs_raise_value_error():
    clip = torch.rand(1, 3, 4) + torch.tensor([0.0, 0.0, 0.0, 1.0])
    tris = torch.tensor([[0, 1, 2]])
    with pytest.raises(ValueError, match="clip_pos"):
        soft_rasterize(torch.rand(1, 3, 3), tris, (4, 4))
    with pytest.raises(ValueError, match="tris"):
        soft_rasterize(clip, torch.tensor([0, 1, 2]), (4, 4))
    with pytest.raises(ValueError, match="sigma"):
        soft_rasterize(clip, tris, (4, 4), sigma=0.0)
    with pytest.raises(ValueError, match="faces_per_pixel"):
        soft_rasterize(clip, tris, (4, 4), faces_per_pixel=0)
    soft = soft_rasterize(clip, tris, (4, 4))
    with pytest.raises(ValueError, match="attr"):
        soft_aggregate(torch.rand(2, 3, 2), soft, tris)
    with pytest.raises(ValueError, match="background"):
        soft_aggregate(torch.rand(3, 2), soft, tris, background=torch.zeros(3))


def _ground_crossing_near_plane(eye_height: float = 0.3, eye_z: float = 4.0):
    """A 10 × 10 ground quad seen from a low camera standing on it: two of its vertices
    lie behind the camera, so both triangles cross the near plane."""
    p = torch.tensor([[-5, 0, -5], [5, 0, -5], [5, 0, 5], [-5, 0, 5]], dtype=torch.float64)
    tris = torch.tensor([[0, 3, 2], [0, 2, 1]])
    uv = torch.tensor([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=torch.float64)
    cam = Camera.from_fov(look_at([0, eye_height, eye_z], [0, 0, 0]), 48, 48, 60.0)
    m = torch.as_tensor(cam.world_to_clip(near=0.5, far=50.0), dtype=torch.float64)
    clip = torch.cat([p, torch.ones(4, 1, dtype=torch.float64)], 1) @ m.T
    return clip, tris, uv


def test_near_plane_clipping_matches_the_hard_rasterizer():
    """Triangles crossing the near plane are clipped, not dropped: the sharp silhouette
    equals the hard rasterizer's coverage, face ids name the original triangles, and the
    interpolated uv agrees on the interior to a tenth of a pixel's uv footprint."""
    clip, tris, uv = _ground_crossing_near_plane()
    assert bool((clip[:, 2] + clip[:, 3] < 0).any())
    H = W = 48
    hard = rasterize(clip[None], tris, (H, W))
    soft = soft_rasterize(clip[None], tris, (H, W), sigma=1e-6)
    cover = hard.mask[0]
    assert int(cover.sum()) > 0.3 * H * W
    assert int((cover ^ (soft.alpha[0] > 0.5)).sum()) == 0
    ids = soft.face_ids[soft.face_ids >= 0]
    assert int(ids.min()) >= 0 and int(ids.max()) <= 1
    uv_h, uv_grad = raster.interpolate(uv, hard, tris, with_grad=True)
    uv_s = soft_aggregate(uv, soft, tris)[0] / soft.alpha[0][..., None].clamp_min(1e-12)
    inner = cover & (soft.alpha[0] > 0.999)
    err = (uv_h[0] - uv_s).abs().amax(-1)
    footprint = uv_grad[0].abs().amax(-1).clamp_min(1e-12)
    assert float((err / footprint)[inner].max()) < 0.1


def test_near_plane_clipped_gradients_match_finite_differences():
    clip, tris, uv = _ground_crossing_near_plane()
    H = W = 32
    weights = torch.rand(H, W, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def loss(c: torch.Tensor) -> torch.Tensor:
        s = soft_rasterize(c[None], tris, (H, W), sigma=1e-4)
        return (s.alpha[0] * weights).sum() + soft_aggregate(uv, s, tris).sum()

    c = clip.clone().requires_grad_(True)
    loss(c).backward()
    d = torch.randn(clip.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    eps = 1e-6
    with torch.no_grad():
        numeric = (float(loss(clip + eps * d)) - float(loss(clip - eps * d))) / (2 * eps)
    analytic = float((c.grad * d).sum())
    assert abs(analytic - numeric) <= 1e-4 * abs(numeric) + 1e-6, (analytic, numeric)


def test_near_plane_clipping_per_view_in_a_batch():
    """A batch with one clipped and one unclipped view gives each view's own result."""
    near, tris, uv = _ground_crossing_near_plane()
    far, _, _ = _ground_crossing_near_plane(3.0, 12.0)
    both = soft_rasterize(torch.stack([near, far]), tris, (24, 24), sigma=1e-5)
    for b, clip in enumerate((near, far)):
        one = soft_rasterize(clip[None], tris, (24, 24), sigma=1e-5)
        assert torch.equal(both.face_ids[b], one.face_ids[0])
        assert torch.allclose(both.alpha[b], one.alpha[0], atol=1e-12)
        assert torch.allclose(soft_aggregate(uv, both, tris)[b],
                              soft_aggregate(uv, one, tris)[0], atol=1e-12)
