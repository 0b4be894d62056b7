"""The height-field techniques in PyTorch (:mod:`invrender.mapping.relief`) and
displacement as geometry (:mod:`invrender.mapping.displace`): the marches against a
brute-force intersection, against truly displaced geometry, their gradients (float64
gradcheck), the self-shadow, the stress cases, and the settings' checks."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.config import load_config
from invrender.errors import InvrenderError
from invrender.mapping.displace import displace, displaced_mesh, subdivide, subdivision_levels
from invrender.mapping.frame import SurfaceFrame, perturb_normal
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import affine_metric
from invrender.mapping.relief import (
    MIN_COS,
    height_ray,
    layer_counts,
    march,
    relief_visibility,
)
from invrender.mapping.techniques import TECHNIQUES, SurfaceMapping
from invrender.ops.metrics import angular_error_deg, psnr
from invrender.ops.texture import sample
from invrender.render.image import render
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import PointLight
from invrender.scene.mesh import make_quad
from invrender.shading.models import Material
from invrender.shading.settings import ReliefSettings, RenderSettings, TextureFilter
from tests.meshes import grid_mesh, sphere_point

RES = 32


def waves(res: int = RES, dtype=torch.float64) -> torch.Tensor:
    """``[res, res, 1]`` a smooth height field in [0, 1]."""
    c = (torch.arange(res, dtype=dtype) + 0.5) / res
    v, u = torch.meshgrid(c, c, indexing="ij")
    h = 0.5 + 0.5 * torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * 1.5 * v)
    return h[..., None]


def flat_frame(n: int, dtype=torch.float64) -> SurfaceFrame:
    """The quad's frame: N = +y, T = +x, B = −z (toward decreasing v)."""
    def rows(x):
        return torch.tensor(x, dtype=dtype).expand(n, 3)
    return SurfaceFrame(rows([0.0, 1.0, 0.0]), rows([1.0, 0.0, 0.0]), rows([0.0, 0.0, -1.0]))


def quad_metric(n: int, dtype=torch.float64) -> torch.Tensor:
    """``[n, 2, 2]`` P of the 2 × 2 quad: du = a / 2, dv = −b / 2."""
    return torch.tensor([[0.5, 0.0], [0.0, -0.5]], dtype=dtype).expand(n, 2, 2)


def lookup(height: torch.Tensor):
    return lambda uv: sample(height, uv, filter="linear", wrap="clamp")


def oblique_rays(n: int = 64, seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    uv = 0.3 + 0.4 * torch.rand(n, 2, generator=g, dtype=dtype)
    theta = torch.deg2rad(torch.tensor(55.0, dtype=dtype) + 20 * torch.rand(n, generator=g,
                                                                            dtype=dtype))
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=dtype)
    view = torch.stack([theta.sin() * phi.cos(), theta.cos(), theta.sin() * phi.sin()], -1)
    return uv, view


def brute_force_hit(ray, steps: int = 20000) -> torch.Tensor:
    """``[N]`` the first height where the eye ray is on or below the relief, from a very
    fine march."""
    z = torch.linspace(ray.top, ray.bottom, steps, dtype=ray.uv0.dtype).expand(len(ray.uv0), -1)
    below = z <= ray.heights(ray.uv(z))
    return z.gather(1, below.to(torch.int64).argmax(-1, keepdim=True))[:, 0]


# --------------------------------------------------------------------------- the marches


def test_marches_find_the_intersection_of_a_fine_search():
    height = waves()
    uv, view = oblique_rays()
    ray = height_ray(flat_frame(len(uv)), view, uv, quad_metric(len(uv)), lookup(height), 0.1)
    truth = brute_force_hit(ray)
    settings = ReliefSettings(min_layers=16, max_layers=64, refine_steps=8)
    errors = {}
    for kind in ("steep", "pom", "relief"):
        _, z = march(ray, settings, kind)
        errors[kind] = float((z - truth).abs().max())
    layer = 0.1 / 16
    assert errors["steep"] <= layer + 1e-9
    assert errors["relief"] < 1e-3 * 0.1  # below a thousandth of the relief's depth
    assert errors["pom"] < 0.5 * errors["steep"]
    assert errors["relief"] < errors["pom"]


def test_layer_counts_grow_toward_grazing_views():
    s = ReliefSettings(min_layers=8, max_layers=32)
    n = layer_counts(torch.tensor([1.0, 0.5, 0.0, -0.3]), s)
    assert n.tolist() == [8.0, 20.0, 32.0, 32.0]


def test_hit_is_on_the_surface_and_toward_the_eye():
    """The hit lies on the relief (z = H(uv)) and the uv moved toward the eye by
    z / V.z along the view's tangent direction."""
    height = waves()
    uv, view = oblique_rays(seed=3)
    ray = height_ray(flat_frame(len(uv)), view, uv, quad_metric(len(uv)), lookup(height), 0.1)
    hit_uv, z = march(ray, ReliefSettings(refine_steps=10), "relief")
    assert torch.allclose(z, ray.heights(hit_uv), atol=2e-5)
    shift = (hit_uv - uv) * torch.tensor([2.0, -2.0], dtype=uv.dtype)  # world (x, −z)
    want = torch.stack([view[:, 0], -view[:, 2]], -1) * (z / view[:, 1])[:, None]
    assert torch.allclose(shift, want, atol=1e-9)


@pytest.mark.parametrize("kind", ["pom", "relief"])
def test_march_gradcheck_float64(kind):
    height = (0.2 + 0.6 * torch.rand(8, 8, 1, dtype=torch.float64,
                                     generator=torch.Generator().manual_seed(1)))
    uv, view = oblique_rays(12, seed=5)
    settings = ReliefSettings(min_layers=6, max_layers=12, refine_steps=3)

    def hit(h):
        ray = height_ray(flat_frame(len(uv)), view, uv, quad_metric(len(uv)), lookup(h), 0.08)
        return march(ray, settings, kind)[0]

    assert torch.autograd.gradcheck(hit, (height.requires_grad_(True),), eps=1e-7, atol=1e-5)


def test_self_shadow_of_a_wall():
    """A wall across the map at u ∈ [0.5, 0.6]: a grazing light from +x (beyond the wall)
    leaves the floor just before it (u < 0.5) in shadow, the floor beyond it lit, and a
    light from above lights everything."""
    res = 64
    u = (torch.arange(res, dtype=torch.float64) + 0.5) / res
    wall = ((u > 0.5) & (u < 0.6)).to(torch.float64)
    height = wall.expand(res, res)[..., None].contiguous()
    n = 4
    uv = torch.tensor([[0.45, 0.5], [0.40, 0.5], [0.75, 0.5], [0.9, 0.5]], dtype=torch.float64)
    view = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand(n, 3)
    frame, metric = flat_frame(n), quad_metric(n)
    ray = height_ray(frame, view, uv, metric, lookup(height), 0.2)
    hit_uv, z = march(ray, ReliefSettings(), "relief")
    grazing = torch.nn.functional.normalize(torch.tensor([1.0, 0.15, 0.0], dtype=torch.float64),
                                            dim=0).expand(n, 1, 3)
    above = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand(n, 1, 3)
    settings = ReliefSettings(shadow_layers=32)
    vis = relief_visibility(ray, hit_uv, z, frame, metric, grazing, settings)[:, 0, 0]
    assert vis[:2].max() < 1e-6 and vis[2:].min() == 1.0
    assert (relief_visibility(ray, hit_uv, z, frame, metric, above, settings) == 1.0).all()


def test_self_shadow_gradcheck_float64():
    height = 0.3 + 0.4 * torch.rand(8, 8, 1, dtype=torch.float64,
                                    generator=torch.Generator().manual_seed(2))
    uv, view = oblique_rays(10, seed=7)
    frame, metric = flat_frame(10), quad_metric(10)
    light = torch.nn.functional.normalize(torch.tensor([[0.9, 0.35, 0.2], [-0.5, 0.3, 0.8]],
                                                       dtype=torch.float64), dim=-1)
    light = light.expand(10, 2, 3)
    settings = ReliefSettings(shadow_sharpness=2.0, shadow_layers=6)

    def vis(h):
        ray = height_ray(frame, view, uv, metric, lookup(h), 0.1)
        z = torch.full((10,), 0.01, dtype=torch.float64)
        return relief_visibility(ray, uv, z, frame, metric, light, settings)

    assert torch.autograd.gradcheck(vis, (height.requires_grad_(True),), eps=1e-7, atol=1e-5)


def test_marches_are_finite_at_extreme_inputs():
    """Grazing and below-horizon views, a zero view vector, a huge height scale, 256
    layers: finite hits, visibilities and gradients."""
    height = waves(16).requires_grad_(True)
    n = 5
    view = torch.tensor([[1.0, 1e-6, 0.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0],
                         [0.6, 0.8, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    uv = torch.full((n, 2), 0.5, dtype=torch.float64)
    frame, metric = flat_frame(n), quad_metric(n)
    settings = ReliefSettings(min_layers=256, max_layers=256, refine_steps=16, shadow_layers=256,
                              shadow_sharpness=1e6)
    for scale in (1e-9, 1e3):
        ray = height_ray(frame, view, uv, metric, lookup(height), scale)
        hit_uv, z = march(ray, settings, "relief")
        vis = relief_visibility(ray, hit_uv, z, frame, metric, view[:, None], settings)
        out = hit_uv.sum() + z.sum() + vis.sum()
        (g,) = torch.autograd.grad(out, height)
        assert torch.isfinite(hit_uv).all() and torch.isfinite(z).all()
        assert torch.isfinite(vis).all() and torch.isfinite(g).all()
    assert MIN_COS > 0


# --------------------------------------------------------------------------- displacement


def test_subdivide_shares_edges_and_keeps_the_surface():
    quad = make_quad(2.0)
    fine = subdivide(quad, 2)
    assert fine.faces.shape == (32, 3) and fine.positions.shape == (25, 3)
    f = fine.faces
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(-1).values
    _, counts = torch.unique(edges, dim=0, return_counts=True)
    assert counts.max() == 2 and (counts == 1).sum() == 16  # 4 sides × 4 segments
    # linear: every vertex is on the quad, uv the affine map of its position
    p, uv = fine.positions, fine.uvs
    assert torch.allclose(p[:, 1], torch.zeros_like(p[:, 1]))
    assert torch.allclose(uv, (p[:, [0, 2]] + 1.0) / 2.0, atol=1e-6)
    with pytest.raises(ValueError, match="levels"):
        subdivide(quad, -1)


def test_subdivision_levels_resolve_the_map():
    quad = make_quad(2.0)
    assert subdivision_levels(quad, (128, 128)) == 7
    assert subdivision_levels(quad, (128, 128), texels_per_edge=4.0) == 5
    assert subdivision_levels(quad, (128, 128), max_faces=2 * 4 ** 3) == 3


def test_displaced_quad_normals_match_the_height_normal_map():
    res = 64
    height = waves(res, torch.float32)
    scale = 0.1
    mesh = displaced_mesh(make_quad(2.0), height, scale)
    nt = normal_from_height(height, scale, affine_metric((2.0, 2.0), (res, res)))
    inner = ((mesh.uvs > 0.05) & (mesh.uvs < 0.95)).all(-1)
    want = perturb_normal(flat_frame(len(mesh.uvs), torch.float32),
                          sample(nt, mesh.uvs, filter="linear", wrap="clamp"))
    err = angular_error_deg(mesh.normals[inner], want[inner])
    assert float(err.median()) < 0.5 and float(err.max()) < 3.0
    # lifted by s·h along +y
    h = sample(height, mesh.uvs, filter="linear", wrap="clamp")[:, 0]
    assert torch.allclose(mesh.positions[:, 1], scale * h, atol=1e-6)


def test_displacement_closes_uv_seams():
    """On a uv sphere (a seam at u = 0 ≡ 1 and collapsed poles) the displaced copies of
    one vertex stay together and share one normal."""
    sphere = grid_mesh(sphere_point, 16, 8)
    res = 32
    c = (torch.arange(res) + 0.5) / res
    v, u = torch.meshgrid(c, c, indexing="ij")
    height = (0.5 + 0.5 * torch.cos(2 * math.pi * u) * torch.sin(math.pi * v))[..., None]
    mesh = displace(subdivide(sphere, 1), height, 0.1)
    base = subdivide(sphere, 1).positions
    _, group = torch.unique(base, dim=0, return_inverse=True)
    for g in torch.unique(group[torch.bincount(group)[group] > 1]):
        members = (group == g).nonzero()[:, 0]
        n = mesh.normals[members]
        assert torch.allclose(n, n[:1].expand_as(n), atol=1e-6)


# --------------------------------------------------------------------------- images


def _scene(res: int = 48):
    height = waves(res, torch.float32)
    scale = 0.15
    c = (torch.arange(res) + 0.5) / res
    v, u = torch.meshgrid(c, c, indexing="ij")
    maps = {"albedo": torch.stack([0.3 + 0.5 * u, 0.6 - 0.3 * v, 0.4 + 0.2 * u * v], -1),
            "roughness": torch.full((res, res, 1), 0.4),
            "normal": normal_from_height(height, scale, affine_metric((2.0, 2.0), (res, res))),
            "height": height}
    cam = Camera.from_fov(look_at((0.0, 0.9, 2.4)), 96, 96, 36.0)
    return maps, scale, cam


def test_relief_is_closer_to_displaced_geometry_than_normal_mapping():
    """Seen ~70° from the normal, the marches come far closer to the truly displaced
    quad (rendered by the same renderer, shadows off) than normal or parallax mapping,
    on the pixels that both cover (the base mesh's silhouette is not the relief's)."""
    maps, scale, cam = _scene()
    material = Material("lambert_ggx", {"k_s": 0.3})
    lights = [PointLight([0.8, 1.5, 0.6], [5.0, 5.0, 5.0])]
    settings = RenderSettings(supersample=2, shadows="off", texture=TextureFilter(mip="none"),
                              relief=ReliefSettings(min_layers=16, max_layers=64))
    with torch.no_grad():
        imgs = {t: render(make_quad(2.0), cam, lights, material, maps, settings,
                          mapping=SurfaceMapping(t, scale)) for t in TECHNIQUES}
    truth = imgs["displacement"]
    both = (truth[..., 3] > 0.999) & (imgs["normal"][..., 3] > 0.999)
    assert both.float().mean() > 0.3
    score = {t: psnr(img[..., :3], truth[..., :3], both) for t, img in imgs.items()
             if t != "displacement"}
    assert score["relief"] > 60.0 and score["pom"] > 60.0, score
    assert score["steep"] > score["parallax"] + 20.0, score
    assert score["parallax"] > score["normal"] > score["none"], score
    for t, img in imgs.items():
        assert torch.isfinite(img).all(), t


def test_height_techniques_without_height_draw_normal_mapping():
    maps, scale, cam = _scene(16)
    material = Material("lambert_ggx", {"k_s": 0.3})
    lights = [PointLight([0.8, 1.5, 0.6], [5.0, 5.0, 5.0])]
    no_height = {k: v for k, v in maps.items() if k != "height"}
    normal = render(make_quad(2.0), cam, lights, material, maps)
    for t in ("parallax", "pom", "relief_shadow", "displacement"):
        for m, s in ((no_height, scale), (maps, 0.0)):
            img = render(make_quad(2.0), cam, lights, material, m, mapping=SurfaceMapping(t, s))
            assert torch.equal(img, normal), t


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize("override, words", [
    ("view.render.relief.max_layers=0", ["max_layers", ">= 1"]),
    ("view.render.relief.min_layers=300", ["min_layers", "<= 256"]),
    ("view.render.relief.shadow_sharpness=-1", ["shadow_sharpness"]),
])
def test_relief_settings_out_of_range_are_one_line_errors(override, words):
    with pytest.raises(InvrenderError) as e:
        load_config(None, [override])
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_relief_settings_check_their_order_and_types():
    with pytest.raises(InvrenderError, match="min_layers"):
        ReliefSettings(min_layers=40, max_layers=8)
    with pytest.raises(InvrenderError, match="integer"):
        ReliefSettings(refine_steps=2.5)
    with pytest.raises(InvrenderError, match="height_scale"):
        SurfaceMapping("relief", -0.1)
    with pytest.raises(InvrenderError, match="finite"):
        SurfaceMapping("relief", float("nan"))


def test_bare_off_in_yaml_is_the_string_off(tmp_path):
    """YAML reads a bare ``off`` as false: keys whose choices include ``"off"`` take it."""
    cfg = load_config(None, ["fit.relief=off", "fit.render.shadows=off"])
    assert cfg.fit.relief == "off" and cfg.fit.render.shadows == "off"
    path = tmp_path / "c.yaml"
    path.write_text("fit:\n  relief: off\n  render: {shadows: on}\n")
    cfg = load_config(path)
    assert cfg.fit.relief == "off" and cfg.fit.render.shadows == "on"
    with pytest.raises(InvrenderError, match="must be one of"):
        load_config(None, ["fit.relief=on"])
