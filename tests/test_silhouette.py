"""Relief silhouettes (:mod:`invrender.mapping.silhouette`): when the shell is drawn,
the shell-to-base mapping against the geometry of the eye ray, the chart test, and the
twin and the viewer drawing relief past a quad's far edge at a grazing view (closer to
the displaced geometry's outline than the base alone), the two matching."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export import export_package, load_package
from invrender.mapping.frame import surface_frame
from invrender.mapping.relief import height_ray
from invrender.mapping.silhouette import (
    draws_silhouettes,
    inside_chart,
    is_planar,
    shell_offset,
    shell_to_base,
)
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.models import Material
from invrender.shading.settings import ReliefSettings
from invrender.viewer import Viewer
from tests.gl_utils import psnr_peak
from tests.meshes import grid_mesh, sphere_point
from tests.test_viewer_relief import LIGHTS, SETTINGS, SIZE, camera, export, relief_maps, twin

GRAZING = 80.0


def with_silhouettes(mode: str):
    return dataclasses.replace(SETTINGS, relief=dataclasses.replace(SETTINGS.relief,
                                                                     silhouettes=mode))


@pytest.fixture(scope="module")
def bumpy(tmp_path_factory):
    return load_package(export(tmp_path_factory.mktemp("silhouette") / "bumpy", relief_maps()))


def test_auto_draws_silhouettes_on_planar_untiled_meshes_only():
    quad = make_quad(2.0)
    assert is_planar(quad) and draws_silhouettes("auto", quad)
    sphere = grid_mesh(sphere_point, 12, 8)
    assert not is_planar(sphere) and not draws_silhouettes("auto", sphere)
    assert draws_silhouettes("on", sphere) and not draws_silhouettes("off", quad)
    tiled = Mesh.from_arrays(quad.positions, quad.faces, quad.uvs * 2.0, quad.normals)
    assert not draws_silhouettes("auto", tiled)
    bent = Mesh.from_arrays(quad.positions + torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0],
                                                           [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
                            quad.faces, quad.uvs, quad.normals)
    assert not is_planar(bent)  # normals agree, the positions do not
    assert shell_offset(0.2, 0.05) == pytest.approx(0.15) and shell_offset(0.2, 0.3) < 0
    with pytest.raises(ValueError, match="silhouettes"):
        draws_silhouettes("sometimes", quad)
    with pytest.raises(InvrenderError, match="silhouettes") as e:
        ReliefSettings(silhouettes="maybe")
    assert "\n" not in str(e.value)


def test_a_shell_sample_maps_to_where_its_eye_ray_crosses_the_base():
    """On the quad ``y = 0`` (u = (x + 1)/2, v = (z + 1)/2): points ``offset`` above
    it, seen from an eye, map to the crossing of the line eye → point with ``y = 0``."""
    g = torch.Generator().manual_seed(0)
    n = 64
    xz = torch.rand(n, 2, generator=g, dtype=torch.float64) * 1.6 - 0.8
    offset = 0.13
    shell = torch.stack([xz[:, 0], torch.full((n,), offset, dtype=torch.float64), xz[:, 1]], 1)
    eye = torch.tensor([0.3, 0.9, 2.5], dtype=torch.float64)
    view = torch.nn.functional.normalize(eye - shell, dim=-1)
    frame = surface_frame(torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64).expand(n, 3),
                          torch.tensor([[1.0, 0.0, 0.0, 1.0]], dtype=torch.float64).expand(n, 4))
    uv_s = torch.stack([(xz[:, 0] + 1) / 2, (xz[:, 1] + 1) / 2], 1)
    metric = torch.tensor([[0.5, 0.0], [0.0, -0.5]], dtype=torch.float64).expand(n, 2, 2)
    # the bitangent is N x T = -z here, so a step along B lowers v
    ray = height_ray(frame, view, uv_s, metric, lambda uv: torch.zeros(len(uv), 1), 0.2, 0.0)
    uv0, p0 = shell_to_base(uv_s, shell, view, ray.slope, ray.view_z, offset)
    t = shell[:, 1] / (shell[:, 1] - eye[1])  # shell + t (eye - shell) has y = 0
    want = shell + t[:, None] * (eye - shell)
    torch.testing.assert_close(p0, want, atol=1e-12, rtol=0)
    torch.testing.assert_close(uv0, torch.stack([(want[:, 0] + 1) / 2, (want[:, 2] + 1) / 2], 1),
                               atol=1e-12, rtol=0)


def test_inside_chart_is_the_unit_square_on_covered_texels():
    mask = torch.ones(4, 4, dtype=torch.bool)
    mask[:, 2:] = False  # the layout covers the left half
    uv = torch.tensor([[0.1, 0.5], [0.49, 0.99], [0.6, 0.5], [-0.01, 0.5], [0.2, 1.01],
                       [0.0, 0.0]])
    assert inside_chart(uv, mask).tolist() == [True, True, False, False, False, True]


def _coverage_error(image: np.ndarray, truth: np.ndarray) -> float:
    return float(np.abs(image[..., 3] - truth[..., 3]).sum())


def test_the_twin_draws_relief_past_the_far_edge(bumpy):
    cam = camera(GRAZING)
    base = twin(bumpy, cam, "relief_shadow", with_silhouettes("off"))
    shell = twin(bumpy, cam, "relief_shadow", with_silhouettes("on"))
    displaced = twin(bumpy, cam, "displacement", SETTINGS)
    assert (shell[..., 3] >= base[..., 3] - 1e-6).all()
    assert shell[..., 3].sum() > base[..., 3].sum() + 50  # pixels of relief past the edge
    assert _coverage_error(shell, displaced) < 0.7 * _coverage_error(base, displaced)
    # where both cover a pixel fully, shell and base rays are the same rays
    full = (base[..., 3] == 1) & (shell[..., 3] == 1)
    assert np.percentile(np.abs(base - shell)[full][:, :3], 99) < 1e-5
    # a relief wholly below the mesh (b >= s) has no shell
    low = twin(bumpy, cam, "relief", with_silhouettes("on"), bias=bumpy.height_scale)
    assert np.array_equal(low, twin(bumpy, cam, "relief", with_silhouettes("off"),
                                    bias=bumpy.height_scale))


@pytest.mark.gl
@pytest.mark.parametrize("technique", ["pom", "relief_shadow"])
def test_the_viewer_draws_the_shell_as_its_twin(gl_ctx, bumpy, technique):
    cam = camera(GRAZING)
    with Viewer(bumpy, SIZE, SIZE, SETTINGS, ctx=gl_ctx) as viewer:
        gl = viewer.render_rgba(cam, LIGHTS, technique)
        viewer.settings = with_silhouettes("off")
        gl_base = viewer.render_rgba(cam, LIGHTS, technique)
    ref = twin(bumpy, cam, technique, SETTINGS)
    assert psnr_peak(gl[..., :3], ref[..., :3]) >= 40.0
    assert np.abs(gl[..., 3] - ref[..., 3]).sum() < 8.0  # a few edge samples
    assert gl[..., 3].sum() > gl_base[..., 3].sum() + 50


@pytest.mark.gl
def test_the_viewer_starts_at_the_packages_height_bias(gl_ctx, tmp_path):
    quad = make_quad(2.0)
    maps = relief_maps()
    export_package(tmp_path / "p", quad, maps, Material("lambert_ggx", {"k_s": 0.3}), 0.2,
                   height_bias=0.07)
    pkg = load_package(tmp_path / "p")
    with Viewer(pkg, 16, 16, SETTINGS, ctx=gl_ctx) as viewer:
        assert viewer.parallax_bias == pytest.approx(0.07)
