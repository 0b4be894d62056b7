"""The dataset format: NeRF/Blender ``transforms.json`` plus lights, mesh and material.

```
{
  "camera_angle_x": 0.69,                  # or "fl_x", "fl_y", "cx", "cy", "w", "h"
  "w": 256, "h": 256,
  "mesh": "mesh.obj",                      # relative to the dataset folder
  "material": {"model": "cook_torrance", "k_s": 0.5},  # a registered model and its
                                           # constants (default: lambert_ggx, k_s = 0)
  "height_scale": 0.02,
  "surface": "normal_map",                 # how the images saw the relief: "normal_map"
                                           # (the default: the mesh + its normal map) or
                                           # "displaced" (the height as real geometry)
  "displacement": {"levels": 7, "faces": 32768, "height_scale": 0.1, "bias": 0.0},
                                           # "displaced" only: the rendered subdivision
  "lights": [{"type": "point", "position": [x, y, z], "intensity": [r, g, b]}],
  "split": {"train": [0, 1, ...], "test": [...]},
  "maps": {"albedo": "gt/albedo.exr", ...},          # optional true maps
  "frames": [{"file_path": "images/000.exr",
              "transform_matrix": [[...4x4 camera-to-world, OpenGL axes...]],
              "lights": [...],                       # optional per-frame lights
              "mask_path": "masks/000.exr"}]         # optional silhouette
}
```
Intrinsic keys may also appear per frame (they override the top-level ones). A mask is
the fraction of each pixel the object covers, in ``[0, 1]`` (single-channel EXR, or a
PNG's first channel / 255); the fit's silhouette term (``fit.silhouette_weight``) uses
it when it refines the geometry or the cameras.

``mesh`` is the base (undisplaced) surface whatever ``surface`` says: the fit and the
viewer model the relief with the height and normal maps on it. With ``"displaced"``
the images (and masks) are of the displaced surface, ``p + N · (s · h(uv) − bias)`` on
the base mesh subdivided ``levels`` times (:func:`invrender.mapping.displace.displaced_mesh`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from invrender.errors import InvrenderError
from invrender.io import read_exr, read_json, read_png, srgb_to_linear, write_json
from invrender.scene.camera import Camera
from invrender.scene.lights import Light, PointLight, light_from_json
from invrender.scene.maps import MAP_NAMES, MaterialMaps, decode_normal
from invrender.scene.mesh import Mesh, load_mesh
from invrender.shading.models import Material

FORMAT = "invrender-dataset/1"
#: How a dataset's images saw the relief (``transforms.json`` ``"surface"``).
SURFACES = ("normal_map", "displaced")


@dataclass
class Frame:
    """One image of the dataset: a camera and the lights that were on."""

    image_path: Path
    camera: Camera
    lights: list[PointLight]
    mask_path: Path | None = None


@dataclass
class Dataset:
    """A dataset read from ``transforms.json`` (see the module docstring)."""

    root: Path
    frames: list[Frame]
    mesh_path: Path
    material: Material
    height_scale: float
    split: dict[str, list[int]]
    maps: dict[str, Path] = field(default_factory=dict)
    surface: str = "normal_map"
    displacement: dict | None = None

    def load_mesh(self) -> Mesh:
        return load_mesh(self.mesh_path)

    def load_image(self, index: int) -> np.ndarray:
        """Frame ``index``'s image ``[H, W, 3]`` float32 linear radiance.

        Raises:
            InvrenderError: missing file, wrong size, or NaN/Inf/negative pixels.
        """
        frame = self.frames[index]
        path = frame.image_path
        img = read_png(path)[..., :3] if path.suffix.lower() == ".png" else read_exr(path)
        if path.suffix.lower() == ".png":
            img = srgb_to_linear(img).astype(np.float32)
        if img.shape[-1] == 1:
            img = np.repeat(img, 3, axis=-1)
        img = img[..., :3]
        cam = frame.camera
        if img.shape[:2] != (cam.height, cam.width):
            raise InvrenderError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but the "
                                 f"camera says {cam.width}x{cam.height}; fix 'w'/'h' or the image")
        bad = ~np.isfinite(img)
        if bad.any():
            raise InvrenderError(f"{path}: {int(bad.any(-1).sum())} pixels are NaN or Inf; "
                                 "re-render the frame or drop it from the split")
        if (img < 0).any():
            raise InvrenderError(f"{path}: {int((img < 0).any(-1).sum())} pixels are negative; "
                                 "images must be linear radiance >= 0")
        return img

    def load_mask(self, index: int) -> np.ndarray | None:
        """Frame ``index``'s silhouette ``[H, W]`` float32 in ``[0, 1]``, or None.

        Raises:
            InvrenderError: unreadable file, wrong size, or values outside ``[0, 1]``.
        """
        frame = self.frames[index]
        path = frame.mask_path
        if path is None:
            return None
        m = read_png(path) if path.suffix.lower() == ".png" else read_exr(path)
        m = np.asarray(m, np.float32)
        m = m[..., 0] if m.ndim == 3 else m
        cam = frame.camera
        if m.shape != (cam.height, cam.width):
            raise InvrenderError(f"{path}: mask is {m.shape[1]}x{m.shape[0]} but the camera "
                                 f"says {cam.width}x{cam.height}")
        if not np.isfinite(m).all() or m.min() < -1e-6 or m.max() > 1 + 1e-6:
            raise InvrenderError(f"{path}: mask values must be coverage fractions in [0, 1]")
        return np.clip(m, 0.0, 1.0)

    def load_maps(self, names: list[str] | tuple[str, ...]) -> dict | None:
        """The true maps ``names`` as ``{name: [H, W, C] tensor}`` (a ``normal`` map is
        decoded from ``0.5·n + 0.5`` to unit vectors), or None unless all are listed.

        Raises:
            InvrenderError: a listed map file is missing or unreadable.
        """
        if not all(k in self.maps for k in names):
            return None
        import torch

        out = {}
        for k in names:
            t = torch.from_numpy(read_exr(self.maps[k]))
            out[k] = decode_normal(t[..., :3]) if k == "normal" else t
        return out

    def load_true_maps(self) -> MaterialMaps | None:
        """The optional true maps (for scoring), or None when the dataset has none."""
        if not all(k in self.maps for k in MAP_NAMES):
            return None
        import torch

        m = {k: torch.from_numpy(read_exr(self.maps[k])) for k in MAP_NAMES}
        return MaterialMaps(albedo=m["albedo"][..., :3], roughness=m["roughness"][..., :1],
                            height=m["height"][..., :1],
                            normal=decode_normal(m["normal"][..., :3]))


def _intrinsics(d: dict, base: dict, where: str) -> dict:
    merged = {**base, **{k: d[k] for k in ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y",
                                           "cx", "cy", "w", "h") if k in d}}
    if "w" not in merged or "h" not in merged:
        raise InvrenderError(f"{where}: image size missing; add 'w' and 'h' to transforms.json")
    w, h = int(merged["w"]), int(merged["h"])
    if "fl_x" in merged:
        fx = float(merged["fl_x"])
        fy = float(merged.get("fl_y", fx))
    elif "camera_angle_x" in merged:
        fx = 0.5 * w / math.tan(0.5 * float(merged["camera_angle_x"]))
        fy = (0.5 * h / math.tan(0.5 * float(merged["camera_angle_y"]))
              if "camera_angle_y" in merged else fx)
    else:
        raise InvrenderError(f"{where}: no focal length; add 'camera_angle_x' or 'fl_x'")
    return {"w": w, "h": h, "fx": fx, "fy": fy, "cx": float(merged.get("cx", w / 2)),
            "cy": float(merged.get("cy", h / 2))}


def _light(d: dict, where: str) -> Light:
    kind = d.get("type", "point")
    if kind != "point":
        try:
            return light_from_json(d)
        except ValueError as e:
            raise InvrenderError(f"{where}: {e}") from None
    try:
        pos = [float(x) for x in d["position"]]
        inten = d["intensity"]
        inten = [float(inten)] * 3 if isinstance(inten, int | float) else [float(x) for x in inten]
    except (KeyError, TypeError, ValueError):
        raise InvrenderError(f"{where}: a point light needs 'position' [x,y,z] and "
                             "'intensity' [r,g,b]") from None
    if len(pos) != 3 or len(inten) != 3:
        raise InvrenderError(f"{where}: 'position' and 'intensity' need 3 numbers each")
    return PointLight(pos, inten, float(d.get("kc", 0.0)), float(d.get("kl", 0.0)),
                      float(d.get("kq", 1.0)))


def read_dataset(root: str | Path) -> Dataset:
    """Read and validate ``root/transforms.json`` (images are read lazily).

    Raises:
        InvrenderError: missing folder/file/key, malformed values, missing images.
    """
    root = Path(root)
    tf = root / "transforms.json"
    if not tf.is_file():
        raise InvrenderError(f"no transforms.json in {root}; point --dataset at a dataset folder")
    d = read_json(tf)
    where = str(tf)
    for key in ("frames", "mesh"):
        if key not in d:
            raise InvrenderError(f"{where}: missing key '{key}'")
    base = {k: d[k] for k in ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy",
                              "w", "h") if k in d}
    top_lights = [_light(x, f"{where} lights[{i}]") for i, x in enumerate(d.get("lights", []))]
    frames = []
    for i, fr in enumerate(d["frames"]):
        fw = f"{where} frames[{i}]"
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise InvrenderError(f"{fw}: needs 'file_path' and 'transform_matrix'")
        m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InvrenderError(f"{fw}: 'transform_matrix' must be a finite 4x4 matrix")
        intr = _intrinsics(fr, base, fw)
        cam = Camera(m, intr["w"], intr["h"], intr["fx"], intr["fy"], intr["cx"], intr["cy"])
        lights = ([_light(x, f"{fw} lights[{k}]") for k, x in enumerate(fr["lights"])]
                  if "lights" in fr else top_lights)
        if not lights:
            raise InvrenderError(f"{fw}: no lights; add a top-level or per-frame 'lights' list")
        path = root / fr["file_path"]
        if path.suffix == "":
            path = path.with_suffix(".exr")
        if not path.is_file():
            raise InvrenderError(f"{fw}: image not found: {path}")
        mask = None
        if fr.get("mask_path"):
            mask = root / fr["mask_path"]
            if not mask.is_file():
                raise InvrenderError(f"{fw}: mask not found: {mask}")
        frames.append(Frame(path, cam, lights, mask))
    n = len(frames)
    if n == 0:
        raise InvrenderError(f"{where}: 'frames' is empty")
    split = d.get("split", {"train": list(range(n)), "test": []})
    for k in ("train", "test"):
        idx = split.get(k, [])
        if any((not isinstance(i, int)) or i < 0 or i >= n for i in idx):
            raise InvrenderError(f"{where}: split '{k}' must list frame indices in [0, {n})")
    if not split.get("train"):
        raise InvrenderError(f"{where}: split 'train' is empty")
    mesh_path = root / d["mesh"]
    if not mesh_path.is_file():
        raise InvrenderError(f"{where}: mesh not found: {mesh_path}")
    material = Material.from_json(d.get("material", {}), f"{where} material")
    maps = {k: root / p for k, p in d.get("maps", {}).items()}
    surface = d.get("surface", SURFACES[0])
    if surface not in SURFACES:
        raise InvrenderError(f"{where}: 'surface' must be one of {list(SURFACES)}, "
                             f"got {surface!r}")
    displacement = d.get("displacement")
    if displacement is not None and not isinstance(displacement, dict):
        raise InvrenderError(f"{where}: 'displacement' must be a mapping, got {displacement!r}")
    return Dataset(root, frames, mesh_path, material, float(d.get("height_scale", 0.0)),
                   {"train": list(split.get("train", [])), "test": list(split.get("test", []))},
                   maps, surface, displacement)


def write_transforms(root: str | Path, frames: list[dict], mesh: str, material: Material,
                     height_scale: float, split: dict, maps: dict | None = None,
                     extra: dict | None = None) -> Path:
    """Write ``root/transforms.json`` atomically; ``frames`` are already in JSON form.

    Args:
        extra: more top-level keys (intrinsics such as ``camera_angle_x``, ``w``, ``h``;
            top-level ``lights`` in JSON form).
    """
    d: dict = {"format": FORMAT}
    if extra:
        d.update(extra)
    d.update({"mesh": mesh, "material": material.to_json(), "height_scale": height_scale,
              "split": split})
    if maps:
        d["maps"] = maps
    d["frames"] = frames
    path = Path(root) / "transforms.json"
    write_json(path, d)
    return path
