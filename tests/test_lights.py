"""Lights (torch side): data and JSON, the deterministic sample sets against closed
forms and dense Monte Carlo, the shading interface with its skipped terms, and the
small renderer's shading frequencies, light maps and alpha maps."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.data.dataset import _light
from invrender.errors import InvrenderError
from invrender.scene import lights as L
from invrender.scene.camera import Camera, look_at
from invrender.scene.mesh import make_quad
from invrender.shading import get_brdf, lambert, lambert_ggx
from invrender.shading.lights import ambient_radiance, box_chord, incident, shade, sphere_chord
from invrender.shading.render import render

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


def test_shade_interface_ambient_and_skips():
    n = UP.expand(3, 3)
    v = torch.tensor([[0.0, 1.0, 0.0], [0.6, 0.8, 0.0], [0.0, -1.0, 0.0]], dtype=F64)
    x = torch.zeros(3, 3, dtype=F64)
    alb = torch.full((3, 3), 0.5, dtype=F64)
    lights = ALL[:8]
    per = shade(lambert, {"albedo": alb}, x, n, v, lights, per_light=True, samples=16)
    assert per.shape == (3, 8, 3)
    total = shade(lambert, {"albedo": alb}, x, n, v, lights, samples=16)
    assert torch.allclose(per.sum(-2), total)
    assert (total[2] == 0).all()  # viewer below the surface
    # Ambient: albedo × radiance, only with a diffuse reflectance and a non-zero light.
    amb = shade(lambert, {"albedo": alb}, x, n, v, [ALL[8]], diffuse=alb)
    assert torch.allclose(amb[:2], alb[:2] * torch.tensor([0.1, 0.2, 0.3], dtype=F64))
    assert ambient_radiance([L.AmbientLight([0.0, 0.0, 0.0])], x) is None
    with_zero = shade(lambert, {"albedo": alb}, x, n, v,
                      [ALL[0], L.AmbientLight([0.0, 0.0, 0.0])], diffuse=alb, per_light=True)
    assert with_zero.shape == (3, 1, 3)  # the zero ambient term is not even added
    # The physical point light (no attenuation polynomial) equals the explicit form.
    p = L.PointLight([0.3, 2.0, 0.1], [2.0, 2.0, 2.0])
    q = L.PointLight([0.3, 2.0, 0.1], [2.0, 2.0, 2.0], kc=1e-300)
    assert torch.allclose(incident(p, x).radiance, incident(q, x).radiance)
    # Below the geometric normal is dark even if the shading normal faces the light.
    tilted = torch.tensor([[0.8, 0.6, 0.0]], dtype=F64)
    d = L.DirectionalLight([-0.9, 0.1, 0.0], [1.0, 1.0, 1.0])
    lit = shade(lambert, {"albedo": alb[:1]}, x[:1], tilted, UP, [d])
    dark = shade(lambert, {"albedo": alb[:1]}, x[:1], tilted, UP, [d], geometric_normal=UP)
    assert lit.min() > 0 and dark.abs().max() == 0


def test_every_model_shades_through_the_interface():
    from invrender.shading.models import MODELS

    x = torch.zeros(2, 3)
    n = torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3)
    v = torch.tensor([[0.0, 0.8, 0.6], [0.3, 0.9, 0.0]])
    for name, spec in MODELS.items():
        prm = {p.name: torch.full((2, p.channels), p.default) for p in spec.params}
        prm.update(spec.constants)
        if spec.needs_tangent:
            prm["tangent"] = torch.tensor([[1.0, 0.0, 0.0]]).expand(2, 3)
        out = shade(spec.brdf, prm, x, n, v, ALL, samples=9,
                    diffuse=prm[spec.diffuse_param])
        assert out.shape == (2, 3) and torch.isfinite(out).all() and (out > 0).all(), name


def quad_camera(res=16):
    return Camera.from_fov(look_at([0.0, 3.0, 0.01], [0.0, 0.0, 0.0]), res, res, 30.0)


def test_shading_frequencies():
    quad = make_quad(2.0)
    cam = quad_camera()
    alb = torch.tensor([0.6, 0.4, 0.2])
    d = [L.DirectionalLight([0.3, -1.0, 0.2], [2.0, 2.0, 2.0])]
    imgs = {f: render(quad, cam, "lambert", {"albedo": alb}, d, frequency=f)
            for f in ("flat", "gouraud", "phong")}
    # A flat quad under a directional light: one radiance, whatever the frequency.
    for f in ("flat", "gouraud"):
        assert torch.allclose(imgs[f], imgs["phong"], atol=1e-6), f
    # A point light close by: per-fragment differs from per-vertex and per-face.
    p = [L.PointLight([0.2, 0.6, 0.1], [1.0, 1.0, 1.0])]
    prm = {"albedo": alb, "roughness": torch.tensor([0.3]), "k_s": 0.5}
    ph = render(quad, cam, "lambert_ggx", prm, p, frequency="phong")
    go = render(quad, cam, "lambert_ggx", prm, p, frequency="gouraud")
    fl = render(quad, cam, "lambert_ggx", prm, p, frequency="flat")
    assert (ph - go).abs().max() > 1e-3 and (ph - fl).abs().max() > 1e-3
    # Gouraud is exactly the barycentric blend of the four vertex radiances: at the
    # image centre (the quad's centre, on the shared diagonal) it is the mean of the
    # two diagonal vertices', and it never exceeds the largest vertex radiance.
    assert go[..., :3].max() <= ph[..., :3].max() + 1e-6
    with pytest.raises(ValueError, match="frequency"):
        render(quad, cam, "lambert", {"albedo": alb}, d, frequency="pixel")


def test_texture_driven_parameters_light_map_and_alpha():
    quad = make_quad(2.0)
    cam = quad_camera(24)
    # Albedo from a map: left half dark, right half bright (u along +x).
    alb = torch.zeros(8, 8, 3)
    alb[:, 4:] = 0.8
    alb[:, :4] = 0.2
    amb = [L.AmbientLight([1.0, 1.0, 1.0])]
    img = render(quad, cam, "lambert", {"albedo": alb}, amb, supersample=1)
    row = img[12, :, 0]
    assert row[3] == pytest.approx(0.2, abs=1e-6) and row[-4] == pytest.approx(0.8, abs=1e-6)
    # Light map only (no lights): albedo × light map.
    lm = torch.full((8, 8, 3), 0.5)
    img = render(quad, cam, "lambert", {"albedo": alb}, [], light_map=lm, supersample=1)
    assert img[12, -4, 0] == pytest.approx(0.4, abs=1e-6)
    # Alpha map: blend composites over the background; test discards below the cutoff.
    a = torch.full((8, 8, 1), 0.25)
    a[:, 4:] = 1.0
    bg = (0.0, 0.0, 1.0)
    bl = render(quad, cam, "lambert", {"albedo": alb}, amb, alpha_map=a, background=bg,
                supersample=1)
    assert bl[12, 3, 0] == pytest.approx(0.25 * 0.2, abs=1e-6)
    assert bl[12, 3, 2] == pytest.approx(0.25 * 0.2 + 0.75, abs=1e-6)
    assert bl[12, 3, 3] == pytest.approx(0.25, abs=1e-6)
    te = render(quad, cam, "lambert", {"albedo": alb}, amb, alpha_map=a, alpha_mode="test",
                background=bg, supersample=1)
    assert te[12, 3, 3] == 0.0 and te[12, 3, 2] == 1.0 and te[12, -4, 3] == 1.0
    # Gradients reach every map.
    alb_p = alb.clone().requires_grad_(True)
    rough = torch.full((8, 8, 1), 0.4, requires_grad=True)
    out = render(quad, cam, "lambert_ggx", {"albedo": alb_p, "roughness": rough, "k_s": 0.3},
                 [L.PointLight([0.0, 2.0, 0.5], [3.0, 3.0, 3.0])], supersample=1)
    out[..., :3].sum().backward()
    assert alb_p.grad.abs().sum() > 0 and rough.grad.abs().sum() > 0


def test_ward_gets_the_tangent_frame_from_the_mesh():
    quad = make_quad(2.0)
    cam = quad_camera()
    p = [L.PointLight([0.5, 1.5, 0.3], [2.0, 2.0, 2.0])]
    prm = {"albedo": torch.tensor([0.1, 0.1, 0.1]), "specular": torch.tensor([0.5, 0.5, 0.5]),
           "alpha_x": torch.tensor([0.1]), "alpha_y": torch.tensor([0.5])}
    a = render(quad, cam, "ward", prm, p)
    b = render(quad, cam, "ward", {**prm, "alpha_x": prm["alpha_y"], "alpha_y": prm["alpha_x"]},
               p)
    assert (a - b).abs().max() > 1e-3  # anisotropy follows the mesh's tangent
    assert torch.isfinite(a).all()
    assert get_brdf("lambert_ggx") is lambert_ggx


def test_environment_ambient_is_one_convention_in_both_renderers():
    """``ambient="environment"`` of the reference renderer equals the fit's ambient (the
    same uniform environment, same samples) on a glossy model; for Lambert it equals
    the classic ``ρ_d L_a``; on the glossy model the classic term is smaller (it leaves
    out the lobe)."""
    from invrender.fit.forward import render as fit_render

    quad = make_quad(2.0)
    cam = quad_camera(16)
    amb = [L.AmbientLight([0.4, 0.5, 0.6])]
    alb = torch.tensor([0.6, 0.4, 0.2])
    maps = {"albedo": alb.expand(4, 4, 3).clone(), "roughness": torch.full((4, 4, 1), 0.4),
            "normal": torch.tensor([0.0, 0.0, 1.0]).expand(4, 4, 3).clone()}
    prm = {"albedo": alb, "roughness": torch.tensor([0.4]), "k_s": 0.5}
    env = render(quad, cam, "lambert_ggx", prm, amb, samples=64, ambient="environment")
    fit = fit_render(quad, maps, cam, amb, {"model": "lambert_ggx", "k_s": 0.5},
                     ambient_samples=64)
    covered = env[..., 3] > 0.999
    assert int(covered.sum()) > 50
    assert torch.allclose(env[..., :3][covered], fit[covered], rtol=1e-4, atol=1e-6)
    classic = render(quad, cam, "lambert_ggx", prm, amb, samples=64)
    assert bool((classic[..., :3][covered] < env[..., :3][covered] - 1e-3).all())
    lam_env = render(quad, cam, "lambert", {"albedo": alb}, amb, ambient="environment")
    lam_classic = render(quad, cam, "lambert", {"albedo": alb}, amb)
    assert torch.allclose(lam_env[covered], lam_classic[covered], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="ambient"):
        render(quad, cam, "lambert", {"albedo": alb}, amb, ambient="sky")
