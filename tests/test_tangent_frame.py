"""``RenderSettings.tangent_frame``: with ``"face"`` a normal map is applied in Mitsuba 3's
``normalmap`` frame (each face's own ``∂p/∂u``, made orthogonal to the interpolated
normal), which on a curved mesh differs from the interpolated per-vertex tangents
(``"vertex"``, glTF's and the viewer's frame) by up to a few degrees. Against Mitsuba's
render of the same normal-mapped sphere and torus the face frame matches closer. The
frame's two implementations (the G-buffer's per-sample face tangents, used by the fit;
:meth:`Mesh.with_face_tangents`, used by ``render``, the viewer and the package) agree;
a height's world normals do not depend on the frame when the metric follows it; a
package records its frame and the viewer draws it so."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_erosion

from invrender.data.mitsuba_scene import RenderJob, render_frames
from invrender.errors import InvrenderError
from invrender.export import ExportOptions, export_package, load_package
from invrender.io import read_json, write_json
from invrender.mapping.frame import surface_frame
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import texel_metric
from invrender.ops.raster import interpolate, rasterize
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


def test_the_meshs_face_tangents_are_the_gbuffers_face_frame():
    """The fit's G-buffer (per-sample face tangents of the indexed mesh) and
    ``Mesh.with_face_tangents`` (the unwelded mesh drawn with vertex tangents) give the
    same frame at the same samples; the unwelded mesh keeps positions, uv and normals."""
    mesh = uv_sphere(12, 24)
    unwelded = mesh.with_face_tangents()
    f = mesh.faces.reshape(-1)
    assert unwelded.num_faces == mesh.num_faces and len(unwelded.positions) == 3 * len(f) // 3
    assert torch.equal(unwelded.positions, mesh.positions[f])
    assert torch.equal(unwelded.uvs, mesh.uvs[f]) and torch.equal(unwelded.normals, mesh.normals[f])
    cam = Camera.from_fov(look_at([0.5, 1.0, 3.0], [0.0, 0.0, 0.0]), 48, 48, 45.0)
    face = build_gbuffer(mesh, cam, 2, tangent_frame="face")
    drawn = build_gbuffer(unwelded, cam, 2)
    assert torch.equal(face.pixel, drawn.pixel) and torch.equal(face.face, drawn.face)
    for a, b in ((face.frame.tangent, drawn.frame.tangent),
                 (face.frame.bitangent, drawn.frame.bitangent),
                 (face.frame.normal, drawn.frame.normal)):
        assert torch.allclose(a, b, atol=1e-5)


def _texel_frames(mesh, res: int, tangent_frame: str):
    """The frame at each texel centre (the mesh rasterized into uv space)."""
    framed = mesh.with_face_tangents() if tangent_frame == "face" else mesh
    uv = mesh.uvs.double()
    clip = torch.stack([2 * uv[:, 0] - 1, 1 - 2 * uv[:, 1], torch.zeros_like(uv[:, 0]),
                        torch.ones_like(uv[:, 0])], -1)
    rast = rasterize(clip[None], mesh.faces, (res, res))
    attrs = interpolate(torch.cat([framed.normals, framed.tangents], 1).double(), rast,
                        framed.faces)[0]
    return surface_frame(attrs[..., :3], attrs[..., 3:7]), rast.tri_id[0] >= 0


def test_a_heights_world_normals_do_not_depend_on_the_frame():
    """``texel_metric(..., tangent_frame)`` follows the frame: the tangent-space normal
    maps of one height differ between the frames (by the tangents' angle, up to a few
    degrees on a coarse sphere), the world normals they give do not. The vertex metric
    read in the face frame is off by that angle."""
    mesh, res = uv_sphere(12, 24), 64
    h = torch.rand(res, res, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    world, maps = {}, {}
    for frame in ("vertex", "face"):
        metric = texel_metric(mesh, (res, res), frame).to(dtype=torch.float64)
        maps[frame] = normal_from_height(h, 0.05, metric)
        fr, _ = _texel_frames(mesh, res, frame)
        n = maps[frame]
        world[frame] = n[..., :1] * fr.tangent + n[..., 1:2] * fr.bitangent + n[..., 2:] * fr.normal
    fr_face, covered = _texel_frames(mesh, res, "face")
    covered &= fr_face.normal.norm(dim=-1) > 0.5
    apart = torch.rad2deg(torch.acos((maps["vertex"] * maps["face"]).sum(-1).clamp(-1, 1)))
    assert float(apart[covered].max()) > 1.0
    same = torch.rad2deg(torch.acos((world["vertex"] * world["face"]).sum(-1).clamp(-1, 1)))
    assert float(same[covered].max()) < 1e-4
    n = maps["vertex"]  # the vertex metric's map read in the face frame
    mixed = (n[..., :1] * fr_face.tangent + n[..., 1:2] * fr_face.bitangent
             + n[..., 2:] * fr_face.normal)
    off = torch.rad2deg(torch.acos((mixed * world["face"]).sum(-1).clamp(-1, 1)))
    assert float(off[covered].max()) > 1.0


def test_a_package_records_its_frame(tmp_path):
    """``ExportOptions(tangent_frame="face")`` is recorded; the loaded package's
    mesh is the unwelded face-tangent mesh, and so is ``material.glb``'s; a package
    without the key (older) is "vertex", an unknown frame is refused."""
    import trimesh

    mesh = uv_sphere(8, 16)
    maps = quad_maps(mesh, 16, 0.03, seed=1)
    for frame in ("vertex", "face"):
        out = tmp_path / frame
        manifest = export_package(out, mesh, maps, MATERIAL, 0.03,
                                  options=ExportOptions(tangent_frame=frame))
        assert manifest["normal_map"]["tangent_frame"] == frame
        pkg = load_package(out)
        corners = 3 * mesh.num_faces
        assert pkg.mesh.num_faces == mesh.num_faces
        assert (len(pkg.mesh.positions) == corners) == (frame == "face")
        if frame == "face":
            want = mesh.with_face_tangents()
            assert torch.allclose(pkg.mesh.positions, want.positions, atol=1e-6)
            assert torch.allclose(pkg.mesh.tangents, want.tangents, atol=1e-5)
        glb = trimesh.load(out / "material.glb", force="mesh", process=False)
        assert (len(glb.vertices) == corners) == (frame == "face")
    manifest = read_json(tmp_path / "face" / "manifest.json")
    del manifest["normal_map"]["tangent_frame"]
    write_json(tmp_path / "face" / "manifest.json", manifest)
    assert len(load_package(tmp_path / "face").mesh.positions) < 3 * mesh.num_faces
    manifest["normal_map"]["tangent_frame"] = "mikktspace"
    write_json(tmp_path / "face" / "manifest.json", manifest)
    with pytest.raises(InvrenderError, match="tangent_frame"):
        load_package(tmp_path / "face")
    with pytest.raises(InvrenderError, match="tangent_frame"):
        ExportOptions(tangent_frame="mikktspace")


@pytest.mark.gl
def test_the_viewer_draws_a_face_frame_package_in_its_frame(gl_ctx, tmp_path):
    """A normal-mapped sphere exported in the face frame: the viewer matches
    ``render`` with ``tangent_frame="face"``, and not as well the vertex frame's."""
    from invrender.viewer import Viewer
    from tests.gl_utils import psnr_peak

    mesh = uv_sphere(12, 24)
    maps = quad_maps(mesh, 64, 0.04, seed=5)
    export_package(tmp_path / "pkg", mesh, maps, MATERIAL, 0.04,
                   options=ExportOptions(tangent_frame="face"))
    pkg = load_package(tmp_path / "pkg")
    cam = Camera.from_fov(look_at([0.8, 1.6, 3.2], [0.0, 0.0, 0.0]), 64, 64, 45.0)
    lights = [PointLight([1.5, 2.5, 2.0], [8.0, 8.0, 8.0])]
    got = {}
    for frame in ("vertex", "face"):
        settings = RenderSettings(supersample=2, tangent_frame=frame, shadows="off")
        with torch.no_grad():
            got[frame] = render_image(mesh, cam, lights, MATERIAL, maps.as_dict(),
                                      settings).numpy()
    with Viewer(pkg, 64, 64, RenderSettings(supersample=2, shadows="off"),
                ctx=gl_ctx) as viewer:
        rgba = viewer.render_rgba(cam, lights, "normal")
    face, vertex = psnr_peak(rgba, got["face"]), psnr_peak(rgba, got["vertex"])
    print(f"\nviewer of a face-frame package: {face:.2f} dB against the face frame, "
          f"{vertex:.2f} dB against the vertex frame")
    assert face >= 40.0 and face >= vertex + 3.0
