"""Export recovered materials as a self-describing package, and load it back.

A package is one directory::

    material.glb     glTF 2.0 binary: the mesh (positions, normals, uv, TANGENT) and a
                     metallic-roughness PBR material approximating the model (baseColor =
                     sRGB diffuse reflectance with the alpha map in A, metallicRoughness
                     G = roughness and B = metallic, normal texture)
    height.png       16-bit grayscale height in [0, 1] (times ``height_scale``)
    <param>.exr      one map per parameter of the shading model (its ``ParamSpec`` name:
                     ``albedo.exr`` [H, W, 3] and ``roughness.exr`` [H, W, 1] for
                     ``lambert_ggx``, ``specular.exr`` and ``shininess.exr`` for Phong, ...),
                     linear float32, exact
    height.exr       [H, W, 1] height in [0, 1]        (float32, exact)
    normal.exr       [H, W, 3] unit tangent-space normal, NOT encoded (see manifest)
    alpha.exr        optional [H, W, 1] straight (unassociated) alpha in [0, 1]
    lightmap.exr     optional [H, W, 3] precomputed diffuse light (see below)
    mesh.obj         the mesh (``vt`` with ``v`` up, as OBJ expects)
    manifest.json    format version, shading model and constants, conventions, files

The EXRs and ``mesh.obj`` are the authoritative data (the viewer reads them); the glb
is the interchange copy for other tools (its PBR model only approximates ours: glTF
has no ``k_s`` blend, no Phong lobe and no light map).

- **Alpha map** (``alpha.exr``, manifest ``"alpha"``): straight coverage ``α``; the
  manifest's ``mode`` is ``"blend"`` (composite ``α·L + (1 − α)·background``) or
  ``"test"`` (discard where ``α < cutoff``), as glTF's ``alphaMode`` BLEND / MASK.
- **Light map** (``lightmap.exr``, manifest ``"lightmap"``): linear RGB incident
  diffuse light in radiance units (irradiance/π), the game-engine "baked light map"
  convention: the renderers add ``ρ_d(uv) · lightmap(uv)`` to the direct lighting of
  the lights, ``ρ_d`` being the model's ``diffuse_param`` map (``albedo``,
  ``base_color``) — as :func:`invrender.shading.render.render` does.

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
from invrender.scene.maps import MaterialMaps, decode_normal, encode_normal
from invrender.scene.mesh import Mesh, load_mesh, save_obj

FORMAT = "invrender-package"
FORMAT_VERSION = 2  # 2: maps named by the model's parameters, optional alpha and light map

#: File names of a ``lambert_ggx`` package (the manifest lists each package's own
#: files under ``"files"``; other models have other parameter maps, see :func:`map_file`).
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

#: The files every package has whatever its model.
FIXED_FILES: tuple[str, ...] = ("material.glb", "height.png", "mesh.obj", "manifest.json")

#: Maps that are not model parameters, with their channels (``[H, W, C]``).
GEOMETRY_MAPS: dict[str, int] = {"height": 1, "normal": 3}
OPTIONAL_MAPS: dict[str, int] = {"alpha": 1, "lightmap": 3}

#: Channels of the maps of a ``lambert_ggx`` package.
MAP_CHANNELS: dict[str, int] = {"albedo": 3, "roughness": 1, **GEOMETRY_MAPS}

ALPHA_MODES = ("blend", "test")
ALPHA_CONVENTION = ("straight (unassociated) alpha in [0, 1], read bilinearly at the uv; "
                    "'test': fragments with alpha < cutoff are discarded, the rest are "
                    "opaque; 'blend': alpha * L + (1 - alpha) * background, the nearest "
                    "surface only (layers behind it are not composited: no sorting)")
LIGHTMAP_CONVENTION = ("linear RGB incident diffuse light in radiance units (irradiance / "
                       "pi), read bilinearly at the uv: L = direct lights + rho_d(uv) * "
                       "lightmap(uv), rho_d the model's diffuse parameter map")


def map_file(name: str) -> str:
    """The file name of map ``name`` inside a package (``<name>.exr``)."""
    return f"{name}.exr"


NORMAL_CONVENTION = (
    "glTF tangent space: +X along dp/du (vertex TANGENT.xyz), +Y toward decreasing v "
    "(bitangent = TANGENT.w * cross(N, T)), +Z out of the surface")

_REEXPORT = "re-export it with `invrender export`"


def _model_spec(model: str):
    """The registered :class:`~invrender.shading.models.ModelSpec` of ``model``."""
    from invrender.shading.models import MODELS

    if model not in MODELS:
        raise InvrenderError(f"material model {model!r} is unknown; use one of {sorted(MODELS)}")
    return MODELS[model]


def expected_channels(model: str) -> dict[str, int]:
    """Channels of every map a package of ``model`` holds: the model's parameters (in
    ``ParamSpec`` order), then ``height`` and ``normal``, then the optional maps."""
    spec = _model_spec(model)
    return {**{p.name: p.channels for p in spec.params}, **GEOMETRY_MAPS, **OPTIONAL_MAPS}


@dataclass
class Package:
    """A loaded package.

    Attributes:
        mesh: the mesh (from ``mesh.obj``; tangents recomputed, uv ``v`` down).
        maps: float32 CPU maps ``[H, W, C]`` by name: the model's parameters (e.g.
            albedo ``[H, W, 3]``, roughness ``[H, W, 1]``), height ``[H, W, 1]``,
            normal ``[H, W, 3]`` (unit vectors), and ``alpha`` ``[H, W, 1]`` /
            ``lightmap`` ``[H, W, 3]`` where the package has them.
        material: the material dict (``{"model": "lambert_ggx", "k_s": ...}``).
        height_scale: world units of height 1.
        manifest: the parsed ``manifest.json``.
        path: the package directory.
    """

    mesh: Mesh
    maps: dict[str, torch.Tensor]
    material: dict
    height_scale: float
    manifest: dict
    path: Path | None = field(default=None)

    @property
    def model(self) -> str:
        return str(self.manifest.get("model", self.material.get("model", "lambert_ggx")))

    @property
    def spec(self):
        """The model's :class:`~invrender.shading.models.ModelSpec`."""
        return _model_spec(self.model)

    @property
    def params(self) -> dict[str, torch.Tensor]:
        """The model's parameter maps, in ``ParamSpec`` order."""
        return {p.name: self.maps[p.name] for p in self.spec.params}

    @property
    def constants(self) -> dict[str, float]:
        """Every constant of the model: the package's value, else the model's default."""
        given = {**self.material, **self.manifest.get("constants", {})}
        return {k: float(given.get(k, v)) for k, v in self.spec.constants.items()}

    @property
    def alpha(self) -> torch.Tensor | None:
        """The alpha map ``[H, W, 1]`` or None."""
        return self.maps.get("alpha")

    @property
    def lightmap(self) -> torch.Tensor | None:
        """The light map ``[H, W, 3]`` or None."""
        return self.maps.get("lightmap")

    @property
    def alpha_mode(self) -> str:
        """``"blend"`` or ``"test"`` as the manifest declares; ``"opaque"`` without an
        alpha map."""
        if self.alpha is None:
            return "opaque"
        return str((self.manifest.get("alpha") or {}).get("mode", "blend"))

    @property
    def alpha_cutoff(self) -> float:
        """The alpha-test threshold of the manifest (0.5 by default)."""
        return float((self.manifest.get("alpha") or {}).get("cutoff", 0.5))

    @property
    def uv_scale(self) -> tuple[float, float]:
        """``(|∂p/∂u|, |∂p/∂v|)`` of the mesh as recorded in the manifest."""
        su, sv = self.manifest.get("uv_scale") or self.mesh.uv_scale()
        return float(su), float(sv)


# --------------------------------------------------------------------------- export


MapsLike = MaterialMaps | dict[str, torch.Tensor]


def _as_dict(maps: MapsLike, model: str) -> dict[str, torch.Tensor]:
    """The maps a ``model`` package needs, from a :class:`MaterialMaps` (its other
    fields are left out) or a dict (an unknown name is an error)."""
    want = expected_channels(model)
    if isinstance(maps, MaterialMaps):
        return {k: v for k, v in maps.as_dict().items() if k in want}
    if not isinstance(maps, dict):
        raise InvrenderError(f"maps must be a MaterialMaps or a dict of [H, W, C] tensors, got "
                             f"{type(maps).__name__}")
    extra = sorted(set(maps) - set(want))
    if extra:
        raise InvrenderError(f"maps {extra} are not maps of model {model!r}; it takes "
                             f"{list(want)}")
    return dict(maps)


def _check_inputs(mesh: Mesh, maps: MapsLike, material: dict, height_scale: float
                  ) -> tuple[dict[str, np.ndarray], str, dict[str, float | int | str | bool]]:
    """Validate and convert to float32 numpy; return (maps, model, constants)."""
    if not isinstance(material, dict):
        raise InvrenderError(f"material must be a mapping like {{'model': 'lambert_ggx', "
                             f"'k_s': 0.04}}, got {type(material).__name__}")
    model = str(material.get("model", "lambert_ggx"))
    spec = _model_spec(model)
    given = _as_dict(maps, model)
    want = expected_channels(model)
    missing = [k for k in want if k not in OPTIONAL_MAPS and k not in given]
    if missing:
        raise InvrenderError(f"model {model!r} needs the map(s) {missing}; got {sorted(given)}")
    arrays: dict[str, np.ndarray] = {}
    for name, c in want.items():
        if name not in given or given[name] is None:
            continue
        t = torch.as_tensor(given[name])
        shape = tuple(t.shape)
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
    constants: dict[str, float | int | str | bool] = {}
    for k, v in material.items():
        if k == "model":
            continue
        if isinstance(v, bool | int | float | str):
            constants[k] = v
        else:
            raise InvrenderError(f"material.{k} = {v!r} is not a number or string; material "
                                 "constants must be scalars")
    for k, v in spec.constants.items():
        constants.setdefault(k, v)
    return arrays, model, constants


def _u8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _resized(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``[H, W, C]`` resampled bilinearly to ``shape`` (unchanged when it matches)."""
    if a.shape[:2] == tuple(shape):
        return a
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None]
    t = torch.nn.functional.interpolate(t, size=tuple(shape), mode="bilinear",
                                        align_corners=False)
    return t[0].permute(1, 2, 0).numpy()


def gltf_roughness(maps: dict[str, np.ndarray]) -> np.ndarray:
    """The glTF perceptual roughness ``[H, W, 1]`` nearest to a model's lobe maps:
    ``roughness`` itself; from a Phong ``shininess`` ``n`` the Beckmann-equivalent
    ``(2/(n + 2))^(1/4)`` (``α² = 2/(n + 2)``, roughness = √α); from Ward's
    ``alpha_x, alpha_y`` ``(α_x α_y)^(1/4)``; else 1 (a purely diffuse model)."""
    if "roughness" in maps:
        return maps["roughness"]
    if "shininess" in maps:
        return (2.0 / (np.maximum(maps["shininess"], 0.0) + 2.0)) ** 0.25
    if "alpha_x" in maps and "alpha_y" in maps:
        ay = _resized(maps["alpha_y"], maps["alpha_x"].shape[:2])
        return np.sqrt(np.sqrt(np.maximum(maps["alpha_x"] * ay, 0.0)))
    h, w = maps["normal"].shape[:2]
    return np.ones((h, w, 1), np.float32)


def glb_bytes(mesh: Mesh, maps: MaterialMaps | dict[str, np.ndarray],
              model: str = "lambert_ggx", alpha_mode: str = "blend",
              alpha_cutoff: float = 0.5) -> bytes:
    """The glTF 2.0 binary of ``mesh`` with a PBR material made from ``maps``.

    baseColor is the model's diffuse parameter (sRGB; grey 0.5 for a model without
    one) with the ``alpha`` map, where given, in A (``alphaMode`` BLEND or MASK with
    ``alphaCutoff``); metallicRoughness has G = :func:`gltf_roughness` and B = the
    ``metallic`` map (0 without one).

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
    spec = _model_spec(model)
    diffuse = maps.get(spec.diffuse_param) if spec.diffuse_param else None
    if diffuse is None or diffuse.shape[-1] != 3:
        h, w = maps["normal"].shape[:2]
        diffuse = np.full((h, w, 3), 0.5, np.float32)
    base = _u8(linear_to_srgb(diffuse))
    gltf_alpha: dict[str, Any] = {}
    if maps.get("alpha") is not None:
        a = _u8(_resized(maps["alpha"], base.shape[:2])[..., 0])
        albedo = Image.fromarray(np.concatenate([base, a[..., None]], -1), mode="RGBA")
        gltf_alpha = {"alphaMode": "BLEND"} if alpha_mode == "blend" else \
            {"alphaMode": "MASK", "alphaCutoff": float(alpha_cutoff)}
    else:
        albedo = Image.fromarray(base, mode="RGB")
    rough = gltf_roughness(maps)
    r = _u8(rough[..., 0])
    metal = maps.get("metallic")
    b = _u8(_resized(metal, r.shape)[..., 0]) if metal is not None else np.zeros_like(r)
    mr = np.stack([np.zeros_like(r), r, b], axis=-1)  # R unused, G roughness, B metallic
    normal_enc = encode_normal(torch.as_tensor(maps["normal"])).numpy()
    material = PBRMaterial(
        name="invrender",
        baseColorTexture=albedo,
        baseColorFactor=[255, 255, 255, 255],
        metallicRoughnessTexture=Image.fromarray(mr, mode="RGB"),
        metallicFactor=1.0,  # times B
        roughnessFactor=1.0,
        normalTexture=Image.fromarray(_u8(normal_enc), mode="RGB"),
        doubleSided=False,
        **gltf_alpha,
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


def _manifest(arrays: dict[str, np.ndarray], model: str, constants: dict, height_scale: float,
              mesh: Mesh, alpha_mode: str, alpha_cutoff: float) -> dict:
    spec = _model_spec(model)
    res = {k: [int(a.shape[0]), int(a.shape[1])] for k, a in arrays.items()}
    params = [p.name for p in spec.params]
    roles = {**{k: "parameter" for k in params}, "height": "height", "normal": "normal",
             "alpha": "alpha", "lightmap": "lightmap"}
    su, sv = mesh.uv_scale()
    main = spec.diffuse_param if spec.diffuse_param in res else params[0]
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "writer": f"invrender {__version__}",
        "model": model,
        "constants": constants,
        "material": {"model": model, **constants},
        "parameters": params,
        "diffuse_param": spec.diffuse_param,
        "height_scale": float(height_scale),
        "uv_scale": [su, sv],
        "resolution": res[main],
        "map_resolution": res,
        "maps": {k: {"file": map_file(k), "channels": int(a.shape[-1]), "role": roles[k]}
                 for k, a in arrays.items()},
        "mesh": {"vertices": int(mesh.positions.shape[0]), "faces": mesh.num_faces},
        "files": {
            "glb": FILES["glb"],
            "mesh": FILES["obj"],
            "height_png": FILES["height_png"],
            "maps": {k: map_file(k) for k in arrays},
        },
        "conventions": {
            "uv": "origin at the top-left of row 0, u right, v down (glTF); mesh.obj stores "
                  "vt with v up",
            "albedo": "linear in the EXRs; sRGB 8-bit in the glb baseColorTexture",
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
    if "alpha" in arrays:
        manifest["alpha"] = {"mode": alpha_mode, "cutoff": float(alpha_cutoff),
                             "convention": ALPHA_CONVENTION}
    if "lightmap" in arrays:
        manifest["lightmap"] = {"multiplies": spec.diffuse_param,
                                "convention": LIGHTMAP_CONVENTION}
    return manifest


def _write_all(stage: Path, mesh: Mesh, arrays: dict[str, np.ndarray], manifest: dict) -> None:
    for name, a in arrays.items():
        write_exr(stage / map_file(name), a)
    write_png(stage / FILES["height_png"], arrays["height"][..., 0], srgb=False, bits=16)
    save_obj(mesh, stage / FILES["obj"])
    alpha = manifest.get("alpha") or {}
    data = glb_bytes(mesh, arrays, manifest["model"], alpha.get("mode", "blend"),
                     alpha.get("cutoff", 0.5))
    with atomic_path(stage / FILES["glb"]) as tmp:
        tmp.write_bytes(data)
    write_json(stage / FILES["manifest"], manifest)  # last: marks a complete package


def package_files(manifest: dict) -> set[str]:
    """The file names a package's manifest claims (fixed files and its maps)."""
    files = set(FIXED_FILES)
    try:
        files |= {str(f) for f in manifest["files"]["maps"].values()}
    except (KeyError, TypeError, AttributeError):
        pass
    return files


def _set_modes(stage: Path, out_dir: Path, names: set[str]) -> None:
    """Give the staged directory and its ``names`` ordinary modes (``mkdtemp``/``mkstemp``
    create them private): the old package's directory mode, else ``0o777 & ~umask``."""
    umask = os.umask(0)
    os.umask(umask)
    dir_mode = (out_dir.stat().st_mode & 0o7777) if out_dir.is_dir() else (0o777 & ~umask)
    os.chmod(stage, dir_mode)
    for name in names:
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




def export_package(out_dir: str | os.PathLike, mesh: Mesh, maps: MapsLike, material: dict,
                   height_scale: float, *, alpha: torch.Tensor | None = None,
                   lightmap: torch.Tensor | None = None, alpha_mode: str = "blend",
                   alpha_cutoff: float = 0.5) -> dict:
    """Write a package (see the module docstring) into ``out_dir``, atomically.

    Files of an existing package that are not package files (e.g. notes) are kept;
    the maps of the package it replaces are not.

    Args:
        out_dir: the package directory (created; an existing package is replaced).
        mesh: the mesh, uv ``v`` down.
        maps: a :class:`MaterialMaps` or a dict of ``[H, W, C]`` maps by name: every
            parameter of the model (``ParamSpec`` names, e.g. albedo ``[H, W, 3]``,
            roughness ``[H, W, 1]``), height ``[H, W, 1]``, normal ``[H, W, 3]`` (unit
            tangent-space vectors); optionally ``alpha`` and ``lightmap``.
        material: ``{"model": "lambert_ggx", "k_s": float, ...}`` (scalar constants;
            the model's missing constants are written with their defaults).
        height_scale: world units of height 1.
        alpha: ``[H, W, 1]`` straight alpha in [0, 1] (optional).
        lightmap: ``[H, W, 3]`` linear diffuse light (optional; see the module docstring).
        alpha_mode: ``"blend"`` or ``"test"``, how viewers use the alpha map.
        alpha_cutoff: the alpha-test threshold (fragments with ``α < cutoff`` vanish).
    Returns:
        The manifest dict (as written to ``manifest.json``).
    Raises:
        ValueError: a map has the wrong shape.
        InvrenderError: bad values, or ``out_dir`` is a non-empty directory that is not a
            package (it is never overwritten).
    """
    out_dir = Path(out_dir)
    if alpha is not None or lightmap is not None:
        name = str(material.get("model", "lambert_ggx")) if isinstance(material, dict) \
            else "lambert_ggx"
        maps = _as_dict(maps, name)
        if alpha is not None:
            maps["alpha"] = alpha
        if lightmap is not None:
            maps["lightmap"] = lightmap
    if alpha_mode not in ALPHA_MODES:
        raise InvrenderError(f"alpha_mode must be one of {ALPHA_MODES}, got {alpha_mode!r}")
    if not (isinstance(alpha_cutoff, int | float) and 0.0 <= alpha_cutoff <= 1.0):
        raise InvrenderError(f"alpha_cutoff must be a number in [0, 1], got {alpha_cutoff!r}")
    arrays, model, constants = _check_inputs(mesh, maps, material, height_scale)
    if out_dir.exists() and not out_dir.is_dir():
        raise InvrenderError(f"export target {out_dir} is a file; pass a directory path")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / FILES["manifest"]).is_file():
        raise InvrenderError(f"{out_dir} is not empty and holds no {FILES['manifest']}; refusing "
                             "to replace it: export into a new or empty directory")
    manifest = _manifest(arrays, model, constants, float(height_scale), mesh, alpha_mode,
                         float(alpha_cutoff))
    ours = package_files(manifest)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".staging",
                                  dir=out_dir.parent))
    try:
        _write_all(stage, mesh, arrays, manifest)
        if out_dir.is_dir():  # keep the user's own files
            old = set(FILES.values()) | ours
            try:
                old |= package_files(read_json(out_dir / FILES["manifest"]))
            except InvrenderError:
                pass
            for entry in out_dir.iterdir():
                if entry.name in old:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.copytree(entry, stage / entry.name, symlinks=True)
                else:
                    shutil.copy2(entry, stage / entry.name, follow_symlinks=False)
        _set_modes(stage, out_dir, ours)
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


def _read_map(root: Path, file: str, channels: int) -> torch.Tensor:
    path = root / file
    if not path.is_file():
        raise InvrenderError(f"package {root} is missing {file}; {_REEXPORT}")
    try:
        a = read_exr(path)
    except InvrenderError as e:
        raise InvrenderError(f"{e}; {_REEXPORT}") from None
    if a.shape[-1] == 4 and channels == 3:
        a = a[..., :3]
    if a.shape[-1] != channels:
        raise InvrenderError(f"{path} has {a.shape[-1]} channels, expected {channels}; "
                             f"{_REEXPORT}")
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

    Reads format versions 1 (``lambert_ggx`` maps only) and 2.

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
    if not isinstance(material, dict):
        raise InvrenderError(f"{mpath}: 'material' must be an object; {_REEXPORT}")
    model = str(manifest.get("model", material.get("model", "lambert_ggx")))
    try:
        want = expected_channels(model)
    except InvrenderError as e:
        raise InvrenderError(f"{mpath}: {e}; upgrade invrender or {_REEXPORT}") from None
    try:
        height_scale = float(_require(manifest, "height_scale", mpath))
        listed = {str(k): str(f) for k, f in dict(files["maps"]).items()}
        mesh_file, glb_file = str(files["mesh"]), str(files["glb"])
        png_file = str(files["height_png"])
        encoding = str(manifest["normal_map"]["exr_encoding"])
    except (KeyError, TypeError, ValueError) as e:
        raise InvrenderError(f"{mpath} is malformed ({type(e).__name__}: {e}); "
                             f"{_REEXPORT}") from None
    unknown = sorted(set(listed) - set(want))
    missing = [k for k in want if k not in OPTIONAL_MAPS and k not in listed]
    if unknown or missing:
        raise InvrenderError(f"{mpath}: the maps of model {model!r} are {list(want)} "
                             f"(alpha and lightmap optional); the manifest lists "
                             f"{sorted(listed)}; {_REEXPORT}")

    maps = {k: _read_map(root, listed[k], c) for k, c in want.items() if k in listed}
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
    return Package(mesh=mesh, maps=maps, material=dict(material),
                   height_scale=height_scale, manifest=manifest, path=root)


__all__ = ["ALPHA_MODES", "FILES", "FIXED_FILES", "FORMAT", "FORMAT_VERSION", "GEOMETRY_MAPS",
           "OPTIONAL_MAPS", "Package", "expected_channels", "export_package", "glb_bytes",
           "gltf_roughness", "load_package", "map_file", "package_files"]
