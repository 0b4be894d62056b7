"""What a package's ``manifest.json`` says: the format, the file names, the conventions
(:mod:`invrender.export.package` writes and reads packages)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from invrender import __version__
from invrender.errors import InvrenderError
from invrender.export.dds import CompressedMap, manifest_entries
from invrender.scene.mesh import Mesh
from invrender.shading.models import DEFAULT_MODEL, Material, get_model
from invrender.shading.settings import TANGENT_FRAMES, AlphaSettings

FORMAT = "invrender-package"
FORMAT_VERSION = 2  # 2: maps named by the model's parameters, optional alpha and light map

#: The files every package has whatever its model.
FIXED_FILES: tuple[str, ...] = ("material.glb", "height.png", "mesh.obj", "manifest.json")

#: Maps that are not model parameters, with their channels (``[H, W, C]``).
GEOMETRY_MAPS: dict[str, int] = {"height": 1, "normal": 3}
OPTIONAL_MAPS: dict[str, int] = {"alpha": 1, "lightmap": 3}

ALPHA_CONVENTION = ("straight (unassociated) alpha in [0, 1], read bilinearly at the uv; "
                    "'test': fragments with alpha < cutoff are discarded, the rest are "
                    "opaque; 'blend': alpha * L + (1 - alpha) * background, the nearest "
                    "surface only (layers behind it are not composited: no sorting)")
LIGHTMAP_CONVENTION = ("linear RGB incident diffuse light in radiance units (irradiance / "
                       "pi), read bilinearly at the uv: L = direct lights + rho_d(uv) * "
                       "lightmap(uv), rho_d the model's diffuse parameter map")
NORMAL_CONVENTION = (
    "glTF tangent space: +X along dp/du (vertex TANGENT.xyz), +Y toward decreasing v "
    "(bitangent = TANGENT.w * cross(N, T)), +Z out of the surface")

_REEXPORT = "re-export it with `invrender export`"


def map_file(name: str) -> str:
    """The file name of map ``name`` inside a package (``<name>.exr``)."""
    return f"{name}.exr"


def expected_channels(model: str) -> dict[str, int]:
    """Channels of every map a package of ``model`` holds: the model's parameters (in
    ``ParamSpec`` order), then ``height`` and ``normal``, then the optional maps."""
    spec = get_model(model)
    return {**{p.name: p.channels for p in spec.params}, **GEOMETRY_MAPS, **OPTIONAL_MAPS}


#: Channels of the maps of a :data:`~invrender.shading.models.DEFAULT_MODEL` package.
MAP_CHANNELS: dict[str, int] = {k: c for k, c in expected_channels(DEFAULT_MODEL).items()
                                if k not in OPTIONAL_MAPS}

#: File names of a :data:`~invrender.shading.models.DEFAULT_MODEL` package (the manifest
#: lists each package's own files under ``"files"``; other models have other parameter
#: maps, see :func:`map_file`).
FILES: dict[str, str] = {"glb": "material.glb", "height_png": "height.png", "obj": "mesh.obj",
                         "manifest": "manifest.json",
                         **{k: map_file(k) for k in MAP_CHANNELS}}


@dataclass(frozen=True)
class ExportOptions:
    """What a package holds besides its maps, mesh and material.

    Attributes:
        compress: also write BC1 copies of the colour parameters and a BC5 copy of the
            normal map, with full mip chains (:mod:`invrender.export.dds`).
        tangent_frame: the frame the normal map was made for
            (:attr:`~invrender.shading.settings.RenderSettings.tangent_frame`), recorded
            as ``normal_map.tangent_frame``. With ``"face"`` (Mitsuba 3's, e.g. a map
            fitted with it) ``material.glb`` is written unwelded, each face's three
            vertices carrying that face's ``TANGENT``, and the loaded package's mesh is
            :meth:`~invrender.scene.mesh.Mesh.with_face_tangents`, so every viewer shows
            the map in the frame it was made for.
    """

    compress: bool = False
    tangent_frame: str = "vertex"

    def __post_init__(self) -> None:
        if not isinstance(self.compress, bool):
            raise InvrenderError(f"ExportOptions.compress must be true or false, got "
                                 f"{self.compress!r}")
        if self.tangent_frame not in TANGENT_FRAMES:
            raise InvrenderError(f"ExportOptions.tangent_frame must be one of "
                                 f"{TANGENT_FRAMES}, got {self.tangent_frame!r}")


def build_manifest(arrays: Mapping[str, np.ndarray], material: Material, height_scale: float,
                   height_bias: float, mesh: Mesh, alpha: AlphaSettings | None,
                   compressed: Mapping[str, CompressedMap], tangent_frame: str) -> dict:
    """The ``manifest.json`` of a package of these maps (see :mod:`invrender.export.package`)."""
    spec = material.spec
    res = {k: [int(a.shape[0]), int(a.shape[1])] for k, a in arrays.items()}
    params = [p.name for p in spec.params]
    roles = {**{k: "parameter" for k in params}, "height": "height", "normal": "normal",
             "alpha": "alpha", "lightmap": "lightmap"}
    su, sv = mesh.uv_scale()
    main = spec.diffuse_param if spec.diffuse_param in res else params[0]
    manifest: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "writer": f"invrender {__version__}",
        "model": material.model, "constants": dict(material.constants),
        "material": material.to_json(), "parameters": params,
        "diffuse_param": spec.diffuse_param, "height_scale": float(height_scale),
        "height_bias": float(height_bias),
        "uv_scale": [su, sv], "resolution": res[main], "map_resolution": res,
        "maps": {k: {"file": map_file(k), "channels": int(a.shape[-1]), "role": roles[k]}
                 for k, a in arrays.items()},
        "mesh": {"vertices": int(mesh.positions.shape[0]), "faces": mesh.num_faces},
        "files": {"glb": FILES["glb"], "mesh": FILES["obj"], "height_png": FILES["height_png"],
                  "maps": {k: map_file(k) for k in arrays}},
        "conventions": {
            "uv": "origin at the top-left of row 0, u right, v down (glTF); mesh.obj stores "
                  "vt with v up",
            "albedo": "linear in the EXRs; sRGB 8-bit in the glb baseColorTexture",
            "roughness": "perceptual; GGX alpha = roughness^2; glb metallicRoughness G",
            "height": "h in [0, 1]; the relief is height_scale * h - height_bias world units "
                      "above the mesh along its normal; height.png is 16-bit linear",
        },
        "normal_map": {"convention": NORMAL_CONVENTION,
                       "exr_encoding": "unit",  # normal.exr holds n itself
                       "glb_encoding": "0.5*n+0.5", "tangent_frame": tangent_frame},
    }
    if alpha is not None:
        manifest["alpha"] = {"mode": alpha.mode, "cutoff": float(alpha.cutoff),
                             "convention": ALPHA_CONVENTION}
    if "lightmap" in arrays:
        manifest["lightmap"] = {"multiplies": spec.diffuse_param,
                                "convention": LIGHTMAP_CONVENTION}
    if compressed:
        manifest["compressed"] = manifest_entries(compressed)
        manifest["files"]["compressed"] = {k: v["file"] for k, v in
                                           manifest["compressed"]["maps"].items()}
    return manifest


def tangent_frame_of(manifest: dict) -> str:
    """The package's ``normal_map.tangent_frame`` (``"vertex"`` in packages that predate
    it)."""
    normal_map = manifest.get("normal_map")
    frame = normal_map.get("tangent_frame", "vertex") if isinstance(normal_map, dict) else "vertex"
    if frame not in TANGENT_FRAMES:
        raise InvrenderError(f"manifest normal_map.tangent_frame must be one of "
                             f"{TANGENT_FRAMES}, got {frame!r}; {_REEXPORT}")
    return frame


def package_files(manifest: dict) -> set[str]:
    """The file names a package's manifest claims (fixed files and its maps)."""
    files = set(FIXED_FILES)
    for group in ("maps", "compressed"):
        try:
            files |= {str(f) for f in manifest["files"][group].values()}
        except (KeyError, TypeError, AttributeError):
            pass
    return files
