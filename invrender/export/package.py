"""Export recovered materials as a self-describing package, and load it back.

A package is one directory::

    material.glb     glTF 2.0 binary: the mesh (positions, normals, uv, TANGENT) and a
                     metallic-roughness PBR material (baseColor = sRGB albedo,
                     metallicRoughness G = roughness and B = metallic 0, normal texture)
    height.png       16-bit grayscale height in [0, 1] (times ``height_scale``)
    albedo.exr       [H, W, 3] linear albedo          (float32, exact)
    roughness.exr    [H, W, 1] perceptual roughness   (float32, exact)
    height.exr       [H, W, 1] height in [0, 1]        (float32, exact)
    normal.exr       [H, W, 3] unit tangent-space normal, NOT encoded (see manifest)
    mesh.obj         the mesh (``vt`` with ``v`` up, as OBJ expects)
    manifest.json    format version, shading model and constants, conventions, files

The EXRs and ``mesh.obj`` are the authoritative data (the viewer reads them); the glb
is the interchange copy for other tools (its PBR model only approximates
``lambert_ggx``: glTF has no ``k_s`` blend).

The whole directory is written atomically: everything is staged in a sibling
directory and swapped in at the end, so a failed export leaves an existing package
exactly as it was.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from invrender import __version__
from invrender.errors import InvrenderError
from invrender.io import (
    atomic_path,
    linear_to_srgb,
    read_exr,
    read_json,
    write_exr,
    write_json,
    write_png,
)
from invrender.scene.maps import MAP_NAMES, MaterialMaps, decode_normal, encode_normal
from invrender.scene.mesh import Mesh, load_mesh, save_obj

FORMAT = "invrender-package"
FORMAT_VERSION = 1

#: File names inside a package (the manifest repeats them under ``"files"``).
FILES: dict[str, str] = {
    "glb": "material.glb",
    "height_png": "height.png",
    "obj": "mesh.obj",
    "manifest": "manifest.json",
    "albedo": "albedo.exr",
    "roughness": "roughness.exr",
    "height": "height.exr",
    "normal": "normal.exr",
}

#: Channels each map must have (``[H, W, C]``).
MAP_CHANNELS: dict[str, int] = {"albedo": 3, "roughness": 1, "height": 1, "normal": 3}

NORMAL_CONVENTION = (
    "glTF tangent space: +X along dp/du (vertex TANGENT.xyz), +Y toward decreasing v "
    "(bitangent = TANGENT.w * cross(N, T)), +Z out of the surface")

_REEXPORT = "re-export it with `invrender export`"


@dataclass
class Package:
    """A loaded package.

    Attributes:
        mesh: the mesh (from ``mesh.obj``; tangents recomputed, uv ``v`` down).
        maps: float32 CPU maps: albedo ``[H, W, 3]``, roughness ``[H, W, 1]``,
            height ``[H, W, 1]``, normal ``[H, W, 3]`` (unit vectors).
        material: the material dict (``{"model": "lambert_ggx", "k_s": ...}``).
        height_scale: world units of height 1.
        manifest: the parsed ``manifest.json``.
        path: the package directory.
    """

    mesh: Mesh
    maps: MaterialMaps
    material: dict
    height_scale: float
    manifest: dict
    path: Path | None = field(default=None)

    @property
    def model(self) -> str:
        return str(self.manifest.get("model", self.material.get("model", "lambert_ggx")))

    @property
    def uv_scale(self) -> tuple[float, float]:
        """``(|∂p/∂u|, |∂p/∂v|)`` of the mesh as recorded in the manifest."""
        su, sv = self.manifest.get("uv_scale") or self.mesh.uv_scale()
        return float(su), float(sv)


# --------------------------------------------------------------------------- export


def _check_inputs(mesh: Mesh, maps: MaterialMaps, material: dict, height_scale: float
                  ) -> tuple[dict[str, np.ndarray], str, dict[str, float | int | str | bool]]:
    """Validate and convert to float32 numpy; return (maps, model, constants)."""
    arrays: dict[str, np.ndarray] = {}
    for name in MAP_NAMES:
        t = getattr(maps, name)
        shape = tuple(t.shape)
        c = MAP_CHANNELS[name]
        if len(shape) != 3 or shape[-1] != c or shape[0] < 1 or shape[1] < 1:
            raise ValueError(f"maps.{name} must be [H, W, {c}], got {shape}")
        a = t.detach().cpu().to(torch.float32).numpy()
        if not np.isfinite(a).all():
            raise InvrenderError(f"maps.{name} has non-finite values (NaN/inf); fix the fit "
                                 "(e.g. lower the learning rate) before exporting")
        arrays[name] = np.ascontiguousarray(a)
    if mesh.uvs.shape != (mesh.positions.shape[0], 2):
        raise ValueError(f"mesh.uvs must be [V, 2], got {tuple(mesh.uvs.shape)}")
    if not isinstance(height_scale, int | float) or not math.isfinite(height_scale) \
            or height_scale < 0:
        raise InvrenderError(f"height_scale must be a finite number >= 0, got {height_scale!r}")
    if not isinstance(material, dict):
        raise InvrenderError(f"material must be a mapping like {{'model': 'lambert_ggx', "
                             f"'k_s': 0.04}}, got {type(material).__name__}")
    model = str(material.get("model", "lambert_ggx"))
    from invrender.shading.brdf import BRDFS

    if model not in BRDFS:
        raise InvrenderError(f"material model {model!r} is unknown; use one of {sorted(BRDFS)}")
    constants: dict[str, float | int | str | bool] = {}
    for k, v in material.items():
        if k == "model":
            continue
        if isinstance(v, bool | int | float | str):
            constants[k] = v
        else:
            raise InvrenderError(f"material.{k} = {v!r} is not a number or string; material "
                                 "constants must be scalars")
    if model == "lambert_ggx":
        constants.setdefault("k_s", 0.0)
    return arrays, model, constants


def _u8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def glb_bytes(mesh: Mesh, maps: MaterialMaps | dict[str, np.ndarray]) -> bytes:
    """The glTF 2.0 binary of ``mesh`` with a PBR material made from ``maps``.

    trimesh keeps uv ``v`` up in memory and its glTF exporter writes ``1 - v``, so the
    mesh's ``v``-down uv is handed to it as ``1 - v`` (the file then holds our uv as
    is, glTF being ``v`` down too). Images go in row 0 first (glTF's top row is
    ``v = 0``). The vertex tangents (with handedness in ``w``) are written as the
    standard ``TANGENT`` attribute (trimesh only writes custom ``_`` attributes; the
    tree is renamed after it is built).
    """
    import trimesh
    from PIL import Image
    from trimesh.exchange.gltf import export_glb
    from trimesh.visual.material import PBRMaterial
    from trimesh.visual.texture import TextureVisuals

    if isinstance(maps, MaterialMaps):
        maps = {k: v.detach().cpu().float().numpy() for k, v in maps.as_dict().items()}
    albedo = Image.fromarray(_u8(linear_to_srgb(maps["albedo"])), mode="RGB")
    r = _u8(maps["roughness"][..., 0])
    mr = np.stack([np.zeros_like(r), r, np.zeros_like(r)], axis=-1)  # R unused, G, B=metal
    normal_enc = encode_normal(torch.as_tensor(maps["normal"])).numpy()
    material = PBRMaterial(
        name="invrender",
        baseColorTexture=albedo,
        baseColorFactor=[255, 255, 255, 255],
        metallicRoughnessTexture=Image.fromarray(mr, mode="RGB"),
        metallicFactor=1.0,  # times B = 0: metallic 0 everywhere
        roughnessFactor=1.0,
        normalTexture=Image.fromarray(_u8(normal_enc), mode="RGB"),
        doubleSided=False,
    )
    uv = mesh.uvs.detach().cpu().double().numpy().copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # ours is v down; trimesh's in-memory uv is v up
    tm = trimesh.Trimesh(
        vertices=mesh.positions.detach().cpu().numpy().astype(np.float64),
        faces=mesh.faces.detach().cpu().numpy(),
        vertex_normals=mesh.normals.detach().cpu().numpy().astype(np.float64),
        visual=TextureVisuals(uv=uv, material=material),
        process=False,
    )
    tm.vertex_attributes["TANGENT"] = mesh.tangents.detach().cpu().numpy().astype(np.float32)

    def standard_tangent(tree: dict) -> None:
        for m in tree.get("meshes", []):
            for prim in m.get("primitives", []):
                attrs = prim.get("attributes", {})
                if "_TANGENT" in attrs:
                    attrs["TANGENT"] = attrs.pop("_TANGENT")

    return export_glb(trimesh.Scene(tm), include_normals=True,
                      tree_postprocessor=standard_tangent)


def _manifest(arrays: dict[str, np.ndarray], model: str, constants: dict, material: dict,
              height_scale: float, mesh: Mesh) -> dict:
    res = {k: [int(a.shape[0]), int(a.shape[1])] for k, a in arrays.items()}
    su, sv = mesh.uv_scale()
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "writer": f"invrender {__version__}",
        "model": model,
        "constants": constants,
        "material": {"model": model, **constants},
        "height_scale": float(height_scale),
        "uv_scale": [su, sv],
        "resolution": res["albedo"],
        "map_resolution": res,
        "mesh": {"vertices": int(mesh.positions.shape[0]), "faces": mesh.num_faces},
        "files": {
            "glb": FILES["glb"],
            "mesh": FILES["obj"],
            "height_png": FILES["height_png"],
            "maps": {k: FILES[k] for k in MAP_NAMES},
        },
        "conventions": {
            "uv": "origin at the top-left of row 0, u right, v down (glTF); mesh.obj stores "
                  "vt with v up",
            "albedo": "linear in albedo.exr; sRGB 8-bit in the glb baseColorTexture",
            "roughness": "perceptual; GGX alpha = roughness^2; glb metallicRoughness G",
            "height": "[0, 1] times height_scale world units, 1 = top; height.png is 16-bit "
                      "linear",
        },
        "normal_map": {
            "convention": NORMAL_CONVENTION,
            "exr_encoding": "unit",  # normal.exr holds n itself
            "glb_encoding": "0.5*n+0.5",
        },
    }


def _write_all(stage: Path, mesh: Mesh, arrays: dict[str, np.ndarray], manifest: dict) -> None:
    for name in MAP_NAMES:
        write_exr(stage / FILES[name], arrays[name])
    write_png(stage / FILES["height_png"], arrays["height"][..., 0], srgb=False, bits=16)
    save_obj(mesh, stage / FILES["obj"])
    data = glb_bytes(mesh, arrays)
    with atomic_path(stage / FILES["glb"]) as tmp:
        tmp.write_bytes(data)
    write_json(stage / FILES["manifest"], manifest)  # last: marks a complete package


def _set_modes(stage: Path, out_dir: Path) -> None:
    """Give the staged directory and files ordinary modes (``mkdtemp``/``mkstemp``
    create them private): the old package's directory mode, else ``0o777 & ~umask``."""
    umask = os.umask(0)
    os.umask(umask)
    dir_mode = (out_dir.stat().st_mode & 0o7777) if out_dir.is_dir() else (0o777 & ~umask)
    os.chmod(stage, dir_mode)
    for name in FILES.values():
        f = stage / name
        if f.is_file():
            os.chmod(f, 0o666 & ~umask)


def _swap_in(stage: Path, out_dir: Path) -> None:
    """Replace ``out_dir`` by ``stage`` (two renames); restore the old one on failure."""
    if not out_dir.exists():
        os.replace(stage, out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".old", dir=out_dir.parent))
    old.rmdir()
    os.replace(out_dir, old)
    try:
        os.replace(stage, out_dir)
    except BaseException:
        os.replace(old, out_dir)
        raise
    shutil.rmtree(old, ignore_errors=True)


def export_package(out_dir: str | os.PathLike, mesh: Mesh, maps: MaterialMaps, material: dict,
                   height_scale: float) -> dict:
    """Write a package (see the module docstring) into ``out_dir``, atomically.

    Files of an existing package that are not package files (e.g. notes) are kept.

    Args:
        out_dir: the package directory (created; an existing package is replaced).
        mesh: the mesh, uv ``v`` down.
        maps: albedo ``[H, W, 3]``, roughness ``[H, W, 1]``, height ``[H, W, 1]``,
            normal ``[H, W, 3]`` (unit tangent-space vectors).
        material: ``{"model": "lambert_ggx", "k_s": float, ...}`` (scalar constants).
        height_scale: world units of height 1.
    Returns:
        The manifest dict (as written to ``manifest.json``).
    Raises:
        ValueError: a map has the wrong shape.
        InvrenderError: bad values, or ``out_dir`` is a non-empty directory that is not a
            package (it is never overwritten).
    """
    out_dir = Path(out_dir)
    arrays, model, constants = _check_inputs(mesh, maps, material, height_scale)
    if out_dir.exists() and not out_dir.is_dir():
        raise InvrenderError(f"export target {out_dir} is a file; pass a directory path")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / FILES["manifest"]).is_file():
        raise InvrenderError(f"{out_dir} is not empty and holds no {FILES['manifest']}; refusing "
                             "to replace it: export into a new or empty directory")
    manifest = _manifest(arrays, model, constants, material, float(height_scale), mesh)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".staging",
                                  dir=out_dir.parent))
    try:
        _write_all(stage, mesh, arrays, manifest)
        if out_dir.is_dir():  # keep the user's own files
            ours = set(FILES.values())
            for entry in out_dir.iterdir():
                if entry.name in ours:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.copytree(entry, stage / entry.name, symlinks=True)
                else:
                    shutil.copy2(entry, stage / entry.name, follow_symlinks=False)
        _set_modes(stage, out_dir)
        _swap_in(stage, out_dir)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return manifest


# --------------------------------------------------------------------------- load


def _require(manifest: dict, key: str, where: Path) -> Any:
    if key not in manifest:
        raise InvrenderError(f"{where} lacks the key {key!r}; {_REEXPORT}")
    return manifest[key]


def _read_map(root: Path, name: str, file: str) -> torch.Tensor:
    path = root / file
    if not path.is_file():
        raise InvrenderError(f"package {root} is missing {file}; {_REEXPORT}")
    try:
        a = read_exr(path)
    except InvrenderError as e:
        raise InvrenderError(f"{e}; {_REEXPORT}") from None
    c = MAP_CHANNELS[name]
    if a.shape[-1] == 4 and c == 3:
        a = a[..., :3]
    if a.shape[-1] != c:
        raise InvrenderError(f"{path} has {a.shape[-1]} channels, expected {c}; {_REEXPORT}")
    if not np.isfinite(a).all():
        raise InvrenderError(f"{path} has non-finite values; {_REEXPORT}")
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _load_obj(root: Path, file: str) -> Mesh:
    """``mesh.obj`` through :func:`load_mesh`, keeping the file's vertex normals.

    ``load_mesh`` loads with ``force="mesh"``, which in trimesh 5 drops the ``vn`` of
    the file and recomputes normals from the faces; a plain ``trimesh.load`` of the
    same file keeps them, so they are taken from there when the vertices agree.
    """
    import trimesh

    path = root / file
    if not path.is_file():
        raise InvrenderError(f"package {root} is missing {file}; {_REEXPORT}")
    try:
        mesh = load_mesh(path)
        plain = trimesh.load(str(path), process=False)
    except InvrenderError as e:
        raise InvrenderError(f"{e}; {_REEXPORT}") from None
    except Exception as e:  # trimesh raises assorted errors on bad files
        raise InvrenderError(f"cannot read mesh {path}: {e}; {_REEXPORT}") from None
    if isinstance(plain, trimesh.Trimesh) and plain.vertices.shape == tuple(mesh.positions.shape) \
            and np.allclose(plain.vertices, mesh.positions.numpy(), atol=1e-6):
        normals = np.array(plain.vertex_normals, dtype=np.float64)
        mesh = Mesh.from_arrays(mesh.positions, mesh.faces, mesh.uvs, normals)
    return mesh


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    if not path.is_file():
        raise InvrenderError(f"package {path.parent} is missing {path.name}; {_REEXPORT}")
    with open(path, "rb") as f:
        head = f.read(len(magic))
    if head != magic:
        raise InvrenderError(f"{path} is not a {what} file; {_REEXPORT}")


def load_package(path: str | os.PathLike) -> Package:
    """Load a package written by :func:`export_package`.

    Returns:
        A :class:`Package` with float32 CPU maps (normal as unit vectors).
    Raises:
        InvrenderError: the directory, the manifest or a file is missing or malformed
            (one line naming the file and the fix).
    """
    root = Path(path)
    if not root.is_dir():
        raise InvrenderError(f"package directory not found: {root}; export one with "
                             "`invrender export` or pass the right path")
    mpath = root / FILES["manifest"]
    if not mpath.is_file():
        raise InvrenderError(f"{root} has no {FILES['manifest']}: it is not a complete "
                             f"invrender package; {_REEXPORT}")
    try:
        manifest = read_json(mpath)
    except InvrenderError as e:
        raise InvrenderError(f"{e}; {_REEXPORT}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InvrenderError(f"{mpath} is not an invrender package manifest; {_REEXPORT}")
    version = manifest.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise InvrenderError(f"{mpath} has a bad format_version {version!r}; {_REEXPORT}")
    if version > FORMAT_VERSION:
        raise InvrenderError(f"{mpath} has format_version {version}, newer than this "
                             f"invrender reads ({FORMAT_VERSION}); upgrade invrender")
    files = _require(manifest, "files", mpath)
    material = _require(manifest, "material", mpath)
    try:
        height_scale = float(_require(manifest, "height_scale", mpath))
        map_files = {k: str(files["maps"][k]) for k in MAP_NAMES}
        mesh_file, glb_file = str(files["mesh"]), str(files["glb"])
        png_file = str(files["height_png"])
        encoding = str(manifest["normal_map"]["exr_encoding"])
    except (KeyError, TypeError, ValueError) as e:
        raise InvrenderError(f"{mpath} is malformed ({type(e).__name__}: {e}); "
                             f"{_REEXPORT}") from None
    if not isinstance(material, dict):
        raise InvrenderError(f"{mpath}: 'material' must be an object; {_REEXPORT}")

    maps = {k: _read_map(root, k, f) for k, f in map_files.items()}
    if encoding == "unit":
        n = maps["normal"]
        maps["normal"] = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    elif encoding == "0.5*n+0.5":
        maps["normal"] = decode_normal(maps["normal"])
    else:
        raise InvrenderError(f"{mpath}: unknown normal_map.exr_encoding {encoding!r} "
                             f"(expected 'unit' or '0.5*n+0.5'); {_REEXPORT}")

    mesh = _load_obj(root, mesh_file)
    _check_magic(root / glb_file, b"glTF", "glTF binary (.glb)")
    _check_magic(root / png_file, b"\x89PNG\r\n\x1a\n", "PNG")
    return Package(mesh=mesh, maps=MaterialMaps(**maps), material=dict(material),
                   height_scale=height_scale, manifest=manifest, path=root)


__all__ = ["FILES", "FORMAT", "FORMAT_VERSION", "Package", "export_package", "glb_bytes",
           "load_package"]
