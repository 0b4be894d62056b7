"""Export recovered materials as a self-describing package, and load it back.

A package is one directory::

    material.glb     glTF 2.0 binary: the mesh (positions, normals, uv, TANGENT) and a
                     metallic-roughness PBR material approximating the model
                     (:mod:`invrender.export.gltf`)
    height.png       16-bit grayscale height in [0, 1] (the relief is
                     ``height_scale · h − height_bias`` world units above the mesh)
    <param>.exr      one map per parameter of the shading model (its ``ParamSpec`` name:
                     ``albedo.exr`` [H, W, 3] and ``roughness.exr`` [H, W, 1] for the
                     default model, ``specular.exr`` and ``shininess.exr`` for Phong,
                     ...), linear float32, exact
    height.exr       [H, W, 1] height in [0, 1]        (float32, exact)
    normal.exr       [H, W, 3] unit tangent-space normal, NOT encoded (see manifest)
    alpha.exr        optional [H, W, 1] straight (unassociated) alpha in [0, 1]
    lightmap.exr     optional [H, W, 3] precomputed diffuse light (see below)
    mesh.obj         the mesh (``vt`` with ``v`` up, as OBJ expects)
    <map>.bc1.dds    optional (``compress``): BC1 / BC5 block-compressed copies with full
    normal.bc5.dds   mip chains for real-time viewers (:mod:`invrender.export.dds`)
    manifest.json    format version, material (model and constants), conventions, files

The EXRs and ``mesh.obj`` are the authoritative data (the viewer reads them); the glb
is the interchange copy for other tools. The DDS files (manifest ``"compressed"``) are
lossy copies of the colour parameters and the normal map beside the exact EXRs.

- **Alpha map** (``alpha.exr``, manifest ``"alpha"``): straight coverage ``α``; the
  manifest's ``mode`` is ``"blend"`` (composite ``α·L + (1 − α)·background``) or
  ``"test"`` (discard where ``α < cutoff``), as glTF's ``alphaMode`` BLEND / MASK
  (:class:`~invrender.shading.settings.AlphaSettings`).
- **Tangent frame** (manifest ``normal_map.tangent_frame``): ``"vertex"`` (the
  default) or ``"face"``, the frame the normal map was made for. With ``"face"``
  (Mitsuba 3's ``normalmap`` frame: each face's own ``∂p/∂u``) ``material.glb`` is
  unwelded, each face's three vertices carrying that face's ``TANGENT``, so a glTF
  viewer's interpolated tangents are the face's; :func:`load_package` gives the mesh
  in the same form.
- **Light map** (``lightmap.exr``, manifest ``"lightmap"``): linear RGB incident
  diffuse light in radiance units (irradiance/π), the game-engine "baked light map"
  convention: the renderers add ``ρ_d(uv) · lightmap(uv)`` to the direct lighting of
  the lights, ``ρ_d`` being the model's ``diffuse_param`` map (``albedo``,
  ``base_color``) — as :func:`invrender.render.image.render` does.

The whole directory is written atomically (:func:`invrender.io.atomic_directory`): a
failed export leaves an existing package exactly as it was.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from invrender.data import checks
from invrender.errors import InvrenderError
from invrender.export.dds import (
    CompressedMap,
    compress_map,
    compressible_maps,
    read_compressed,
    write_dds,
)
from invrender.export.gltf import glb_bytes
from invrender.export.manifest import (
    _REEXPORT,
    FILES,
    FIXED_FILES,
    FORMAT,
    FORMAT_VERSION,
    GEOMETRY_MAPS,
    MAP_CHANNELS,
    OPTIONAL_MAPS,
    ExportOptions,
    build_manifest,
    expected_channels,
    map_file,
    package_files,
    tangent_frame_of,
)
from invrender.io import (
    atomic_directory,
    atomic_path,
    read_exr,
    read_json,
    write_exr,
    write_json,
    write_png,
)
from invrender.scene.maps import MaterialMaps, decode_normal
from invrender.scene.mesh import Mesh, load_mesh, save_obj
from invrender.shading.models import DEFAULT_MODEL, Material, ModelSpec
from invrender.shading.settings import AlphaSettings


@dataclass
class Package:
    """A loaded package.

    Attributes:
        mesh: the mesh (from ``mesh.obj``; tangents recomputed, uv ``v`` down; for a
            package whose normal map is in the ``"face"`` frame,
            :meth:`~invrender.scene.mesh.Mesh.with_face_tangents`).
        maps: float32 CPU maps ``[H, W, C]`` by name: the model's parameters (e.g.
            albedo ``[H, W, 3]``, roughness ``[H, W, 1]``), height ``[H, W, 1]``,
            normal ``[H, W, 3]`` (unit vectors), and ``alpha`` ``[H, W, 1]`` /
            ``lightmap`` ``[H, W, 3]`` where the package has them.
        material: the model and all its constants.
        height_scale: world units of height 1.
        manifest: the parsed ``manifest.json``.
        height_bias: the lecture notes' ``b``: the relief is ``height_scale · h − b``
            world units above the mesh (viewers' default parallax bias; 0 in packages
            that predate it).
        path: the package directory.
        compressed: block-compressed mip chains by map name (``albedo`` BC1,
            ``normal`` BC5, ...) where the package has them
            (:class:`~invrender.export.dds.CompressedMap`).
    """

    mesh: Mesh
    maps: dict[str, torch.Tensor]
    material: Material
    height_scale: float
    manifest: dict
    path: Path | None = field(default=None)
    compressed: dict[str, CompressedMap] = field(default_factory=dict)
    height_bias: float = 0.0

    @property
    def model(self) -> str:
        return self.material.model

    @property
    def spec(self) -> ModelSpec:
        """The model's :class:`~invrender.shading.models.ModelSpec`."""
        return self.material.spec

    @property
    def params(self) -> dict[str, torch.Tensor]:
        """The model's parameter maps, in ``ParamSpec`` order."""
        return {p.name: self.maps[p.name] for p in self.spec.params}

    @property
    def constants(self) -> dict[str, float]:
        """Every constant of the model (the package's value, else the model's default)."""
        return dict(self.material.constants)

    @property
    def alpha(self) -> torch.Tensor | None:
        """The alpha map ``[H, W, 1]`` or None."""
        return self.maps.get("alpha")

    @property
    def lightmap(self) -> torch.Tensor | None:
        """The light map ``[H, W, 3]`` or None."""
        return self.maps.get("lightmap")

    @property
    def alpha_settings(self) -> AlphaSettings:
        """How the manifest says to apply the alpha map (``"opaque"`` without one)."""
        if self.alpha is None:
            return AlphaSettings("opaque")
        entry = self.manifest.get("alpha") or {}
        return AlphaSettings(str(entry.get("mode", "blend")), float(entry.get("cutoff", 0.5)))

    @property
    def alpha_mode(self) -> str:
        """``"blend"`` or ``"test"`` as the manifest declares; ``"opaque"`` without an
        alpha map."""
        return self.alpha_settings.mode

    @property
    def alpha_cutoff(self) -> float:
        """The alpha-test threshold of the manifest (0.5 by default)."""
        return self.alpha_settings.cutoff

    @property
    def uv_scale(self) -> tuple[float, float]:
        """``(|∂p/∂u|, |∂p/∂v|)`` of the mesh as recorded in the manifest."""
        su, sv = self.manifest.get("uv_scale") or self.mesh.uv_scale()
        return float(su), float(sv)


# --------------------------------------------------------------------------- export


MapsLike = MaterialMaps | Mapping[str, torch.Tensor]


def _as_dict(maps: MapsLike, spec: ModelSpec) -> dict[str, torch.Tensor]:
    """The maps a package of ``spec`` takes, from a :class:`MaterialMaps` (its other
    fields are left out) or a mapping (an unknown name is an error)."""
    want = expected_channels(spec.name)
    if isinstance(maps, MaterialMaps):
        return {k: v for k, v in maps.as_dict().items() if k in want}
    if not isinstance(maps, Mapping):
        raise InvrenderError(f"maps must be a MaterialMaps or a dict of [H, W, C] tensors, got "
                             f"{type(maps).__name__}")
    extra = sorted(set(maps) - set(want))
    if extra:
        raise InvrenderError(f"maps {extra} are not maps of model {spec.name!r}; it takes "
                             f"{list(want)}")
    return {k: v for k, v in maps.items() if v is not None}


def _check_maps(mesh: Mesh, maps: MapsLike, spec: ModelSpec) -> dict[str, np.ndarray]:
    """Validate the maps and convert them to float32 numpy ``[H, W, C]``."""
    given = _as_dict(maps, spec)
    want = expected_channels(spec.name)
    missing = [k for k in want if k not in OPTIONAL_MAPS and k not in given]
    if missing:
        raise InvrenderError(f"model {spec.name!r} needs the map(s) {missing}; got "
                             f"{sorted(given)}")
    arrays: dict[str, np.ndarray] = {}
    for name, c in want.items():
        if name not in given:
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
    return arrays


def _check_alpha(arrays: Mapping[str, np.ndarray], alpha: AlphaSettings | None
                 ) -> AlphaSettings | None:
    """The alpha settings to record: None without an alpha map; blend by default."""
    if alpha is not None and not isinstance(alpha, AlphaSettings):
        raise InvrenderError(f"alpha must be an AlphaSettings, got {type(alpha).__name__}")
    if "alpha" not in arrays:
        if alpha is not None and alpha.mode != "opaque":
            raise InvrenderError(f"alpha mode {alpha.mode!r} needs an alpha map: pass "
                                 "maps['alpha'] [H, W, 1]")
        return None
    alpha = AlphaSettings("blend") if alpha is None else alpha
    if alpha.mode == "opaque":
        raise InvrenderError("alpha mode 'opaque' would ignore maps['alpha']: leave the alpha "
                             "map out, or use mode 'blend' or 'test'")
    return alpha


def _write_all(stage: Path, mesh: Mesh, arrays: Mapping[str, np.ndarray], manifest: dict,
               alpha: AlphaSettings | None, compressed: Mapping[str, CompressedMap]) -> None:
    for name, a in arrays.items():
        write_exr(stage / map_file(name), a)
    for name, cm in compressed.items():
        write_dds(stage / manifest["files"]["compressed"][name], cm)
    write_png(stage / FILES["height_png"], arrays["height"][..., 0], srgb=False, bits=16)
    save_obj(mesh, stage / FILES["obj"])
    framed = mesh.with_face_tangents() if tangent_frame_of(manifest) == "face" else mesh
    data = glb_bytes(framed, arrays, manifest["model"], alpha)
    with atomic_path(stage / FILES["glb"]) as tmp:
        tmp.write_bytes(data)
    write_json(stage / FILES["manifest"], manifest)  # last: marks a complete package


def _keep_foreign_files(out_dir: Path, stage: Path, ours: set[str]) -> None:
    """Copy the entries of an existing package directory that are not package files
    (the user's notes, ...) into ``stage``; the old package's own files are dropped."""
    if not out_dir.is_dir():
        return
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


def export_package(out_dir: str | os.PathLike, mesh: Mesh, maps: MapsLike,
                   material: Material, height_scale: float, *, height_bias: float = 0.0,
                   alpha: AlphaSettings | None = None,
                   options: ExportOptions | None = None) -> dict:
    """Write a package (see the module docstring) into ``out_dir``, atomically.

    Files of an existing package that are not package files (e.g. notes) are kept;
    the maps of the package it replaces are not.

    Args:
        out_dir: the package directory (created; an existing package is replaced).
        mesh: the mesh, uv ``v`` down.
        maps: a :class:`MaterialMaps` or a dict of ``[H, W, C]`` maps by name: every
            parameter of the model (``ParamSpec`` names, e.g. albedo ``[H, W, 3]``,
            roughness ``[H, W, 1]``), height ``[H, W, 1]``, normal ``[H, W, 3]`` (unit
            tangent-space vectors); optionally ``alpha`` ``[H, W, 1]`` (straight alpha
            in [0, 1]) and ``lightmap`` ``[H, W, 3]`` (linear diffuse light; see the
            module docstring), as :func:`invrender.render.image.render` takes them.
        material: the model and its constants (all written, defaults included).
        height_scale: world units of height 1.
        height_bias: the relief's offset ``b``: the surface is ``height_scale · h − b``
            above the mesh (0: the mesh is the ``h = 0`` surface).
        alpha: how viewers apply the alpha map (``"blend"`` or ``"test"`` with its
            cutoff); None: blend where there is an alpha map.
        options: BC1 / BC5 copies and the normal map's tangent frame
            (:class:`~invrender.export.manifest.ExportOptions`; default: none, ``"vertex"``).
    Returns:
        The manifest dict (as written to ``manifest.json``).
    Raises:
        ValueError: a map has the wrong shape.
        InvrenderError: bad values, or ``out_dir`` is a non-empty directory that is not a
            package (it is never overwritten).
    """
    out_dir = Path(out_dir)
    if not isinstance(material, Material):
        raise InvrenderError(f"material must be a Material (e.g. Material.from_json({{"
                             f"'model': '{DEFAULT_MODEL}'}})), got {type(material).__name__}")
    arrays = _check_maps(mesh, maps, material.spec)
    alpha = _check_alpha(arrays, alpha)
    height_scale = checks.number(height_scale, "height_scale", 0.0)
    height_bias = checks.number(height_bias, "height_bias")
    options = ExportOptions() if options is None else options
    if out_dir.exists() and not out_dir.is_dir():
        raise InvrenderError(f"export target {out_dir} is a file; pass a directory path")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / FILES["manifest"]).is_file():
        raise InvrenderError(f"{out_dir} is not empty and holds no {FILES['manifest']}; refusing "
                             "to replace it: export into a new or empty directory")
    compressed = ({k: compress_map(arrays[k], fmt)
                   for k, fmt in compressible_maps(material.spec, list(arrays)).items()}
                  if options.compress else {})
    manifest = build_manifest(arrays, material, height_scale, height_bias, mesh, alpha,
                              compressed, options.tangent_frame)
    with atomic_directory(out_dir) as stage:
        _write_all(stage, mesh, arrays, manifest, alpha, compressed)
        _keep_foreign_files(out_dir, stage, package_files(manifest))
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
    """``mesh.obj`` through :func:`load_mesh` (the file's vertex normals kept)."""
    path = root / file
    if not path.is_file():
        raise InvrenderError(f"package {root} is missing {file}; {_REEXPORT}")
    try:
        return load_mesh(path)
    except InvrenderError as e:
        raise InvrenderError(f"{e}; {_REEXPORT}") from None


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    if not path.is_file():
        raise InvrenderError(f"package {path.parent} is missing {path.name}; {_REEXPORT}")
    with open(path, "rb") as f:
        head = f.read(len(magic))
    if head != magic:
        raise InvrenderError(f"{path} is not a {what} file; {_REEXPORT}")


def _read_manifest(root: Path) -> tuple[dict, Path]:
    """The parsed manifest of the package at ``root`` (format and version checked)."""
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
    return manifest, mpath


def _read_material(manifest: dict, mpath: Path) -> Material:
    """The manifest's material: ``"material"`` (version 1 and 2), its model overridden by
    ``"model"`` and its constants by ``"constants"`` where given."""
    entry = _require(manifest, "material", mpath)
    if not isinstance(entry, dict):
        raise InvrenderError(f"{mpath}: 'material' must be an object; {_REEXPORT}")
    entry = {**entry, **(manifest.get("constants") or {})}
    if "model" in manifest:
        entry["model"] = manifest["model"]
    try:
        return Material.from_json(entry, where=f"{mpath} material")
    except InvrenderError as e:
        raise InvrenderError(f"{e}; upgrade invrender or {_REEXPORT}") from None


def load_package(path: str | os.PathLike, *, compressed: bool = True) -> Package:
    """Load a package written by :func:`export_package`.

    Reads format versions 1 (the default model's maps only) and 2; with ``compressed``
    also its BC1 / BC5 maps (``Package.compressed``; otherwise left empty).

    Returns:
        A :class:`Package` with float32 CPU maps (normal as unit vectors).
    Raises:
        InvrenderError: the directory, the manifest or a file is missing or malformed
            (one line naming the file and the fix).
    """
    root = Path(path)
    manifest, mpath = _read_manifest(root)
    files = _require(manifest, "files", mpath)
    material = _read_material(manifest, mpath)
    want = expected_channels(material.model)
    try:
        height_scale = float(_require(manifest, "height_scale", mpath))
        height_bias = float(manifest.get("height_bias", 0.0))
        if not (math.isfinite(height_scale) and height_scale >= 0 and math.isfinite(height_bias)):
            raise ValueError(f"height_scale {height_scale} or height_bias {height_bias} is "
                             "not finite (or the scale is negative)")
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
        raise InvrenderError(f"{mpath}: the maps of model {material.model!r} are {list(want)} "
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
    if tangent_frame_of(manifest) == "face":
        mesh = mesh.with_face_tangents()
    _check_magic(root / glb_file, b"glTF", "glTF binary (.glb)")
    _check_magic(root / png_file, b"\x89PNG\r\n\x1a\n", "PNG")
    return Package(mesh=mesh, maps=maps, material=material, height_scale=height_scale,
                   manifest=manifest, path=root, height_bias=height_bias,
                   compressed=read_compressed(root, manifest, mpath,
                                              {k: tuple(v.shape[:2]) for k, v in maps.items()})
                   if compressed else {})


def as_package(package: str | os.PathLike | Package) -> Package:
    """``package`` itself, or the package loaded from that directory."""
    return package if isinstance(package, Package) else load_package(package)



__all__ = ["FILES", "FIXED_FILES", "FORMAT", "FORMAT_VERSION", "GEOMETRY_MAPS",
           "MAP_CHANNELS", "OPTIONAL_MAPS", "ExportOptions", "Package", "as_package",
           "expected_channels", "export_package", "glb_bytes", "load_package", "map_file",
           "package_files"]
