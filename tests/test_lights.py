"""Lights (torch side): data and JSON, the deterministic sample sets against closed
forms and dense Monte Carlo, the shading interface with its skipped terms, and the
small renderer's shading frequencies, light maps and alpha maps."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.data.dataset import _light
from invrender.errors import InvrenderError
from invrender.mapping.frame import surface_frame
from invrender.mapping.techniques import SurfaceMapping
from invrender.render.core import SurfacePoints, shade_points
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render
from invrender.scene import lights as L
from invrender.scene.camera import Camera, look_at
from invrender.scene.mesh import make_quad
from invrender.shading import (
    DEFAULT_MODEL,
    AlphaSettings,
    Material,
    RenderSettings,
    get_brdf,
    lambert_ggx,
)
from invrender.shading.lights import (
    ambient_incident,
    ambient_radiance,
    box_chord,
    gather_incident,
    grid,
    horizon_mask,
    incident,
    sphere_chord,
)

F64 = torch.float64
ALL = [
    L.PointLight([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]),
    L.PointLight([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], kc=1.0, kl=0.5, kq=0.25),
    L.DirectionalLight([0.0, -1.0, 0.2], [1.0, 2.0, 3.0]),
    L.RectangleLight([0.0, 2.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.3], [2.0, 2.0, 2.0]),
    L.DiskLight([0.0, 2.0, 0.0], [0.0, -1.0, 0.0], 0.4, [1.0, 1.0, 1.0]),
    L.SphereLight([0.0, 2.0, 0.0], 0.3, [3.0, 2.0, 1.0]),
    L.BoxVolumeLight([0.0, 2.0, 0.0], [0.2, 0.3, 0.4], [1.0, 1.0, 1.0]),
    L.SphereVolumeLight([0.0, 2.0, 0.0], 0.5, [1.0, 0.5, 0.25]),
    L.AmbientLight([0.1, 0.2, 0.3]),
]


def test_json_round_trip_and_dataset_reader():
    for lt in ALL:
        d = lt.to_json()
        assert L.light_from_json(d) == lt, d
        assert _light(d, "here") == lt
    assert L.light_from_json({"type": "ambient", "radiance": 0.5}).radiance == [0.5] * 3
    with pytest.raises(ValueError, match="'spot' is not supported"):
        L.light_from_json({"type": "spot"})
    with pytest.raises(ValueError, match="a disk light needs 'center', 'normal', 'radius'"):
        L.light_from_json({"type": "disk", "center": [0, 0, 0]})
    with pytest.raises(InvrenderError, match=r"^f\.json lights\[0\]: a sphere light needs"):
        _light({"type": "sphere", "center": [0, 0, 0], "radiance": 1.0}, "f.json lights[0]")
    with pytest.raises(InvrenderError, match="'radius' > 0"):
        _light({"type": "sphere", "center": [0, 0, 0], "radius": 0, "radiance": 1}, "x")
    assert ALL[0].is_physical and not ALL[1].is_physical
    assert ALL[3].area == pytest.approx(4 * 0.5 * 0.3)


def irradiance(light, x, n, samples):
    inc = incident(light, x, samples)
    cos = (inc.direction * n).sum(-1, keepdim=True).clamp_min(0)
    return (inc.radiance * cos).sum(-2)


X = torch.zeros(1, 3, dtype=F64)
UP = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)


def test_point_and_directional_closed_forms():
    x = torch.tensor([[0.5, 0.0, -0.5]], dtype=F64)
    d = math.dist([0.5, 0.0, -0.5], [1.0, 2.0, 3.0])
    inc = incident(ALL[0], x)
    assert inc.samples == 1
    assert torch.allclose(inc.radiance[0, 0], torch.tensor([4.0, 5.0, 6.0], dtype=F64) / d ** 2)
    att = incident(ALL[1], x).radiance[0, 0]
    assert torch.allclose(att, torch.tensor([4.0, 5.0, 6.0], dtype=F64)
                          / (1 + 0.5 * d + 0.25 * d * d))
    inc = incident(ALL[2], x)
    assert torch.allclose(inc.direction[0, 0], -torch.tensor([0.0, -1.0, 0.2], dtype=F64)
                          / math.hypot(1.0, 0.2))
    assert torch.allclose(inc.radiance[0, 0], torch.tensor([1.0, 2.0, 3.0], dtype=F64))


def test_area_lights_converge_to_closed_forms():
    h = 2.0
    # Disk facing the point on its axis: E = L π r²/(r² + h²).
    disk = L.DiskLight([0.0, h, 0.0], [0.0, -1.0, 0.0], 0.4, [1.0, 1.0, 1.0])
    want = math.pi * 0.16 / (0.16 + h * h)
    for s, tol in ((64, 2e-3), (1024, 2e-4)):
        assert float(irradiance(disk, X, UP, s)[0, 0]) == pytest.approx(want, rel=tol), s
    # Centred rectangle (half sizes a, b) parallel above: four corner form factors.
    a, b = 0.5, 0.3
    rect = L.RectangleLight([0.0, h, 0.0], [a, 0.0, 0.0], [0.0, 0.0, b], [1.0, 1.0, 1.0])
    A, B = a / h, b / h
    want = 2 * (A / math.sqrt(1 + A * A) * math.atan(B / math.sqrt(1 + A * A))
                + B / math.sqrt(1 + B * B) * math.atan(A / math.sqrt(1 + B * B)))
    assert float(irradiance(rect, X, UP, 256)[0, 0]) == pytest.approx(want, rel=2e-3)
    # One-sided: seen from behind it is dark.
    assert float(irradiance(rect, torch.tensor([[0.0, 3.0, 0.0]], dtype=F64), -UP, 64)
                 .abs().max()) == 0.0
    # Sphere above the horizon, off axis: E = L π sin²θ_max cos θ_axis.
    sph = L.SphereLight([0.6, h, 0.2], 0.3, [1.0, 1.0, 1.0])
    d = math.sqrt(0.36 + h * h + 0.04)
    want = math.pi * (0.3 / d) ** 2 * (h / d)
    assert float(irradiance(sph, X, UP, 256)[0, 0]) == pytest.approx(want, rel=1e-3)


@pytest.mark.parametrize("light", [ALL[6], ALL[7]], ids=["box", "sphere"])
def test_volume_lights_match_a_dense_volume_integral(light):
    """``E = ε ∫_V cos θ / d² dV`` by uniform Monte Carlo over the volume (4·10⁶ points)
    against the stratified cone-and-chord estimate."""
    g = torch.Generator().manual_seed(0)
    x = torch.tensor([[0.3, 0.0, -0.2]], dtype=F64)
    c = torch.tensor(light.center, dtype=F64)
    m = 4_000_000
    if isinstance(light, L.BoxVolumeLight):
        half = torch.tensor(light.half_size, dtype=F64)
        y = c + (2 * torch.rand(m, 3, generator=g, dtype=F64) - 1) * half
        vol = float(8 * half.prod())
    else:
        r = light.radius
        y = c + (2 * torch.rand(int(m * 6 / math.pi) + 1, 3, generator=g, dtype=F64) - 1) * r
        y = y[((y - c) ** 2).sum(-1) <= r * r][:m]
        vol = 4 / 3 * math.pi * r ** 3
    d = y - x
    d2 = (d * d).sum(-1)
    cos = d[:, 1] / d2.sqrt()
    want = float(light.emission[0] * vol * (cos / d2).mean())
    # The chord is discontinuous at the volume's silhouette, so the stratified
    # estimate converges more slowly than for area lights (box: 0.3 % at 1024 samples,
    # 0.02 % at 4096; MC standard error here ≈ 0.02 %).
    got = float(irradiance(light, x, UP, 4096)[0, 0])
    assert got == pytest.approx(want, rel=1e-3)


def test_chords():
    x = torch.zeros(1, 3, dtype=F64)
    l = torch.tensor([[[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]], dtype=F64)
    c = torch.tensor([0.0, 2.0, 0.0], dtype=F64)
    assert torch.allclose(sphere_chord(x, l, c, 0.5)[0, :, 0], torch.tensor([1.0, 0.0],
                                                                             dtype=F64))
    half = torch.tensor([0.2, 0.3, 0.4], dtype=F64)
    assert torch.allclose(box_chord(x, l, c, half)[0, :, 0], torch.tensor([0.6, 0.0],
                                                                           dtype=F64))


def test_sample_sets_are_deterministic_and_smooth():
    x = torch.tensor([[0.1, 0.0, 0.2]], dtype=F64, requires_grad=True)
    for lt in ALL[3:8]:
        a, b = incident(lt, x, 64), incident(lt, x, 64)
        assert a.samples == 64 and torch.equal(a.radiance, b.radiance)
        e = irradiance(lt, x, UP, 64).sum()
        (g,) = torch.autograd.grad(e, x)
        assert torch.isfinite(g).all()
    assert incident(ALL[3], X, 50).samples == 49  # rounded to a square grid


def _frame(n: torch.Tensor):
    t = torch.cat([torch.tensor([[1.0, 0.0, 0.0]], dtype=n.dtype).expand(len(n), 3),
                   torch.ones(len(n), 1, dtype=n.dtype)], 1)
    return surface_frame(n, t)


def _texels(material: Material, params: dict, n: int, dtype) -> torch.Tensor:
    parts = [torch.as_tensor(params[p.name], dtype=dtype).expand(n, p.channels)
             for p in material.spec.params]
    return torch.cat(parts + [torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand(n, 3)], 1)


def test_interleaved_grid_deals_every_cell_once_over_the_strata():
    s, t = grid(16)
    full = sorted(zip(s.tolist(), t.tolist(), strict=True))
    stratum = torch.arange(4)
    si, ti = grid(16, stratum=stratum, strata=4)  # [4, 4]: each stratum a 2 x 2 share
    assert si.shape == (4, 4)
    dealt = sorted(zip(si.reshape(-1).tolist(), ti.reshape(-1).tolist(), strict=True))
    assert dealt == full
    for k in range(4):  # each share spans the square (one cell in every 2 x 2 block)
        assert si[k].max() - si[k].min() == pytest.approx(0.5)
    # a grid that does not split (3 x 3 over 2 x 2 strata) stays whole
    assert grid(9, stratum=stratum, strata=4)[0].shape == (9,)
    # the points carry their own G-buffer's strata, whatever the settings' supersample
    points = build_gbuffer(make_quad(2.0), quad_camera(), 4).points
    assert points.strata == 16 and set(points.stratum.tolist()) == set(range(16))
    inc = gather_incident([ALL[3]], points.position, points.frame.normal, RenderSettings(),
                          stratum=points.stratum, strata=points.strata)
    assert inc.direction.shape[-2] == 1  # 16 samples over 16 sub-pixel samples


@pytest.mark.parametrize("light", [a for a in ALL if isinstance(
    a, L.RectangleLight | L.DiskLight | L.SphereLight | L.BoxVolumeLight
    | L.SphereVolumeLight | L.AmbientLight)], ids=lambda a: type(a).__name__)
def test_interleaved_area_samples_keep_the_pixel_average(light):
    """A pixel's four sub-pixel samples share the light's 16 samples, 4 each: each
    point's irradiance is a coarser estimate, their mean the full one's; the image at
    2 x 2 supersampling stays within 2 % of the one that shades all 16 at every point."""
    quad, cam = make_quad(2.0), quad_camera()
    mat = Material.of(DEFAULT_MODEL, k_s=0.3)
    prm = {"albedo": torch.tensor([0.6, 0.5, 0.4]), "roughness": torch.tensor([0.4])}
    full = render(quad, cam, [light], mat, prm, RenderSettings(interleaved_lights=False))
    dealt = render(quad, cam, [light], mat, prm, RenderSettings())
    lit = full[..., :3].sum(-1) > 1e-3 * float(full[..., :3].sum(-1).max())
    rel = ((dealt - full)[..., :3].norm(dim=-1)[lit] / full[..., :3].norm(dim=-1)[lit])
    assert torch.isfinite(dealt).all() and float(rel.mean()) < 0.02
    x, up = torch.tensor([[0.1, 0.0, 0.2], [-0.3, 0.0, 0.1]]), torch.tensor([0.0, 1.0, 0.0])
    split = (torch.tensor([0, 3]), 4)
    share = (ambient_incident(light, up.expand(2, 3), 16, *split)
             if isinstance(light, L.AmbientLight) else incident(light, x, 16, *split))
    assert share.direction.shape == (2, 4, 3)


def test_gather_incident_horizon_and_skips():
    n = UP.expand(3, 3)
    x = torch.zeros(3, 3, dtype=F64)
    settings = RenderSettings(light_samples=16)
    inc = gather_incident(ALL[:8], x, n, settings)
    assert inc.direction.shape[:2] == (3, 1 + 1 + 1 + 16 * 5)
    assert inc.distance.shape == inc.direction.shape[:-1] + (1,)
    assert torch.isinf(inc.distance[:, 2]).all()  # the directional light
    # the one horizon rule: below the interpolated normal, or the face, is dark
    below = (inc.direction @ UP[0]) <= 0
    assert (inc.radiance[below] == 0).all()
    tilted = torch.nn.functional.normalize(torch.tensor([[0.8, 0.6, 0.0]], dtype=F64), dim=-1)
    d = L.DirectionalLight([-0.9, 0.1, 0.0], [1.0, 1.0, 1.0])
    lit = gather_incident([d], x[:1], tilted, settings)
    dark = gather_incident([d], x[:1], tilted, settings, face_normal=UP)
    assert lit.radiance.min() > 0 and dark.radiance.abs().max() == 0
    assert horizon_mask(tilted, lit.direction).all()
    # ambient: 'environment' samples it, 'classic' leaves it to the caller, zero skips
    env = gather_incident([ALL[8]], x, n, RenderSettings(ambient_samples=16))
    assert env.direction.shape[1] == 16
    classic = gather_incident([ALL[8]], x, n, RenderSettings(ambient="classic"))
    assert classic.direction.shape[1] == 0
    assert gather_incident([L.AmbientLight([0.0, 0.0, 0.0])], x, n,
                           settings).direction.shape[1] == 0
    assert ambient_radiance([L.AmbientLight([0.0, 0.0, 0.0])], x) is None
    # The physical point light (no attenuation polynomial) equals the explicit form.
    p = L.PointLight([0.3, 2.0, 0.1], [2.0, 2.0, 2.0])
    q = L.PointLight([0.3, 2.0, 0.1], [2.0, 2.0, 2.0], kc=1e-300)
    assert torch.allclose(incident(p, x).radiance, incident(q, x).radiance)


def test_every_model_shades_through_the_core():
    from invrender.shading.models import MODELS

    x = torch.zeros(2, 3)
    n = torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3)
    v = torch.tensor([[0.0, 0.8, 0.6], [0.3, 0.9, 0.0]])
    settings = RenderSettings(light_samples=9, ambient_samples=9)
    for name, spec in MODELS.items():
        mat = Material(name)
        prm = {p.name: torch.full((p.channels,), p.default) for p in spec.params}
        points = SurfacePoints(x, torch.nn.functional.normalize(v, dim=-1), _frame(n))
        out = shade_points(mat, _texels(mat, prm, 2, torch.float32), points, ALL, settings)
        assert out.shape == (2, 3) and torch.isfinite(out).all() and (out > 0).all(), name


def quad_camera(res=16):
    return Camera.from_fov(look_at([0.0, 3.0, 0.01], [0.0, 0.0, 0.0]), res, res, 30.0)


def test_shading_frequencies():
    quad = make_quad(2.0)
    cam = quad_camera()
    alb = torch.tensor([0.6, 0.4, 0.2])
    d = [L.DirectionalLight([0.3, -1.0, 0.2], [2.0, 2.0, 2.0])]
    lam = Material("lambert")
    imgs = {f: render(quad, cam, d, lam, {"albedo": alb}, mapping=SurfaceMapping(frequency=f))
            for f in ("flat", "gouraud", "phong")}
    # A flat quad under a directional light: one radiance, whatever the frequency.
    for f in ("flat", "gouraud"):
        assert torch.allclose(imgs[f], imgs["phong"], atol=1e-6), f
    # A point light close by: per-fragment differs from per-vertex and per-face.
    p = [L.PointLight([0.2, 0.6, 0.1], [1.0, 1.0, 1.0])]
    prm = {"albedo": alb, "roughness": torch.tensor([0.3])}
    glossy = Material.of(DEFAULT_MODEL, k_s=0.5)
    ph = render(quad, cam, p, glossy, prm, mapping=SurfaceMapping(frequency="phong"))
    go = render(quad, cam, p, glossy, prm, mapping=SurfaceMapping(frequency="gouraud"))
    fl = render(quad, cam, p, glossy, prm, mapping=SurfaceMapping(frequency="flat"))
    assert (ph - go).abs().max() > 1e-3 and (ph - fl).abs().max() > 1e-3
    # Gouraud is exactly the barycentric blend of the four vertex radiances: at the
    # image centre (the quad's centre, on the shared diagonal) it is the mean of the
    # two diagonal vertices', and it never exceeds the largest vertex radiance.
    assert go[..., :3].max() <= ph[..., :3].max() + 1e-6
    with pytest.raises(ValueError, match="frequency"):
        render(quad, cam, d, lam, {"albedo": alb}, mapping=SurfaceMapping(frequency="pixel"))


def test_texture_driven_parameters_light_map_and_alpha():
    quad = make_quad(2.0)
    cam = quad_camera(24)
    # Albedo from a map: left half dark, right half bright (u along +x).
    alb = torch.zeros(8, 8, 3)
    alb[:, 4:] = 0.8
    alb[:, :4] = 0.2
    amb = [L.AmbientLight([1.0, 1.0, 1.0])]
    lam = Material("lambert")
    one = RenderSettings(supersample=1, ambient="classic")
    img = render(quad, cam, amb, lam, {"albedo": alb}, one)
    row = img[12, :, 0]
    assert row[3] == pytest.approx(0.2, abs=1e-6) and row[-4] == pytest.approx(0.8, abs=1e-6)
    # Light map only (no lights): albedo × light map.
    lm = torch.full((8, 8, 3), 0.5)
    img = render(quad, cam, [], lam, {"albedo": alb, "lightmap": lm}, one)
    assert img[12, -4, 0] == pytest.approx(0.4, abs=1e-6)
    # Alpha map: blend composites over the background; test discards below the cutoff.
    a = torch.full((8, 8, 1), 0.25)
    a[:, 4:] = 1.0
    bg = RenderSettings(supersample=1, ambient="classic", background=(0.0, 0.0, 1.0))
    bl = render(quad, cam, amb, lam, {"albedo": alb, "alpha": a}, bg)
    assert bl[12, 3, 0] == pytest.approx(0.25 * 0.2, abs=1e-6)
    assert bl[12, 3, 2] == pytest.approx(0.25 * 0.2 + 0.75, abs=1e-6)
    assert bl[12, 3, 3] == pytest.approx(0.25, abs=1e-6)
    te = render(quad, cam, amb, lam, {"albedo": alb, "alpha": a}, bg,
                alpha=AlphaSettings("test"))
    assert te[12, 3, 3] == 0.0 and te[12, 3, 2] == 1.0 and te[12, -4, 3] == 1.0
    # Gradients reach every map.
    alb_p = alb.clone().requires_grad_(True)
    rough = torch.full((8, 8, 1), 0.4, requires_grad=True)
    out = render(quad, cam, [L.PointLight([0.0, 2.0, 0.5], [3.0, 3.0, 3.0])],
                 Material.of(DEFAULT_MODEL, k_s=0.3), {"albedo": alb_p, "roughness": rough},
                 RenderSettings(supersample=1))
    out[..., :3].sum().backward()
    assert alb_p.grad.abs().sum() > 0 and rough.grad.abs().sum() > 0


def test_ward_gets_the_tangent_frame_from_the_mesh():
    quad = make_quad(2.0)
    cam = quad_camera()
    p = [L.PointLight([0.5, 1.5, 0.3], [2.0, 2.0, 2.0])]
    prm = {"albedo": torch.tensor([0.1, 0.1, 0.1]), "specular": torch.tensor([0.5, 0.5, 0.5]),
           "alpha_x": torch.tensor([0.1]), "alpha_y": torch.tensor([0.5])}
    ward = Material("ward")
    a = render(quad, cam, p, ward, prm)
    b = render(quad, cam, p, ward, {**prm, "alpha_x": prm["alpha_y"], "alpha_y": prm["alpha_x"]})
    assert (a - b).abs().max() > 1e-3  # anisotropy follows the mesh's tangent
    assert torch.isfinite(a).all()
    assert get_brdf(DEFAULT_MODEL) is lambert_ggx


def test_environment_ambient_against_the_classic_term():
    """``ambient="environment"`` (a uniform environment integrated against the BRDF) on
    a glossy model is brighter than the classic ``ρ_d L_a`` (which leaves out the lobe);
    for Lambert the two agree."""
    quad = make_quad(2.0)
    cam = quad_camera(16)
    amb = [L.AmbientLight([0.4, 0.5, 0.6])]
    alb = torch.tensor([0.6, 0.4, 0.2])
    glossy = Material.of(DEFAULT_MODEL, k_s=0.5)
    prm = {"albedo": alb, "roughness": torch.tensor([0.4])}
    env = render(quad, cam, amb, glossy, prm, RenderSettings(ambient_samples=64))
    covered = env[..., 3] > 0.999
    assert int(covered.sum()) > 50
    classic = render(quad, cam, amb, glossy, prm, RenderSettings(ambient="classic"))
    assert bool((classic[..., :3][covered] < env[..., :3][covered] - 1e-3).all())
    lam = Material("lambert")
    lam_env = render(quad, cam, amb, lam, {"albedo": alb}, RenderSettings(ambient_samples=64))
    lam_classic = render(quad, cam, amb, lam, {"albedo": alb}, RenderSettings(ambient="classic"))
    assert torch.allclose(lam_env[covered], lam_classic[covered], rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match="ambient"):
        RenderSettings(ambient="sky")
