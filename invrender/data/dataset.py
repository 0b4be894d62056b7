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
  "pixel_filter": "box",                   # the film's filter: "box" (the default),
                                           # "tent" or "gaussian" ({"type": "gaussian",
                                           # "stddev": 0.5} is Mitsuba's default film)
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

``pixel_filter`` (top level or per frame, like the intrinsics) names the reconstruction
filter of the renderer's film (:mod:`invrender.scene.pixel_filter`), kept as each frame's
``Camera.pixel_filter``: the fit places its samples for it. Mitsuba's own default film
filter is ``gaussian``; where a dataset does not say, every camera gets ``box`` and the
fit reads the filter from the silhouettes (:mod:`invrender.fit.film`).

An optional ``render_info.json`` beside ``transforms.json`` (``invrender render`` writes
one) may give ``"noise_rms"``: the images' Monte Carlo noise, the RMS over covered pixels
of one render against another of other seeds, over √2. The fit's loss reads it
(:func:`invrender.fit.losses.loss_scale`); without it, the loss's scale follows the
images' exposure alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from invrender.data import checks
from invrender.errors import InvrenderError
from invrender.io import read_exr, read_json, read_png, srgb_to_linear, write_json
from invrender.scene.camera import Camera
from invrender.scene.lights import Light, light_from_json
from invrender.scene.maps import MAP_NAMES, MaterialMaps, decode_normal
from invrender.scene.mesh import Mesh, load_mesh
from invrender.scene.pixel_filter import pixel_filter_from_json
from invrender.shading.models import Material

FORMAT = "invrender-dataset/1"
#: The deepest relief a dataset may declare, in diameters of its mesh.
MAX_RELIEF_DIAMETERS = 100.0
#: How a dataset's images saw the relief (``transforms.json`` ``"surface"``).
SURFACES = ("normal_map", "displaced")


@dataclass
class Frame:
    """One image of the dataset: a camera and the lights that were on."""

    image_path: Path
    camera: Camera
    lights: list[Light]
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
    flat: bool = False  # it declares height_scale 0: a surface without relief
    film_declared: bool = False  # it gives "pixel_filter" (top level or on a frame)

    def load_mesh(self) -> Mesh:
        return load_mesh(self.mesh_path)

    @cached_property
    def noise_rms(self) -> float | None:
        """The images' noise RMS from ``render_info.json`` (module docstring), read once;
        None where the file, or a finite positive ``"noise_rms"`` in it, is missing."""
        path = self.root / "render_info.json"
        try:
            value = float(read_json(path).get("noise_rms"))
        except (InvrenderError, AttributeError, TypeError, ValueError):
            return None
        return value if math.isfinite(value) and value > 0 else None

    def check_height_scale(self, mesh: Mesh) -> None:
        """A one-line error where ``height_scale`` exceeds :data:`MAX_RELIEF_DIAMETERS`
        diameters of ``mesh`` (a unit or scale mix-up; its slopes overflow float32)."""
        p = mesh.positions.double()
        diameter = float((p.amax(0) - p.amin(0)).norm()) if len(p) else 0.0
        if self.height_scale > MAX_RELIEF_DIAMETERS * diameter:
            raise InvrenderError(f"{self.root}: 'height_scale' {self.height_scale:g} is more "
                                 f"than {MAX_RELIEF_DIAMETERS:g} times the mesh's size "
                                 f"({diameter:.4g}); give it in the mesh's world units")

    def load_image(self, index: int) -> np.ndarray:
        """Frame ``index``'s image ``[H, W, 3]`` float32 linear radiance.

        Raises:
            InvrenderError: missing file, wrong size, or NaN/Inf/negative pixels.
        """
        frame = self.frames[index]
        path = frame.image_path
        img = read_png(path) if path.suffix.lower() == ".png" else read_exr(path)
        img = img[..., None] if img.ndim == 2 else img
        if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4):
            raise InvrenderError(f"{path}: an image must be H x W with 1 (grey), 3 (RGB) or 4 "
                                 f"(RGBA) channels, got shape {list(img.shape)}")
        if img.shape[-1] == 2:
            raise InvrenderError(f"{path}: 2 channels (grey + alpha?) are ambiguous; write "
                                 "1 (grey), 3 (RGB) or 4 (RGBA) channels")
        if path.suffix.lower() == ".png":
            img = srgb_to_linear(img[..., :3]).astype(np.float32)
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
            try:
                t = torch.from_numpy(read_exr(self.maps[k]))
            except InvrenderError as e:
                raise InvrenderError(f"true map '{k}' (transforms.json 'maps'): {e}") from None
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


_INTRINSICS = ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy", "w", "h",
               "pixel_filter")


def _intrinsics(d: dict, base: dict, where: str) -> dict:
    merged = {**base, **{k: d[k] for k in _INTRINSICS if k in d}}
    if "w" not in merged or "h" not in merged:
        raise InvrenderError(f"{where}: image size missing; add 'w' and 'h' to transforms.json")
    w = checks.integer(merged["w"], f"{where}: 'w'", 1, 1 << 16)
    h = checks.integer(merged["h"], f"{where}: 'h'", 1, 1 << 16)
    angle = math.pi * (1 - 1e-6)
    if "fl_x" in merged:
        fx = checks.number(merged["fl_x"], f"{where}: 'fl_x'", 0.0, lo_open=True)
        fy = checks.number(merged.get("fl_y", fx), f"{where}: 'fl_y'", 0.0, lo_open=True)
    elif "camera_angle_x" in merged:
        ax = checks.number(merged["camera_angle_x"], f"{where}: 'camera_angle_x' (radians)",
                           0.0, angle, lo_open=True)
        fx = 0.5 * w / math.tan(0.5 * ax)
        fy = fx
        if "camera_angle_y" in merged:
            ay = checks.number(merged["camera_angle_y"], f"{where}: 'camera_angle_y' (radians)",
                               0.0, angle, lo_open=True)
            fy = 0.5 * h / math.tan(0.5 * ay)
    else:
        raise InvrenderError(f"{where}: no focal length; add 'camera_angle_x' or 'fl_x'")
    cx = checks.number(merged.get("cx", w / 2), f"{where}: 'cx'")
    cy = checks.number(merged.get("cy", h / 2), f"{where}: 'cy'")
    film = pixel_filter_from_json(merged.get("pixel_filter", "box"), f"{where}: 'pixel_filter'")
    return {"w": w, "h": h, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "film": film}


def _light(d: Any, where: str) -> Light:
    try:
        return light_from_json(d)
    except ValueError as e:
        raise InvrenderError(f"{where}: {e}") from None


def _lights(value: Any, where: str) -> list[Light]:
    return [_light(x, f"{where}[{i}]") for i, x in enumerate(checks.sequence(value, where))]


def _camera_to_world(value: Any, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        m = None
    if m is None or m.shape != (4, 4) or not np.isfinite(m).all():
        raise InvrenderError(f"{where}: 'transform_matrix' must be a finite 4x4 matrix")
    if np.abs(m).max() > 1e12:
        raise InvrenderError(f"{where}: 'transform_matrix' has entries beyond ±1e12 (a unit "
                             "mix-up?); give the camera-to-world pose in world units")
    rot = m[:3, :3]
    norms = np.linalg.norm(rot, axis=0)
    if not (norms.min() > 1e-9 and abs(np.linalg.det(rot)) > 1e-6 * float(np.prod(norms))):
        raise InvrenderError(f"{where}: 'transform_matrix' has a singular rotation part; "
                             "give the camera-to-world pose (OpenGL axes)")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InvrenderError(f"{where}: 'transform_matrix' must end with the row [0, 0, 0, 1]")
    return m


def _frame(fr: Any, index: int, base: dict, top_lights: list[Light], root: Path,
           where: str, allow_outside: bool) -> Frame:
    fw = f"{where} frames[{index}]"
    fr = checks.mapping(fr, fw)
    if "file_path" not in fr or "transform_matrix" not in fr:
        raise InvrenderError(f"{fw}: needs 'file_path' and 'transform_matrix'")
    m = _camera_to_world(fr["transform_matrix"], fw)
    intr = _intrinsics(fr, base, fw)
    cam = Camera(m, intr["w"], intr["h"], intr["fx"], intr["fy"], intr["cx"], intr["cy"],
                 intr["film"])
    lights = _lights(fr["lights"], f"{fw} lights") if "lights" in fr else top_lights
    if not lights:
        raise InvrenderError(f"{fw}: no lights; add a top-level or per-frame 'lights' list")
    path = checks.path_inside(root, fr["file_path"], f"{fw}: 'file_path'", allow_outside)
    if path.suffix == "":
        path = path.with_suffix(".exr")
    if not path.is_file():
        raise InvrenderError(f"{fw}: image not found: {path}")
    mask = None
    if fr.get("mask_path") is not None:
        mask = checks.path_inside(root, fr["mask_path"], f"{fw}: 'mask_path'", allow_outside)
        if not mask.is_file():
            raise InvrenderError(f"{fw}: mask not found: {mask}")
    return Frame(path, cam, lights, mask)


def _split(value: Any, n: int, where: str) -> dict[str, list[int]]:
    split = checks.mapping(value, f"{where}: 'split'")
    unknown = sorted(set(split) - {"train", "test"})
    if unknown:
        raise InvrenderError(f"{where}: 'split' has only 'train' and 'test', got {unknown}")
    out = {}
    for k in ("train", "test"):
        idx = checks.sequence(split.get(k, []), f"{where}: split '{k}'")
        if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 or i >= n for i in idx):
            raise InvrenderError(f"{where}: split '{k}' must list frame indices in [0, {n})")
        out[k] = list(idx)
    if not out["train"]:
        raise InvrenderError(f"{where}: split 'train' is empty")
    return out


def read_dataset(root: str | Path, *, allow_outside: bool = False) -> Dataset:
    """Read and validate ``root/transforms.json`` (images are read lazily).

    Every field is checked (types, finiteness, ranges: see :mod:`invrender.data.checks`);
    file paths must stay inside ``root`` unless ``allow_outside`` (the config's
    ``allow_outside_paths``). Accepted as documented: unknown top-level keys (ignored),
    a frame listed in both splits or twice in one.

    Raises:
        InvrenderError: missing folder/file/key, malformed values, missing images
            (one line naming the field).
    """
    root = Path(root)
    tf = root / "transforms.json"
    if not tf.is_file():
        raise InvrenderError(f"no transforms.json in {root}; point --dataset at a dataset folder")
    where = str(tf)
    d = checks.mapping(read_json(tf), where)
    for key in ("frames", "mesh"):
        if key not in d:
            raise InvrenderError(f"{where}: missing key '{key}'")
    base = {k: d[k] for k in _INTRINSICS if k in d}
    top_lights = _lights(d.get("lights", []), f"{where} lights")
    frames = [_frame(fr, i, base, top_lights, root, where, allow_outside)
              for i, fr in enumerate(checks.sequence(d["frames"], f"{where}: 'frames'"))]
    n = len(frames)
    if n == 0:
        raise InvrenderError(f"{where}: 'frames' is empty")
    split = _split(d.get("split", {"train": list(range(n)), "test": []}), n, where)
    mesh_path = checks.path_inside(root, d["mesh"], f"{where}: 'mesh'", allow_outside)
    if not mesh_path.is_file():
        raise InvrenderError(f"{where}: mesh not found: {mesh_path}")
    material = Material.from_json(d.get("material", {}), f"{where} material")
    maps = {}
    for k, rel in checks.mapping(d.get("maps", {}), f"{where}: 'maps'").items():
        maps[k] = checks.path_inside(root, rel, f"{where}: maps '{k}'", allow_outside)
        if not maps[k].is_file():
            raise InvrenderError(f"{where}: maps '{k}': file not found: {maps[k]}")
    surface = d.get("surface", SURFACES[0])
    if not isinstance(surface, str) or surface not in SURFACES:
        raise InvrenderError(f"{where}: 'surface' must be one of {list(SURFACES)}, "
                             f"got {checks.short(surface)}")
    displacement = d.get("displacement")
    if displacement is not None and not isinstance(displacement, dict):
        raise InvrenderError(f"{where}: 'displacement' must be a mapping, got "
                             f"{checks.short(displacement)}")
    height_scale = checks.number(d.get("height_scale", 0.0), f"{where}: 'height_scale'", 0.0)
    flat = "height_scale" in d and height_scale == 0.0
    film_declared = "pixel_filter" in d or any(
        isinstance(fr, dict) and "pixel_filter" in fr for fr in d["frames"])
    return Dataset(root, frames, mesh_path, material, height_scale, split, maps, surface,
                   displacement, flat, film_declared)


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
