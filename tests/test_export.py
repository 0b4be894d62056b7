"""Export package: round trip, manifest, glb contents and uv orientation, 16-bit height,
user errors, and atomicity of the whole directory (:func:`invrender.io.atomic_directory`)."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

import invrender.export.package as package_mod
from invrender.errors import InvrenderError
from invrender.export import FILES, FORMAT_VERSION, export_package, load_package
from invrender.io import atomic_directory, linear_to_srgb, read_json, read_png, write_json
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import affine_metric
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import Mesh
from invrender.shading.models import Material
from invrender.shading.settings import AlphaSettings

MATERIAL = Material("lambert_ggx", {"k_s": 0.25})
HEIGHT_SCALE = 0.03


def wavy_mesh(n: int = 4) -> Mesh:
    """An ``n × n``-vertex grid over [-1, 1]² in x-z, ``y = 0.2 sin(x)``, uv ``u = x``,
    ``v = z`` (v down), with analytic normals (not what a face average would give)."""
    xs = np.linspace(-1.0, 1.0, n)
    zz, xx = np.meshgrid(xs, xs, indexing="ij")
    yy = 0.2 * np.sin(xx)
    pos = np.stack([xx, yy, zz], -1).reshape(-1, 3)
    uv = np.stack([(xx + 1) / 2, (zz + 1) / 2], -1).reshape(-1, 2)
    nrm = np.stack([-0.2 * np.cos(xx), np.ones_like(xx), np.zeros_like(xx)], -1).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j
            faces += [[a, c, b], [a, d, c]]  # counter-clockwise seen from +y
    return Mesh.from_arrays(pos, faces, uv, nrm)


def random_maps(h: int = 12, w: int = 16, seed: int = 0, mesh: Mesh | None = None
                ) -> MaterialMaps:
    g = torch.Generator().manual_seed(seed)
    height = torch.rand(h, w, 1, generator=g)
    uv_scale = mesh.uv_scale() if mesh is not None else (2.0, 2.0)
    return MaterialMaps(
        albedo=torch.rand(h, w, 3, generator=g),
        roughness=torch.rand(h, w, 1, generator=g) * 0.9 + 0.05,
        height=height,
        normal=normal_from_height(height, HEIGHT_SCALE, affine_metric(uv_scale, (h, w))),
    )


@pytest.fixture
def exported(tmp_path):
    mesh = wavy_mesh()
    maps = random_maps(mesh=mesh)
    out = tmp_path / "pkg"
    manifest = export_package(out, mesh, maps, MATERIAL, HEIGHT_SCALE)
    return out, mesh, maps, manifest


def snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


# --------------------------------------------------------------------------- round trip


def test_round_trip_maps_mesh_material(exported):
    out, mesh, maps, manifest = exported
    pkg = load_package(out)
    for name in ("albedo", "roughness", "height", "normal"):
        got, want = pkg.maps[name], getattr(maps, name)
        assert got.dtype == torch.float32 and got.shape == want.shape, name
        torch.testing.assert_close(got, want, atol=1e-6, rtol=0, msg=name)
    torch.testing.assert_close(pkg.mesh.positions, mesh.positions, atol=1e-6, rtol=0)
    torch.testing.assert_close(pkg.mesh.uvs, mesh.uvs, atol=1e-6, rtol=0)
    assert torch.equal(pkg.mesh.faces, mesh.faces)
    # the file's normals survive (not re-derived from the faces)
    torch.testing.assert_close(pkg.mesh.normals, mesh.normals, atol=1e-6, rtol=0)
    torch.testing.assert_close(pkg.mesh.tangents, mesh.tangents, atol=1e-5, rtol=0)
    assert pkg.material == MATERIAL and pkg.model == "lambert_ggx"
    assert pkg.constants == {"k_s": 0.25}
    assert pkg.height_scale == HEIGHT_SCALE
    assert pkg.manifest == manifest
    assert pkg.uv_scale == pytest.approx(mesh.uv_scale())


def test_manifest_fields(exported):
    out, mesh, maps, manifest = exported
    assert read_json(out / "manifest.json") == manifest
    assert manifest["format"] == "invrender-package"
    assert manifest["format_version"] == FORMAT_VERSION
    assert manifest["model"] == "lambert_ggx"
    assert manifest["constants"] == {"k_s": 0.25}
    assert manifest["material"] == {"model": "lambert_ggx", "k_s": 0.25}
    assert manifest["height_scale"] == HEIGHT_SCALE
    assert manifest["uv_scale"] == pytest.approx(list(mesh.uv_scale()))
    assert manifest["resolution"] == [12, 16]
    assert manifest["map_resolution"] == {k: [12, 16] for k in
                                          ("albedo", "roughness", "height", "normal")}
    assert manifest["mesh"] == {"vertices": 16, "faces": 18}
    files = manifest["files"]
    named = [files["glb"], files["mesh"], files["height_png"], *files["maps"].values()]
    assert sorted(named + ["manifest.json"]) == sorted(p.name for p in out.iterdir())
    nm = manifest["normal_map"]
    assert nm["exr_encoding"] == "unit" and nm["glb_encoding"] == "0.5*n+0.5"
    assert "+Y toward decreasing v" in nm["convention"]
    assert "v down" in manifest["conventions"]["uv"]


def test_k_s_defaults_to_zero(tmp_path):
    mesh = wavy_mesh()
    manifest = export_package(tmp_path / "p", mesh, random_maps(mesh=mesh),
                              Material("lambert_ggx"), 0.0)
    assert manifest["constants"] == {"k_s": 0.0}


# --------------------------------------------------------------------------- glb


def read_glb(path: Path):
    """A minimal independent glb reader: (JSON tree, accessor(i) -> ndarray)."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, length) == (b"glTF", 2, len(data))
    chunks, off = {}, 12
    while off < len(data):
        clen, ctype = struct.unpack_from("<I4s", data, off)
        chunks[ctype] = data[off + 8: off + 8 + clen]
        off += 8 + clen
    tree = json.loads(chunks[b"JSON"])
    binary = chunks[b"BIN\x00"]

    def accessor(i: int) -> np.ndarray:
        acc = tree["accessors"][i]
        view = tree["bufferViews"][acc["bufferView"]]
        comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
        dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[acc["componentType"]]
        assert view.get("byteStride", comps * 4) == comps * np.dtype(dtype).itemsize
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        return np.frombuffer(binary, dtype, count=acc["count"] * comps,
                             offset=start).reshape(acc["count"], comps)

    return tree, accessor


def test_glb_raw_attributes_and_material(exported):
    out, mesh, maps, _ = exported
    tree, accessor = read_glb(out / "material.glb")
    prim = tree["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]
    np.testing.assert_allclose(accessor(attrs["POSITION"]), mesh.positions.numpy(), atol=1e-6)
    # glTF TEXCOORD_0 is v down, like ours: the file holds our uv unchanged
    np.testing.assert_allclose(accessor(attrs["TEXCOORD_0"]), mesh.uvs.numpy(), atol=1e-6)
    np.testing.assert_allclose(accessor(attrs["NORMAL"]), mesh.normals.numpy(), atol=1e-6)
    np.testing.assert_allclose(accessor(attrs["TANGENT"]), mesh.tangents.numpy(), atol=1e-6)
    mat = tree["materials"][prim["material"]]
    pbr = mat["pbrMetallicRoughness"]
    assert {"baseColorTexture", "metallicRoughnessTexture"} <= set(pbr)
    assert "normalTexture" in mat
    texcoord_sets = {pbr["baseColorTexture"].get("texCoord", 0),
                     pbr["metallicRoughnessTexture"].get("texCoord", 0),
                     mat["normalTexture"].get("texCoord", 0)}
    assert texcoord_sets == {0}


def test_glb_loads_in_trimesh_with_pbr_textures(exported):
    import trimesh
    from trimesh.visual.material import PBRMaterial

    out, mesh, maps, _ = exported
    tm = trimesh.load(out / "material.glb", force="mesh", process=False)
    mat = tm.visual.material
    assert isinstance(mat, PBRMaterial)
    # trimesh's in-memory uv is v up
    np.testing.assert_allclose(1.0 - tm.visual.uv[:, 1], mesh.uvs[:, 1].numpy(), atol=1e-6)
    np.testing.assert_allclose(tm.visual.uv[:, 0], mesh.uvs[:, 0].numpy(), atol=1e-6)
    # images row 0 first (glTF's image top row is v = 0): compare whole arrays
    base = np.asarray(mat.baseColorTexture.convert("RGB"), dtype=np.float64)
    want = np.round(linear_to_srgb(maps.albedo.numpy()) * 255)
    assert base.shape == want.shape and np.abs(base - want).max() <= 1
    mr = np.asarray(mat.metallicRoughnessTexture.convert("RGB"), dtype=np.float64)
    assert np.abs(mr[..., 1] - np.round(maps.roughness[..., 0].numpy() * 255)).max() <= 1
    assert (mr[..., 2] == 0).all()
    nt = np.asarray(mat.normalTexture.convert("RGB"), dtype=np.float64)
    assert np.abs(nt - np.round((0.5 * maps.normal.numpy() + 0.5) * 255)).max() <= 1


def test_height_png_is_16_bit(tmp_path):
    from PIL import Image

    mesh = wavy_mesh()
    maps = random_maps(h=40, w=50, mesh=mesh)
    ramp = torch.linspace(0, 1, 40 * 50).reshape(40, 50, 1)
    maps.height = ramp
    export_package(tmp_path / "p", mesh, maps, MATERIAL, HEIGHT_SCALE)
    with Image.open(tmp_path / "p" / "height.png") as im:
        assert im.mode.startswith("I") and im.size == (50, 40)
    h = read_png(tmp_path / "p" / "height.png")
    assert h.shape == (40, 50, 1)
    assert np.abs(h - ramp.numpy()).max() <= 0.5 / 65535 + 1e-7
    assert len(np.unique(h)) == 2000  # not quantised to 8 bits


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("victim", ["manifest.json", "albedo.exr", "roughness.exr",
                                    "height.exr", "normal.exr", "mesh.obj", "material.glb",
                                    "height.png"])
def test_missing_file_is_one_line_error(exported, victim):
    out = exported[0]
    (out / victim).unlink()
    with pytest.raises(InvrenderError) as e:
        load_package(out)
    msg = str(e.value)
    assert "\n" not in msg and victim in msg and "export" in msg


def _garbage(path: Path) -> None:
    path.write_bytes(b"not this file at all")


@pytest.mark.parametrize("what", ["manifest_json", "manifest_keys", "manifest_version",
                                  "exr_bytes", "exr_channels", "glb_bytes", "obj_bytes"])
def test_malformed_file_is_one_line_error(exported, what):
    from invrender.io import write_exr

    out = exported[0]
    m = read_json(out / "manifest.json")
    if what == "manifest_json":
        (out / "manifest.json").write_text("{ not json")
    elif what == "manifest_keys":
        del m["files"]
        write_json(out / "manifest.json", m)
    elif what == "manifest_version":
        m["format_version"] = FORMAT_VERSION + 1
        write_json(out / "manifest.json", m)
    elif what == "exr_bytes":
        _garbage(out / "albedo.exr")
    elif what == "exr_channels":
        write_exr(out / "roughness.exr", np.zeros((12, 16, 3), np.float32))
    elif what == "glb_bytes":
        _garbage(out / "material.glb")
    elif what == "obj_bytes":
        (out / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # no uv
    with pytest.raises(InvrenderError) as e:
        load_package(out)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 400
    assert ("upgrade" in msg) if what == "manifest_version" else ("export" in msg)


def test_missing_directory_is_one_line_error(tmp_path):
    with pytest.raises(InvrenderError, match="not found") as e:
        load_package(tmp_path / "nope")
    assert "\n" not in str(e.value)


def test_bad_inputs():
    mesh = wavy_mesh()
    maps = random_maps(mesh=mesh)
    bad = MaterialMaps(maps.albedo[..., :2], maps.roughness, maps.height, maps.normal)
    with pytest.raises(ValueError, match=r"\[12, 16, 2\]|\(12, 16, 2\)"):
        export_package("unused", mesh, bad, MATERIAL, HEIGHT_SCALE)
    nan = MaterialMaps(maps.albedo, maps.roughness * math.nan, maps.height, maps.normal)
    with pytest.raises(InvrenderError, match="roughness"):
        export_package("unused", mesh, nan, MATERIAL, HEIGHT_SCALE)
    with pytest.raises(InvrenderError, match="unknown"):
        Material("phong_magic")
    with pytest.raises(InvrenderError, match="must be a Material") as e:
        export_package("unused", mesh, maps, {"model": "lambert_ggx"}, HEIGHT_SCALE)
    assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="height_scale"):
        export_package("unused", mesh, maps, MATERIAL, -1.0)
    with pytest.raises(InvrenderError, match="height_bias"):
        export_package("unused", mesh, maps, MATERIAL, HEIGHT_SCALE, height_bias=math.inf)
    assert not Path("unused").exists()


def test_height_bias_round_trip_and_default(tmp_path):
    mesh = wavy_mesh()
    out = tmp_path / "pkg"
    manifest = export_package(out, mesh, random_maps(mesh=mesh), MATERIAL, HEIGHT_SCALE,
                              height_bias=-0.0125)
    assert manifest["height_bias"] == -0.0125
    assert load_package(out).height_bias == -0.0125
    # a package written before the field reads with the mesh as the h = 0 surface
    del manifest["height_bias"]
    write_json(out / "manifest.json", manifest)
    assert load_package(out).height_bias == 0.0
    write_json(out / "manifest.json", {**manifest, "height_bias": "nan"})
    with pytest.raises(InvrenderError, match="height_bias") as e:
        load_package(out)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("lo,hi", [(-1.6, 1.25), (0.2, 0.7), (0.5, 0.5)])
def test_normalize_height_keeps_the_fitted_surface(lo, hi):
    from invrender.pipeline import normalize_height

    g = torch.Generator().manual_seed(3)
    fitted = lo + (hi - lo) * torch.rand(9, 7, 1, generator=g, dtype=torch.float64)
    fitted.view(-1)[0], fitted.view(-1)[1] = lo, hi
    h, scale, bias = normalize_height(fitted, 0.05)
    assert float(h.min()) >= -1e-12 and float(h.max()) == pytest.approx(1.0)
    torch.testing.assert_close(scale * h - bias, 0.05 * fitted, atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- atomicity


@pytest.mark.parametrize("step", ["save_obj", "glb_bytes", "write_json"])
def test_failed_export_keeps_the_old_package(exported, monkeypatch, step):
    out, mesh, maps, manifest = exported
    before = snapshot(out)
    calls = []

    def boom(*args, **kwargs):
        calls.append(step)
        raise OSError(f"simulated failure in {step}")

    monkeypatch.setattr(package_mod, step, boom)
    other = random_maps(seed=7, mesh=mesh)
    with pytest.raises(OSError, match="simulated"):
        export_package(out, mesh, other, Material("lambert_ggx", {"k_s": 0.5}), 0.1)
    assert calls == [step]  # it did fail midway, after writing the EXRs
    assert snapshot(out) == before
    pkg = load_package(out)
    torch.testing.assert_close(pkg.maps["albedo"], maps.albedo, atol=1e-6, rtol=0)
    assert pkg.manifest == manifest
    assert sorted(p.name for p in out.parent.iterdir()) == ["pkg"]  # no staging left over


def test_failed_first_export_leaves_nothing(tmp_path, monkeypatch):
    mesh = wavy_mesh()
    monkeypatch.setattr(package_mod, "glb_bytes", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        export_package(tmp_path / "pkg", mesh, random_maps(mesh=mesh), MATERIAL, HEIGHT_SCALE)
    assert list(tmp_path.iterdir()) == []


def test_re_export_replaces_package_and_keeps_foreign_files(exported):
    out, mesh, _, _ = exported
    (out / "notes.txt").write_text("mine")
    (out / "extra").mkdir()
    (out / "extra" / "a.txt").write_text("a")
    new = random_maps(seed=3, mesh=mesh)
    export_package(out, mesh, new, Material("lambert_ggx", {"k_s": 0.5}), 0.1)
    pkg = load_package(out)
    torch.testing.assert_close(pkg.maps["albedo"], new.albedo, atol=1e-6, rtol=0)
    assert pkg.constants["k_s"] == 0.5 and pkg.height_scale == 0.1
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "extra" / "a.txt").read_text() == "a"
    assert sorted(p.name for p in out.parent.iterdir()) == ["pkg"]


def test_refuses_to_replace_a_non_package_directory(tmp_path):
    d = tmp_path / "stuff"
    d.mkdir()
    (d / "important.txt").write_text("keep me")
    mesh = wavy_mesh()
    with pytest.raises(InvrenderError, match="not empty") as e:
        export_package(d, mesh, random_maps(mesh=mesh), MATERIAL, HEIGHT_SCALE)
    assert "\n" not in str(e.value)
    assert [p.name for p in d.iterdir()] == ["important.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stuff"]


def test_files_constant_matches_written_files(exported):
    out = exported[0]
    assert sorted(FILES.values()) == sorted(p.name for p in out.iterdir())


# --------------------------------------------------------------------------- models, alpha


def phong_maps(mesh: Mesh, h: int = 12, w: int = 16, seed: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    base = random_maps(h, w, seed, mesh)
    return {"albedo": base.albedo, "specular": torch.rand(h, w, 3, generator=g) * 0.5,
            "shininess": 5.0 + 200.0 * torch.rand(h, w, 1, generator=g),
            "height": base.height, "normal": base.normal}


def test_any_model_round_trips_its_parameter_maps(tmp_path):
    from invrender.export.package import expected_channels, map_file

    mesh = wavy_mesh()
    maps = phong_maps(mesh)
    manifest = export_package(tmp_path / "p", mesh, maps, Material("phong"), HEIGHT_SCALE)
    assert manifest["model"] == "phong" and manifest["constants"] == {}
    assert manifest["parameters"] == ["albedo", "specular", "shininess"]
    assert manifest["diffuse_param"] == "albedo"
    assert manifest["files"]["maps"] == {k: map_file(k) for k in maps}
    assert {k: v["channels"] for k, v in manifest["maps"].items()} == \
        {k: c for k, c in expected_channels("phong").items() if k in maps}
    assert "roughness.exr" not in {p.name for p in (tmp_path / "p").iterdir()}
    pkg = load_package(tmp_path / "p")
    assert list(pkg.params) == ["albedo", "specular", "shininess"]
    for k, v in maps.items():
        torch.testing.assert_close(pkg.maps[k], v, atol=1e-5, rtol=1e-6, msg=k)
    assert pkg.alpha is None and pkg.lightmap is None and pkg.alpha_mode == "opaque"
    # a model's constants get their defaults
    ct = {k: maps[k] for k in ("albedo", "height", "normal")}
    ct["roughness"] = maps["shininess"] / 400
    m = export_package(tmp_path / "ct", mesh, ct, Material("cook_torrance_ggx_smith_dielectric"),
                       HEIGHT_SCALE)
    assert m["constants"] == {"k_s": 0.5, "eta": 1.5}
    assert load_package(tmp_path / "ct").constants == {"k_s": 0.5, "eta": 1.5}


def test_missing_or_foreign_maps_are_errors(tmp_path):
    mesh = wavy_mesh()
    maps = phong_maps(mesh)
    del maps["specular"]
    with pytest.raises(InvrenderError, match="specular") as e:
        export_package(tmp_path / "p", mesh, maps, Material("phong"), HEIGHT_SCALE)
    assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="sigma"):
        export_package(tmp_path / "p", mesh, {**phong_maps(mesh), "sigma": maps["height"]},
                       Material("phong"), HEIGHT_SCALE)
    base = random_maps(mesh=mesh).as_dict()
    with pytest.raises(ValueError, match=r"\[H, W, 1\]"):
        export_package(tmp_path / "p", mesh, {**base, "alpha": torch.ones(12, 16, 3)}, MATERIAL,
                       HEIGHT_SCALE)
    with pytest.raises(InvrenderError, match="AlphaSettings.mode"):
        AlphaSettings("premultiplied")
    with pytest.raises(InvrenderError, match="needs an alpha map"):
        export_package(tmp_path / "p", mesh, base, MATERIAL, HEIGHT_SCALE,
                       alpha=AlphaSettings("test"))
    with pytest.raises(InvrenderError, match="'opaque' would ignore"):
        export_package(tmp_path / "p", mesh, {**base, "alpha": torch.ones(12, 16, 1)}, MATERIAL,
                       HEIGHT_SCALE, alpha=AlphaSettings("opaque"))
    assert not (tmp_path / "p").exists()


def test_alpha_and_light_map_round_trip(tmp_path):
    mesh = wavy_mesh()
    maps = random_maps(mesh=mesh)
    g = torch.Generator().manual_seed(11)
    alpha = torch.rand(12, 16, 1, generator=g)
    light = 2.0 * torch.rand(24, 32, 3, generator=g)  # its own resolution
    manifest = export_package(tmp_path / "p", mesh, {**maps.as_dict(), "alpha": alpha,
                                                     "lightmap": light}, MATERIAL, HEIGHT_SCALE,
                              alpha=AlphaSettings("test", 0.3))
    assert manifest["alpha"]["mode"] == "test" and manifest["alpha"]["cutoff"] == 0.3
    assert "straight" in manifest["alpha"]["convention"]
    assert manifest["lightmap"]["multiplies"] == "albedo"
    assert "rho_d(uv) * lightmap(uv)" in manifest["lightmap"]["convention"]
    assert manifest["map_resolution"]["lightmap"] == [24, 32]
    assert manifest["maps"]["alpha"]["role"] == "alpha"
    pkg = load_package(tmp_path / "p")
    torch.testing.assert_close(pkg.alpha, alpha, atol=0, rtol=0)
    torch.testing.assert_close(pkg.lightmap, light, atol=0, rtol=0)
    assert pkg.alpha_mode == "test" and pkg.alpha_cutoff == 0.3
    assert pkg.alpha_settings == AlphaSettings("test", 0.3)
    # the glb carries the alpha map in baseColor's A, as MASK with the cutoff
    tree, _ = read_glb(tmp_path / "p" / "material.glb")
    mat = tree["materials"][0]
    assert mat["alphaMode"] == "MASK" and mat["alphaCutoff"] == pytest.approx(0.3)
    import trimesh

    tm = trimesh.load(tmp_path / "p" / "material.glb", force="mesh", process=False)
    rgba = np.asarray(tm.visual.material.baseColorTexture.convert("RGBA"), dtype=np.float64)
    assert np.abs(rgba[..., 3] - np.round(alpha[..., 0].numpy() * 255)).max() <= 1
    # blend is glTF's BLEND
    export_package(tmp_path / "b", mesh, {**maps.as_dict(), "alpha": alpha}, MATERIAL,
                   HEIGHT_SCALE)
    tree, _ = read_glb(tmp_path / "b" / "material.glb")
    assert tree["materials"][0]["alphaMode"] == "BLEND"
    assert load_package(tmp_path / "b").alpha_mode == "blend"


def test_glb_roughness_and_metallic_of_other_models(tmp_path):
    import trimesh

    from invrender.export.gltf import gltf_roughness

    mesh = wavy_mesh()
    maps = phong_maps(mesh)
    export_package(tmp_path / "p", mesh, maps, Material("blinn_phong"), HEIGHT_SCALE)
    tm = trimesh.load(tmp_path / "p" / "material.glb", force="mesh", process=False)
    mr = np.asarray(tm.visual.material.metallicRoughnessTexture.convert("RGB"), np.float64)
    want = np.round(255 * (2.0 / (maps["shininess"].numpy() + 2.0)) ** 0.25)[..., 0]
    assert np.abs(mr[..., 1] - want).max() <= 1 and (mr[..., 2] == 0).all()
    assert gltf_roughness({"roughness": np.full((2, 2, 1), 0.3)}).max() == 0.3
    base = random_maps(mesh=mesh)
    metal = torch.linspace(0, 1, 12 * 16).reshape(12, 16, 1)
    export_package(tmp_path / "m", mesh, {"base_color": base.albedo, "roughness": base.roughness,
                                          "metallic": metal, "height": base.height,
                                          "normal": base.normal},
                   Material("principled"), HEIGHT_SCALE)
    tm = trimesh.load(tmp_path / "m" / "material.glb", force="mesh", process=False)
    mr = np.asarray(tm.visual.material.metallicRoughnessTexture.convert("RGB"), np.float64)
    assert np.abs(mr[..., 2] - np.round(metal[..., 0].numpy() * 255)).max() <= 1


def test_re_export_of_another_model_drops_the_old_maps(exported):
    out, mesh, _, _ = exported
    (out / "notes.txt").write_text("mine")
    export_package(out, mesh, phong_maps(mesh), Material("phong"), HEIGHT_SCALE)
    names = {p.name for p in out.iterdir()}
    assert "roughness.exr" not in names and {"specular.exr", "notes.txt"} <= names
    assert load_package(out).model == "phong"


def test_format_version_1_packages_still_load(exported):
    out, _, maps, manifest = exported
    m = dict(manifest)
    m["format_version"] = 1
    for key in ("maps", "parameters", "diffuse_param"):  # keys a version-1 writer lacks
        m.pop(key)
    write_json(out / "manifest.json", m)
    pkg = load_package(out)
    torch.testing.assert_close(pkg.maps["roughness"], maps.roughness, atol=1e-6, rtol=0)
    assert pkg.model == "lambert_ggx" and pkg.constants == {"k_s": 0.25}


def test_unknown_model_or_constant_in_a_manifest_is_one_line_error(exported):
    out = exported[0]
    m = read_json(out / "manifest.json")
    write_json(out / "manifest.json", {**m, "model": "future_model"})
    with pytest.raises(InvrenderError, match="future_model") as e:
        load_package(out)
    assert "\n" not in str(e.value) and "export" in str(e.value)
    write_json(out / "manifest.json", {**m, "constants": {"k_s": 0.25, "warp": 1.0}})
    with pytest.raises(InvrenderError, match="warp"):
        load_package(out)


# --------------------------------------------------------------------------- atomic_directory


def test_atomic_directory_creates_and_replaces(tmp_path):
    target = tmp_path / "out"
    with atomic_directory(target) as stage:
        assert stage.parent == tmp_path and stage != target and not target.exists()
        (stage / "a.txt").write_text("one")
    assert (target / "a.txt").read_text() == "one"
    target.chmod(0o750)
    with atomic_directory(target) as stage:
        (stage / "b.txt").write_text("two")
        assert (target / "a.txt").read_text() == "one"  # the old one stays until the end
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"]
    assert target.stat().st_mode & 0o777 == 0o750  # the old directory's mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing left over


def test_atomic_directory_failure_leaves_the_old_one(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "keep.txt").write_text("old")
    with pytest.raises(RuntimeError, match="midway"):
        with atomic_directory(target) as stage:
            (stage / "partial.txt").write_text("half")
            raise RuntimeError("midway")
    assert [p.name for p in target.iterdir()] == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with pytest.raises(RuntimeError):
        with atomic_directory(tmp_path / "new"):
            raise RuntimeError("first write fails")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial "new"
    (tmp_path / "file").write_text("x")
    with pytest.raises(InvrenderError, match="is a file") as e:
        with atomic_directory(tmp_path / "file"):
            pass
    assert "\n" not in str(e.value)


def test_atomic_directory_without_an_atomic_exchange(tmp_path, monkeypatch):
    """Where the system has no RENAME_EXCHANGE the swap is two renames, with the same
    outcome."""
    import invrender.io as io_mod

    monkeypatch.setattr(io_mod, "_exchange", lambda a, b: False)
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_directory(target) as stage:
        (stage / "new.txt").write_text("new")
    assert [p.name for p in target.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
