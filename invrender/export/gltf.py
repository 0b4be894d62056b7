"""The glTF 2.0 binary (``.glb``) of a package: the mesh and a metallic-roughness PBR
material approximating the model.

The glb is the interchange copy for other tools; the package's EXRs are the
authoritative data (glTF's PBR model has no ``k_s`` blend, no Phong lobe and no light
map). Conventions: glTF's uv has ``v`` down like ours, images go in row 0 first (glTF's
top row is ``v = 0``), tangent-space normal maps are stored ``0.5·n + 0.5`` with the
handedness in ``TANGENT.w``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from invrender.io import linear_to_srgb
from invrender.scene.maps import MaterialMaps, encode_normal
from invrender.scene.mesh import Mesh
from invrender.shading.models import DEFAULT_MODEL, get_model
from invrender.shading.settings import AlphaSettings

__all__ = ["glb_bytes", "gltf_roughness", "gltf_alpha"]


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


def gltf_roughness(maps: Mapping[str, np.ndarray]) -> np.ndarray:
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


def gltf_alpha(alpha: AlphaSettings) -> dict[str, Any]:
    """glTF's ``alphaMode`` (and ``alphaCutoff``) of an :class:`AlphaSettings`."""
    if alpha.mode == "blend":
        return {"alphaMode": "BLEND"}
    if alpha.mode == "test":
        return {"alphaMode": "MASK", "alphaCutoff": float(alpha.cutoff)}
    return {"alphaMode": "OPAQUE"}


def _textures(maps: Mapping[str, np.ndarray], model: str, alpha: AlphaSettings
              ) -> dict[str, Any]:
    """The PBR material's images and alpha keys (PIL images, row 0 first)."""
    from PIL import Image

    spec = get_model(model)
    diffuse = maps.get(spec.diffuse_param) if spec.diffuse_param else None
    if diffuse is None or diffuse.shape[-1] != 3:
        h, w = maps["normal"].shape[:2]
        diffuse = np.full((h, w, 3), 0.5, np.float32)
    base = _u8(linear_to_srgb(diffuse))
    out: dict[str, Any] = {}
    if maps.get("alpha") is not None:
        a = _u8(_resized(maps["alpha"], base.shape[:2])[..., 0])
        out["baseColorTexture"] = Image.fromarray(np.concatenate([base, a[..., None]], -1),
                                                  mode="RGBA")
        out.update(gltf_alpha(alpha))
    else:
        out["baseColorTexture"] = Image.fromarray(base, mode="RGB")
    r = _u8(gltf_roughness(maps)[..., 0])
    metal = maps.get("metallic")
    b = _u8(_resized(metal, r.shape)[..., 0]) if metal is not None else np.zeros_like(r)
    mr = np.stack([np.zeros_like(r), r, b], axis=-1)  # R unused, G roughness, B metallic
    out["metallicRoughnessTexture"] = Image.fromarray(mr, mode="RGB")
    normal_enc = encode_normal(torch.as_tensor(maps["normal"])).numpy()
    out["normalTexture"] = Image.fromarray(_u8(normal_enc), mode="RGB")
    return out


def _standard_tangent(tree: dict) -> None:
    """trimesh writes custom attributes with a leading ``_``: rename ``_TANGENT``."""
    for m in tree.get("meshes", []):
        for prim in m.get("primitives", []):
            attrs = prim.get("attributes", {})
            if "_TANGENT" in attrs:
                attrs["TANGENT"] = attrs.pop("_TANGENT")


def glb_bytes(mesh: Mesh, maps: MaterialMaps | Mapping[str, np.ndarray],
              model: str = DEFAULT_MODEL, alpha: AlphaSettings | None = None) -> bytes:
    """The glTF 2.0 binary of ``mesh`` with a PBR material made from ``maps``.

    baseColor is the model's diffuse parameter (sRGB; grey 0.5 for a model without
    one) with the ``alpha`` map ``[H, W, 1]``, where given, in A (``alphaMode`` from
    ``alpha``: BLEND, or MASK with ``alphaCutoff``; default BLEND); metallicRoughness
    has G = :func:`gltf_roughness` and B = the ``metallic`` map (0 without one).

    trimesh keeps uv ``v`` up in memory and its glTF exporter writes ``1 - v``, so the
    mesh's ``v``-down uv is handed to it as ``1 - v`` (the file then holds our uv as
    is, glTF being ``v`` down too). The vertex tangents (with handedness in ``w``) are
    written as the standard ``TANGENT`` attribute.

    Args:
        maps: ``[H, W, C]`` arrays by name (the model's parameters, ``normal``, and
            optionally ``alpha``), or a :class:`MaterialMaps`.
    """
    import trimesh
    from trimesh.exchange.gltf import export_glb
    from trimesh.visual.material import PBRMaterial
    from trimesh.visual.texture import TextureVisuals

    if isinstance(maps, MaterialMaps):
        maps = {k: v.detach().cpu().float().numpy() for k, v in maps.as_dict().items()}
    alpha = AlphaSettings("blend") if alpha is None else alpha
    material = PBRMaterial(name="invrender", baseColorFactor=[255, 255, 255, 255],
                           metallicFactor=1.0,  # times B
                           roughnessFactor=1.0, doubleSided=False,
                           **_textures(maps, model, alpha))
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
    return export_glb(trimesh.Scene(tm), include_normals=True,
                      tree_postprocessor=_standard_tangent)
