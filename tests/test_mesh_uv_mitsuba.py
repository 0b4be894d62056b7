"""``load_mesh`` reads a file's texture coordinates, and computes the normals a file lacks,
as Mitsuba 3's own loaders do: the uv and shading normals that Mitsuba's ``obj`` and
``ply`` plugins give each pixel (its ``aov`` integrator) equal those of the mesh that
``load_mesh`` read from the same file and handed to Mitsuba in memory, so a dataset
rendered from the file sees the fit's texels and normals. glTF's uv are checked against
the file's own accessor (v down by that format's definition)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.data.mitsuba_scene import mitsuba_mesh, scene_points, sensor_dict
from invrender.scene import Camera, Mesh, load_mesh, look_at
from tests import mitsuba_utils

# an asymmetric uv layout on a bent quad: a flip of u or v shows
_POSITIONS = np.array([[-1, -1, 0], [1, -1, 0.2], [1, 1, 0], [-1, 1, -0.1]], float)
_FILE_UV = np.array([[0.1, 0.05], [0.9, 0.2], [0.8, 0.95], [0.15, 0.7]])
_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def _write_obj(path: Path) -> None:
    lines = [f"v {x} {y} {z}" for x, y, z in _POSITIONS]
    lines += [f"vt {u} {v}" for u, v in _FILE_UV]
    lines += ["vn 0 0 1"]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}/1" for i in f) for f in _FACES]
    path.write_text("\n".join(lines) + "\n")


def _write_ply(path: Path, names: tuple[str, str]) -> None:
    head = ["ply", "format ascii 1.0", f"element vertex {len(_POSITIONS)}",
            "property float x", "property float y", "property float z",
            f"property float {names[0]}", f"property float {names[1]}",
            f"element face {len(_FACES)}", "property list uchar int vertex_indices",
            "end_header"]
    rows = [f"{p[0]} {p[1]} {p[2]} {t[0]} {t[1]}" for p, t in zip(_POSITIONS, _FILE_UV,
                                                                strict=True)]
    rows += [f"3 {a} {b} {c}" for a, b, c in _FACES]
    path.write_text("\n".join(head + rows) + "\n")


def _aov_image(mi, shape: dict, mesh: Mesh, aov: str = "uv:uv", size: int = 48
               ) -> np.ndarray:
    """``[H, W, C]`` Mitsuba's ``aov`` at each pixel centre of a fixed camera."""
    cam = Camera.from_fov(look_at([0.3, 0.2, 3.0], [0.0, 0.0, 0.0]), size, size * 3 // 4,
                          50.0)
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": aov},
                          "sensor": sensor_dict(mi, cam, 1, points=scene_points(mesh)),
                          "shape": shape})
    return np.array(mi.render(scene))


def _assert_same_uv(mi, shape: dict, mesh: Mesh) -> None:
    theirs = _aov_image(mi, shape, mesh)[..., :2]
    ours = _aov_image(mi, mitsuba_mesh(mi, mesh, None), mesh)[..., :2]
    hit = (np.abs(theirs).sum(-1) > 0) & (np.abs(ours).sum(-1) > 0)
    assert hit.mean() > 0.3
    assert np.abs(theirs[hit] - ours[hit]).max() < 1e-5


@pytest.mark.mitsuba
def test_an_obj_reads_as_mitsubas_obj_plugin(tmp_path):
    mi = mitsuba_utils.require_mitsuba()
    path = tmp_path / "quad.obj"
    _write_obj(path)
    mesh = load_mesh(path)
    want = np.stack([_FILE_UV[:, 0], 1 - _FILE_UV[:, 1]], -1)  # vt has v up
    assert np.allclose(np.sort(mesh.uvs.numpy(), 0), np.sort(want, 0), atol=1e-6)
    _assert_same_uv(mi, {"type": "obj", "filename": str(path), "face_normals": True}, mesh)


@pytest.mark.mitsuba
@pytest.mark.parametrize("names", [("u", "v"), ("s", "t"), ("texture_u", "texture_v")])
def test_a_ply_reads_as_mitsubas_ply_plugin(tmp_path, names):
    mi = mitsuba_utils.require_mitsuba()
    path = tmp_path / "quad.ply"
    _write_ply(path, names)
    mesh = load_mesh(path)
    assert np.allclose(mesh.uvs.numpy(), _FILE_UV, atol=1e-6)  # as stored
    _assert_same_uv(mi, {"type": "ply", "filename": str(path), "face_normals": True}, mesh)


def _bumpy_sphere(path: Path) -> None:
    """A coarse, uneven closed mesh (its vertex normals depend on the weighting) with uv,
    written as OBJ or PLY (by ``path``'s suffix) without normals."""
    trimesh = pytest.importorskip("trimesh")
    ico = trimesh.creation.icosphere(subdivisions=2)
    u = np.asarray(ico.vertices)
    p = u * (1 + 0.15 * np.sin(3 * u[:, :1]) * np.cos(2 * u[:, 1:2]))
    uv = 0.5 + 0.5 * u[:, :2]
    if path.suffix == ".obj":
        lines = [f"v {x} {y} {z}" for x, y, z in p] + [f"vt {a} {b}" for a, b in uv]
        lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in f) for f in ico.faces]
    else:
        lines = ["ply", "format ascii 1.0", f"element vertex {len(p)}", "property float x",
                 "property float y", "property float z", "property float u",
                 "property float v", f"element face {len(ico.faces)}",
                 "property list uchar int vertex_indices", "end_header"]
        lines += [f"{a[0]} {a[1]} {a[2]} {b[0]} {b[1]}" for a, b in zip(p, uv, strict=True)]
        lines += [f"3 {a} {b} {c}" for a, b, c in ico.faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.mitsuba
@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_normals_a_file_lacks_are_mitsubas(tmp_path, suffix):
    """Angle-weighted, as Mitsuba's loaders compute them (area weighting was 0.4° off on
    average, 1.3° at worst, on this mesh)."""
    mi = mitsuba_utils.require_mitsuba()
    path = tmp_path / f"bumpy{suffix}"
    _bumpy_sphere(path)
    mesh = load_mesh(path)
    shape = {"type": suffix[1:], "filename": str(path)}
    theirs = _aov_image(mi, shape, mesh, "n:sh_normal", 96)
    ours = _aov_image(mi, mitsuba_mesh(mi, mesh, None), mesh, "n:sh_normal", 96)
    hit = (np.abs(theirs).sum(-1) > 0) & (np.abs(ours).sum(-1) > 0)
    assert hit.mean() > 0.2
    cos = (theirs[hit] * ours[hit]).sum(-1) / (np.linalg.norm(theirs[hit], axis=-1)
                                              * np.linalg.norm(ours[hit], axis=-1))
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    assert angle.max() < 0.1, (angle.mean(), angle.max())


def _glb_texcoords(path: Path) -> np.ndarray:
    """``[N, 2]`` TEXCOORD_0 of a GLB's first primitive, read from its binary chunk."""
    data = path.read_bytes()
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    binary = data[20 + json_len + 8:]
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    assert acc["componentType"] == 5126 and view.get("byteStride", 8) == 8  # float32 vec2
    return np.frombuffer(binary, "<f4", acc["count"] * 2, start).reshape(-1, 2)


def test_a_glb_reads_its_texcoords_as_stored(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    tm = trimesh.Trimesh(_POSITIONS, _FACES, process=False,
                         visual=trimesh.visual.TextureVisuals(uv=_FILE_UV))
    path = tmp_path / "quad.glb"
    tm.export(path)
    mesh = load_mesh(path)
    stored = _glb_texcoords(path)
    assert mesh.uvs.shape == (len(stored), 2)
    assert torch.allclose(mesh.uvs.double(), torch.from_numpy(stored.copy()).double(), atol=1e-6)
