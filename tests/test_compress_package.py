"""Block-compressed maps in the package (``invrender.export.dds``: BC1 colour, BC5
normals, DDS files with full mip chains) and the viewer's compressed upload, with the
quality loss measured against the float maps."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from invrender.data.procedural import procedural_maps
from invrender.errors import InvrenderError
from invrender.export import ExportOptions, export_package, load_package
from invrender.export.dds import (
    FORMATS,
    compress_map,
    compressible_maps,
    dds_bytes,
    read_dds,
    write_dds,
)
from invrender.io import linear_to_srgb, read_json
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import affine_metric
from invrender.ops.compress import decode_bc1, decode_normals_bc5
from invrender.ops.metrics import angular_error_deg
from invrender.ops.texture import build_mips, mip_sizes
from invrender.scene.camera import Camera, look_at
from invrender.scene.mesh import make_quad
from invrender.shading.models import Material, get_model
from invrender.shading.settings import RenderSettings
from invrender.viewer import Viewer, view_package
from tests.gl_utils import psnr_peak
from tests.test_viewer import LIGHTS, MODEL, bumpy_maps

MATERIAL = Material(MODEL, {"k_s": 0.3})

COMPRESS = ExportOptions(compress=True)


def demo_maps(res: int):
    """The demo's procedural maps (tiles with noise, bricks) on the 2 × 2 quad."""
    metric = affine_metric((2.0, 2.0), (res, res))
    return procedural_maps(res, lambda h: normal_from_height(h, 0.05, metric), seed=0)


@pytest.fixture(scope="module")
def bumpy_package(tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "pkg"
    export_package(out, make_quad(2.0), demo_maps(128), MATERIAL, 0.05, options=COMPRESS)
    return load_package(out)


# --------------------------------------------------------------------------- files


def test_what_is_compressed():
    assert compressible_maps(get_model(MODEL), ["albedo", "roughness", "height", "normal"]) \
        == {"albedo": "BC1_UNORM_SRGB", "normal": "BC5_UNORM"}
    phong = get_model("phong")
    names = [p.name for p in phong.params] + ["normal"]
    assert compressible_maps(phong, names) == {"albedo": "BC1_UNORM_SRGB",
                                               "specular": "BC1_UNORM", "normal": "BC5_UNORM"}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_dds_round_trip_and_header(tmp_path, fmt):
    g = torch.Generator().manual_seed(0)
    img = torch.rand(21, 37, 3, generator=g)
    if fmt == "BC5_UNORM":
        img = torch.nn.functional.normalize(img - torch.tensor([0.5, 0.5, -1.0]), dim=-1)
    cm = compress_map(img, fmt)
    assert cm.sizes == tuple(mip_sizes((21, 37))) and cm.sizes[-1] == (1, 1)
    assert [tuple(lv.shape[:2]) for lv in cm.levels] == [(-(-h // 4), -(-w // 4))
                                                         for h, w in cm.sizes]
    path = tmp_path / "m.dds"
    write_dds(path, cm)
    data = path.read_bytes()
    assert data[:4] == b"DDS " and data[84:88] == b"DX10"
    assert struct.unpack_from("<3I", data, 8) == (0x1 | 0x2 | 0x4 | 0x1000 | 0x20000 | 0x80000,
                                                  21, 37)
    assert struct.unpack_from("<I", data, 28)[0] == len(cm.levels)
    assert struct.unpack_from("<I", data, 128)[0] == FORMATS[fmt][0]
    back = read_dds(path)
    assert back.format == fmt and back.sizes == cm.sizes
    assert all(torch.equal(a, b) for a, b in zip(back.levels, cm.levels, strict=True))
    # each level encodes the box-downsampled float map
    lv = build_mips(img)[2]
    if fmt == "BC5_UNORM":
        got = decode_normals_bc5(back.levels[2], cm.sizes[2])
        assert angular_error_deg(got, lv / lv.norm(dim=-1, keepdim=True)).mean() < 2.0
    else:
        want = torch.from_numpy(linear_to_srgb(lv.numpy())) if fmt.endswith("SRGB") else lv
        assert (decode_bc1(back.levels[2], cm.sizes[2]) - want).abs().mean() < 0.03


def test_read_dds_accepts_the_legacy_fourcc(tmp_path):
    cm = compress_map(torch.rand(8, 8, 3), "BC1_UNORM")
    data = bytearray(dds_bytes(cm))
    legacy = data[:84] + b"DXT1" + data[88:128] + data[148:]
    (tmp_path / "a.dds").write_bytes(bytes(legacy))
    back = read_dds(tmp_path / "a.dds")
    assert back.format == "BC1_UNORM" and torch.equal(back.levels[0], cm.levels[0])


def test_malformed_dds_is_a_one_line_error(tmp_path):
    good = dds_bytes(compress_map(torch.rand(16, 16, 3), "BC1_UNORM"))
    bad_format = bytearray(good)
    struct.pack_into("<I", bad_format, 128, 98)  # BC7
    cases = {"truncated": good[:-5], "header_only": good[:60], "garbage": b"\x00" * 300,
             "longer": good + b"\x00", "other_format": bytes(bad_format)}
    for name, data in cases.items():
        path = tmp_path / f"{name}.dds"
        path.write_bytes(data)
        with pytest.raises(InvrenderError) as e:
            read_dds(path)
        assert "\n" not in str(e.value) and path.name in str(e.value), name
    with pytest.raises(InvrenderError, match="cannot read"):
        read_dds(tmp_path / "missing.dds")


def test_package_holds_the_compressed_maps(tmp_path):
    out = tmp_path / "pkg"
    manifest = export_package(out, make_quad(2.0), bumpy_maps(16), MATERIAL, 0.1, options=COMPRESS)
    assert manifest["files"]["compressed"] == {"albedo": "albedo.bc1.dds",
                                               "normal": "normal.bc5.dds"}
    entry = read_json(out / "manifest.json")["compressed"]["maps"]["normal"]
    assert entry == {"file": "normal.bc5.dds", "format": "BC5_UNORM", "levels": 5,
                     "size": [16, 16]}
    pkg = load_package(out)
    assert {k: cm.format for k, cm in pkg.compressed.items()} == {
        "albedo": "BC1_UNORM_SRGB", "normal": "BC5_UNORM"}
    assert not list(out.glob(".*"))  # no temporary files left
    # a corrupt file is a one-line error at load
    (out / "albedo.bc1.dds").write_bytes(b"DDS " + b"\x00" * 10)
    with pytest.raises(InvrenderError) as e:
        load_package(out)
    assert "\n" not in str(e.value) and "albedo.bc1.dds" in str(e.value)
    assert load_package(out, compressed=False).compressed == {}  # float maps only
    # re-exported without compression: the old DDS files go with the old package
    manifest = export_package(out, make_quad(2.0), bumpy_maps(16), MATERIAL, 0.1)
    assert "compressed" not in manifest and not list(out.glob("*.dds"))
    assert load_package(out).compressed == {}


def test_manifest_size_must_match_the_float_map(tmp_path):
    out = tmp_path / "pkg"
    export_package(out, make_quad(2.0), bumpy_maps(16), MATERIAL, 0.1, options=COMPRESS)
    write_dds(out / "normal.bc5.dds", compress_map(bumpy_maps(8).normal, "BC5_UNORM"))
    with pytest.raises(InvrenderError, match="normal.bc5.dds holds BC5_UNORM"):
        load_package(out)


# --------------------------------------------------------------------------- quality


def test_map_errors_of_the_compressed_package(bumpy_package):
    """The maps' own loss at level 0 (printed; the README quotes it)."""
    albedo = bumpy_package.maps["albedo"]
    cm = bumpy_package.compressed["albedo"]
    srgb = torch.from_numpy(linear_to_srgb(albedo.numpy()))
    got = decode_bc1(cm.levels[0], cm.size)
    rmse8 = float(((got - srgb) ** 2).mean().sqrt()) * 255
    n = bumpy_package.maps["normal"]
    ang = angular_error_deg(decode_normals_bc5(bumpy_package.compressed["normal"].levels[0],
                                               n.shape[:2]), n)
    print(f"BC1 albedo RMSE {rmse8:.2f} (8-bit sRGB steps); BC5 normals angular error "
          f"mean {ang.mean():.3f} deg, max {ang.max():.2f} deg")
    assert rmse8 < 4.0
    assert ang.mean() < 0.8 and ang.max() < 10.0


def _render_pair(package, ctx, camera, settings):
    out = {}
    for compressed in (False, True):
        with Viewer(package, camera.width, camera.height, settings, ctx=ctx,
                    compressed_textures=compressed) as viewer:
            out[compressed] = viewer.render(camera, LIGHTS, "normal")
            info = viewer.last_info
        assert set(info["textures"].values()) == (
            {"float", "BC1_UNORM_SRGB", "BC5_UNORM"} if compressed else {"float"})
    return out[True], out[False]


@pytest.mark.gl
def test_viewer_with_compressed_textures_matches_the_float_maps(gl_ctx, bumpy_package):
    """Compressed vs float textures, the same viewer: close up (level 0 magnified) and
    from afar (the file's mip chain, trilinear + anisotropic)."""
    near = Camera.from_fov(look_at((0.4, 1.3, 1.0)), 128, 128, 50.0)
    far = Camera.from_fov(look_at((1.5, 6.0, 5.0)), 128, 128, 30.0)
    settings = RenderSettings(supersample=2)
    figures = {}
    for name, cam in (("near", near), ("far", far)):
        got, want = _render_pair(bumpy_package, gl_ctx, cam, settings)
        figures[name] = psnr_peak(got, want)
    print("viewer, compressed vs float textures: " +
          ", ".join(f"{k} PSNR {v:.2f} dB" for k, v in figures.items()))
    assert min(figures.values()) >= 35.0


@pytest.mark.gl
def test_unsupported_formats_fall_back_to_the_float_maps(gl_ctx, bumpy_package, tmp_path,
                                                         monkeypatch, capsys):
    from invrender.viewer import textures

    cam = Camera.from_fov(look_at((0.4, 1.3, 1.0)), 48, 48, 50.0)
    with Viewer(bumpy_package, 48, 48, ctx=gl_ctx, compressed_textures=False) as viewer:
        want = viewer.render(cam, LIGHTS, "normal")
    monkeypatch.setattr(textures, "supported_compressed_formats", lambda ctx: {"BC1_UNORM"})
    with Viewer(bumpy_package, 48, 48, ctx=gl_ctx) as viewer:
        got = viewer.render(cam, LIGHTS, "normal")
        assert set(viewer.last_info["textures"].values()) == {"float"}
        note = viewer.compressed_note
    printed = capsys.readouterr().out.strip()
    assert printed.count("\n") == 0 and "BC1_UNORM_SRGB, BC5_UNORM" in printed
    assert note in printed and "uploaded uncompressed" in note
    np.testing.assert_array_equal(got, want)
    written = view_package(bumpy_package.path, [cam], LIGHTS, tmp_path / "view",
                           techniques=("normal",), timing_frames=1)
    info = json.loads(written["info"].read_text())
    assert info["compressed_fallback"] == note
    assert set(info["textures"].values()) == {"float"}
    monkeypatch.undo()
    written = view_package(bumpy_package, [cam], LIGHTS, tmp_path / "view2",
                           techniques=("normal",), timing_frames=1)
    info = json.loads(written["info"].read_text())
    assert info["compressed_fallback"] is None and info["package"] == str(bumpy_package.path)
    assert info["textures"]["normal"] == "BC5_UNORM"
