"""``RenderSettings.tangent_frame``: with ``"face"`` a normal map is applied in Mitsuba 3's
``normalmap`` frame (each face's own ``∂p/∂u``, made orthogonal to the interpolated
normal), which on a curved mesh differs from the interpolated per-vertex tangents
(``"vertex"``, glTF's and the viewer's frame) by up to a few degrees. Against Mitsuba's
render of the same normal-mapped sphere and torus the face frame matches closer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_erosion

from invrender.data.mitsuba_scene import RenderJob, render_frames
from invrender.errors import InvrenderError
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render as render_image
from invrender.scene import Camera, PointLight, look_at
from invrender.shading import RenderSettings
from tests import mitsuba_utils
from tests.test_render_mitsuba import MATERIAL, quad_maps, torus, uv_sphere


def _psnr(ours: np.ndarray, theirs: np.ndarray, mask: np.ndarray) -> float:
    peak = float(np.percentile(theirs[mask], 99.5))
    mse = float(np.mean((ours[mask] - theirs[mask]) ** 2))
    return 10.0 * math.log10(peak ** 2 / max(mse, 1e-30))


@pytest.mark.mitsuba
@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_the_face_frame_is_mitsubas_normalmap_frame(name):
    mitsuba_utils.require_mitsuba()
    mesh = uv_sphere() if name == "sphere" else torus()
    maps = quad_maps(mesh, 64, 0.03, seed=5)
    cam = Camera.from_fov(look_at([0.8, 1.6, 3.2], [0.0, 0.0, 0.0]), 96, 96, 45.0)
    light = PointLight([1.5, 2.5, 2.0], [8.0, 8.0, 8.0])
    theirs = render_frames(mesh, maps, MATERIAL, [cam], [RenderJob(0, [light])], spp=256,
                           seed=2)[0]
    got = {}
    for frame in ("vertex", "face"):
        settings = RenderSettings(supersample=4, tangent_frame=frame, shadows="off")
        got[frame] = render_image(mesh, cam, [light], MATERIAL, maps.as_dict(),
                                  settings)[..., :3].numpy()
    covered = (got["vertex"].sum(-1) > 0) & (theirs.sum(-1) > 0)
    interior = binary_erosion(covered, iterations=2)
    assert interior.mean() > 0.15
    vertex, face = (_psnr(got[k], theirs, interior) for k in ("vertex", "face"))
    print(f"\n[{name}] interior PSNR against Mitsuba: vertex frame {vertex:.2f} dB, "
          f"face frame {face:.2f} dB")
    # measured: sphere 52.99 -> 68.22 dB, torus 62.51 -> 64.40 dB
    assert face >= vertex + (10.0 if name == "sphere" else 1.0)
    assert face >= 60.0


def test_the_face_frame_is_each_faces_dp_du():
    """On every sample the face frame's tangent is its face's ``∂p/∂u`` made orthogonal
    to the normal (the vertex frame's is not, on a curved mesh); the normal and the
    handedness are the vertex frame's."""
    mesh = uv_sphere(12, 24)
    cam = Camera.from_fov(look_at([0.5, 1.0, 3.0], [0.0, 0.0, 0.0]), 48, 48, 45.0)
    vertex = build_gbuffer(mesh, cam, 1)
    face = build_gbuffer(mesh, cam, 1, tangent_frame="face")
    assert torch.equal(face.face, vertex.face)
    assert torch.allclose(face.frame.normal, vertex.frame.normal)
    p, f, uv = mesh.positions.double(), mesh.faces, mesh.uvs.double()
    e1, e2 = p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    d1, d2 = uv[f[:, 1]] - uv[f[:, 0]], uv[f[:, 2]] - uv[f[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    dpdu = ((e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None])[face.face]
    n = face.frame.normal.double()
    want = torch.nn.functional.normalize(dpdu - n * (n * dpdu).sum(-1, keepdim=True), dim=-1)
    assert torch.allclose(face.frame.tangent.double(), want, atol=1e-5)
    apart = torch.rad2deg(torch.acos((vertex.frame.tangent * face.frame.tangent).sum(-1)
                                     .clamp(-1, 1)))
    assert float(apart.max()) > 1.0
    handed = (torch.linalg.cross(face.frame.normal, face.frame.tangent, dim=-1)
              * face.frame.bitangent).sum(-1)
    handed_v = (torch.linalg.cross(vertex.frame.normal, vertex.frame.tangent, dim=-1)
                * vertex.frame.bitangent).sum(-1)
    assert torch.equal(torch.sign(handed), torch.sign(handed_v))


def test_an_unknown_tangent_frame_is_refused():
    mesh = uv_sphere(6, 12)
    cam = Camera.from_fov(look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0]), 8, 8, 45.0)
    with pytest.raises(ValueError, match="tangent_frame"):
        build_gbuffer(mesh, cam, 1, tangent_frame="mikktspace")
    with pytest.raises(InvrenderError, match="tangent_frame"):
        RenderSettings(tangent_frame="mikktspace")
