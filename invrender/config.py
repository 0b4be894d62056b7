"""Typed experiment configs: dataclasses loaded from YAML with dotted overrides.

Every field carries its documentation and its allowed range in the field metadata
(``help``, ``min``, ``max``, ``choices``); :func:`load_config` checks keys, types
and ranges and raises :class:`InvrenderError` with a one-line message naming the
key and what is allowed. The resolved config is saved as plain YAML.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from invrender.config_history import MOVED_KEYS, MOVED_VALUES
from invrender.data.dataset import SURFACES
from invrender.errors import InvrenderError
from invrender.io import read_yaml, read_yaml_mapping
from invrender.mapping.techniques import DEFAULT_TECHNIQUES
from invrender.shading.models import DEFAULT_MODEL, Material
from invrender.shading.settings import RenderSettings, setting

_f = setting


@dataclass
class LightConfig:
    """One point light of the synthetic scene."""

    position: list[float] = _f([0.0, 2.0, 0.0], "world position [x, y, z]", length=3)
    intensity: list[float] = _f([5.0, 5.0, 5.0], "radiant intensity [r, g, b] in W/sr",
                                length=3, min=0.0)


@dataclass
class SceneConfig:
    """The synthetic scene that `invrender render` turns into a dataset."""

    mesh: str = _f("quad", "'quad' for the built-in 2x2 quad, or a path to an OBJ/PLY/GLB "
                   "mesh with UVs")
    quad_size: float = _f(2.0, "edge length of the built-in quad in world units", min=1e-6)
    map_resolution: int = _f(128, "resolution R of the square true maps (R x R)", min=4,
                             max=8192)
    height_scale: float = _f(0.02, "world units of height = 1 in the height map", min=0.0)
    surface: str = _f("normal_map", "how Mitsuba sees the relief: 'normal_map' = the mesh "
                      "with the height's normal map on its BSDF, 'displaced' = the height "
                      "applied to a finely subdivided mesh (real geometry: its shadows, "
                      "silhouettes and parallax; no normal map); the dataset's mesh is "
                      "the undisplaced one either way", choices=list(SURFACES))
    displacement_texels_per_edge: float = _f(1.0, "surface 'displaced': subdivide until no "
                                             "edge spans more than this many texels of "
                                             "the true maps", min=1e-3)
    displacement_max_faces: int = _f(1_000_000, "surface 'displaced': at most this many "
                                     "faces (fewer subdivisions where the density would "
                                     "exceed it)", min=1, max=4_000_000)
    roughness_range: list[float] = _f([0.15, 0.8], "[min, max] of the true roughness",
                                      length=2, min=0.0, max=1.0)
    seed: int = _f(0, "seed of the procedural maps", min=0)


@dataclass
class MaterialConfig:
    """The reflectance model shared by the renderer and the fit."""

    model: str = _f(DEFAULT_MODEL, "registered material model (see `invrender config`; "
                    "invrender.shading.models.MODELS)")
    constants: dict[str, float] = _f({}, "constants of the model (name: value), e.g. "
                                     "{k_s: 0.2} for lambert_ggx; unset ones take the "
                                     "model's defaults")

    def as_material(self) -> Material:
        """The :class:`Material` (model and every constant, defaults filled in)."""
        try:
            return Material(self.model, dict(self.constants))
        except InvrenderError as e:
            raise InvrenderError(f"config key 'material': {e}") from None


@dataclass
class RenderConfig:
    """Cameras, lights and Mitsuba settings of the rendered dataset."""

    views: int = _f(10, "number of cameras on the hemisphere", min=1, max=1000)
    test_views: int = _f(2, "cameras held out from the fit (the last ones)", min=0)
    width: int = _f(256, "image width in pixels", min=8, max=8192)
    height: int = _f(256, "image height in pixels", min=8, max=8192)
    fov_deg: float = _f(40.0, "horizontal field of view in degrees", min=1.0, max=170.0)
    radius: float = _f(3.4, "distance of the cameras from the origin", min=1e-3)
    elevations_deg: list[float] = _f([30.0, 50.0, 70.0, 85.0],
                                     "camera elevations (cycled) in degrees", min=5.0,
                                     max=90.0)
    azimuth_offset_deg: float = _f(10.0, "azimuth of the first camera in degrees")
    lights: list[LightConfig] = _f([], "point lights; each frame is one camera under one "
                                   "light (one light at a time)")
    spp: int = _f(64, "Mitsuba samples per pixel (stratified, box filter)", min=1,
                  max=65536)
    seed: int = _f(0, "Mitsuba sampler seed", min=0)


@dataclass
class StopConfig:
    """When the fit stops: at convergence, at the time budget or at the step limit,
    whichever comes first. The learning rate decays over the budget (steps or seconds,
    whichever runs out first)."""

    max_steps: int = _f(1000, "upper bound on the Adam steps, and so on the learning-rate "
                        "schedule's length: a longer budget does not stretch the cosine "
                        "past it, since a slow cosine holds the rate high past the "
                        "fit's plateau (invrender.fit.schedule)", min=0, max=10_000_000)
    time_budget_s: float = _f(120.0, "wall seconds of fitting, counted from the start of "
                              "the fit (set-up and compilation included); 0 = no limit",
                              min=0.0)
    tolerance: float = _f(2e-4, "converged when the smoothed loss improved by less than "
                          "this fraction over the last `patience` steps (0 = never); a "
                          "plateau while the learning rate is still well above its final "
                          "value first anneals the rate to it over 2 x patience steps",
                          min=0.0, max=1.0)
    patience: int = _f(60, "steps over which the improvement is measured", min=1)


@dataclass
class OptimConfig:
    """Adam on the map parameters."""

    lr: float = _f(0.03, "learning rate of the map parameters", min=0.0, max=10.0)
    lr_final_factor: float = _f(0.1, "learning rate at the end relative to lr (cosine "
                                "decay)", min=0.0, max=1.0)
    lr_reference_pixels: float = _f(4.0, "pixels of a step's batch at which the median "
                                    "observed texel takes the full lr; below, lr x sqrt("
                                    "pixels / this): Adam's square-root batch scaling "
                                    "(invrender.fit.schedule; 0 = always lr)", min=0.0)
    lobe_lr_factor: float = _f(0.5, "learning rate of the lobe parameters (roughness, "
                               "shininess, sigma, ...) relative to lr", min=0.0, max=10.0)
    lobe_delay: float = _f(0.2, "at most this fraction of the fit the lobe parameters are "
                           "held at their initial values (normals and albedo settle "
                           "first, so misplaced highlights do not push the lobe into a "
                           "saturated local minimum; the hold ends earlier at its "
                           "plateau, lobe_plateau)", min=0.0, max=1.0)
    lobe_delay_steps: int = _f(0, "at most this many steps of lobe_delay (0: no cap; a lobe "
                               "held wrong for long bends the normals; README)", min=0)
    lobe_plateau: float = _f(0.02, "the hold ends before lobe_delay once the fit with the "
                             "lobe held stops improving: the mean loss of the last window "
                             "(whole epochs of the pixel batches, at least 10 steps) is "
                             "less than this fraction below the window before (0: hold for "
                             "all of lobe_delay)", min=0.0, max=1.0)
    lobe_early_search: bool = _f(True, "also search the lobe after the first window of "
                                 "steps and keep that state: at the end of the hold the fit "
                                 "returns to it where that search fitted clearly better "
                                 "than the late one (a held lobe far off bends the normals "
                                 "to absorb its highlights; invrender.fit.lobe_hold)")
    lobe_early_hold: bool = _f(False, "hold the lobe at the early search's values for the "
                               "rest of the hold instead of at the initial ones (better where "
                               "the lobe is far from them; README 'How the fit works')")
    lobe_search: bool = _f(True, "at the end of the hold, search the lobe parameters per "
                           "texel over their range, with the diffuse colour solved for each "
                           "candidate, and move the well-observed texels where the best "
                           "candidate clearly beats the current fit to it (escapes the "
                           "local minima where the diffuse colour absorbed the lobe's "
                           "error)")
    lobe_researches: int = _f(3, "after the search, search the lobe again this many times "
                              "(at the released fit's plateaus, or splitting the rest of "
                              "the plan into equal parts), moving every "
                              "well-observed texel whose best candidate fits it better "
                              "(the first search reads unsettled normals; the texels it "
                              "sent into a broad lobe's basin cannot leave it by "
                              "gradient; 0 = never); each reads enough pixel batches "
                              "for the median observed texel to be seen 4 times "
                              "(invrender.fit.lobe_hold)", min=0)
    lobe_outliers: bool = _f(True, "before each re-search, move the well-observed texels "
                             "whose lobe lies far from their neighbourhood's median to that "
                             "median lobe and diffuse colour (a small patch stuck in a broad "
                             "lobe's basin with bent normals leaves it no other way; the "
                             "re-search moves them back where their pixels show a lobe "
                             "that fits clearly better; invrender.fit.lobe_outliers)")
    samples_per_step: int = _f(1_000_000, "shaded samples (pixel samples x frames x light "
                               "samples) per step: the train pixels are dealt at random "
                               "into equal batches of at most about this many and each "
                               "step shades one batch (a stochastic gradient: more steps "
                               "per second where the dataset is large); 0 = every pixel "
                               "every step", min=0)
    coarse_to_fine: float = _f(0.0, "fraction of the fit over which the finer levels of "
                               "the map pyramids are unlocked, coarsest first (smooth "
                               "maps first, detail later: fewer local minima; 0 = every "
                               "level from the start)", min=0.0, max=1.0)


@dataclass
class LossConfig:
    """The image loss."""

    kind: str = _f("log_l1", "'log_l1' (L1 of log(1+x/c), robust to highlights), 'l1' or "
                   "'l2'", choices=["log_l1", "l1", "l2"])
    relative_scale: float = _f(1.0, "c of log_l1 (where its log compression starts) where "
                               "the dataset states no noise, in units of the train images' "
                               "level (invrender.fit.losses.radiance_level)", min=1e-6)
    noise_multiple: float = _f(120.0, "c is this many times the images' noise RMS where "
                               "render_info.json gives it, within 0.1-4 levels; 0 = "
                               "relative_scale (invrender.fit.losses.loss_scale)", min=0.0)


@dataclass
class PriorConfig:
    """Priors that act where the images say little (weighted by each texel's
    observation confidence) while well-observed texels follow the data."""

    height_smoothness: float = _f(0.03, "weight of the height's odd-even penalty on every "
                                  "texel (the checkerboard central differences cannot see; "
                                  "zero on any quadratic)", min=0.0)
    confidence_pixels: float = _f(1.0, "pixel frames at which a texel's confidence is "
                                  "1 - 1/e (1 - exp(-pixel frames / this))", min=1e-6)
    weak_weight: float = _f(1.0, "weight of the priors on poorly observed texels: "
                            "smoothness of every map and flatness of the height, times "
                            "(1 - confidence)", min=0.0)
    ambiguity_weight: float = _f(3.0, "albedo smoothness weight x (1 - shading confidence)"
                                 ": a grazing light shades albedo and tilt alike", min=0.0)
    adaptive_resolution: bool = _f(True, "hold each texel's detail to the finest pyramid "
                                   "level the pixels that see it can resolve (no texel is "
                                   "fitted from less than about one pixel; for the lobe maps, "
                                   "pixels counted by how much they show the lobe)")


@dataclass
class InitConfig:
    """Initial values of the fitted maps."""

    values: dict[str, float] = _f({}, "initial value per parameter (name: value), e.g. "
                                  "{albedo: 0.5}; unset ones take the model's defaults "
                                  "(ParamSpec.default)")


@dataclass
class GeometryConfig:
    """Refinement of the cameras' poses and the vertex positions."""

    refine_cameras: bool = _f(False, "also refine the train cameras' poses (rotation and "
                              "translation per camera); each step then rasterizes the "
                              "train views again")
    refine_vertices: bool = _f(False, "also refine the vertex positions (smoothed by "
                               "vertex_smoothness); each step then rasterizes the train "
                               "views again")
    lr: float = _f(1e-3, "Adam learning rate of the pose (radians, scene units) and vertex "
                   "parameters", min=0.0, max=1.0)
    silhouette_weight: float = _f(1.0, "weight of the squared difference between the soft "
                                  "silhouette of the current geometry and the dataset's "
                                  "masks (frames with a 'mask_path'; 0 = interior shading "
                                  "only)", min=0.0)
    silhouette_sigma: float = _f(1e-5, "sharpness sigma of the soft silhouette (NDC units "
                                 "squared of the image's shorter side; 1e-5 blurs about a "
                                 "pixel at 256x256)", min=1e-9, max=1.0)
    test_pose_steps: int = _f(50, "with refine_cameras: Adam steps that align the held-out "
                              "cameras' poses (maps frozen) before they are scored",
                              min=0, max=100_000)
    vertex_smoothness: float = _f(10.0, "weight of the squared uniform Laplacian of the "
                                  "vertex offsets", min=0.0)


@dataclass
class SkipConfig:
    """What the fit leaves out where the scene does not need it. Each is on by default
    and changes no result beyond rounding; turn one off only to measure what it saves
    (``benchmarks/specialisation.py``). The resolved plan is ``fit/plan.json``."""

    unlit: bool = _f(True, "shade only the non-zero (sample, frame, light sample) entries: "
                     "none for back-facing, unlit or shadowed samples, lights behind the "
                     "surface or of zero intensity, frames padded to the camera with most")
    constant_lobe: bool = _f(True, "hold the lobe maps (roughness, shininess...) at their "
                             "initial values where nothing constrains them: a constant "
                             "k_s = 0, or no texel at which the frames' radiance moves "
                             "with them")
    flat_height: bool = _f(True, "fit no height (flat normals) where the dataset declares "
                           "height_scale 0")


@dataclass
class FitConfig:
    """The optimisation that recovers the maps."""

    device: str = _f("cpu", "torch device of the fit: 'cpu', or 'cuda' / 'cuda:N' where "
                     "torch has CUDA")
    threads: int = _f(0, "torch CPU threads (0 = torch's default)", min=0)
    seed: int = _f(0, "seed of the fit", min=0)
    native: bool = _f(True, "shade the fit's steps with the fused native CPU kernel where it "
                      "applies (lambert_ggx with a constant k_s, float32/64 on the CPU, "
                      "fixed geometry, no relief): no compile wait; off: fit.compile's")
    compile: bool = _f(True, "fuse the per-sample shading with torch.compile where that is "
                       "faster end to end (falls back to eager when no compiler works)")
    compile_min_seconds: float = _f(40.0, "with a time budget, compile only when at least this "
                                    "many seconds of it are left after the set-up: a cold "
                                    "compile stalls about 20 s of a 2-core machine, which a "
                                    "shorter fit spends better on eager steps", min=0.0)
    map_resolution: int = _f(0, "resolution R of the recovered square maps (0 = that of "
                             "the dataset's true maps when it lists them, else chosen from "
                             "the sampling density)", min=0, max=8192)
    pyramid_levels: int = _f(5, "levels of the multi-resolution map parameterisation "
                             "(1 = plain per-texel)", min=1, max=12)
    eval_every: int = _f(50, "steps between map-error evaluations in curve.csv", min=1)
    checkpoint_every: int = _f(50, "steps between checkpoints", min=1)
    relief: str = _f("auto", "parallax-aware forward model: the maps read where the eye ray "
                     "meets the height field ('pom', 'relief', or 'relief_shadow' with the "
                     "relief's self-shadowing; march settings in fit.render.relief), 'off', "
                     "or 'auto' = relief_shadow where the dataset's surface is truly "
                     "displaced, off where its relief is a normal map",
                     choices=["auto", "off", "pom", "relief", "relief_shadow"])
    stop: StopConfig = field(default_factory=StopConfig, metadata={"help": "stopping"})
    optim: OptimConfig = field(default_factory=OptimConfig, metadata={"help": "optimiser"})
    render: RenderSettings = field(default_factory=lambda: RenderSettings(tangent_frame="face"),
                                   metadata={"help": "the forward model's sampling; its "
                                             "tangent_frame is Mitsuba 3's, 'face'"})
    loss: LossConfig = field(default_factory=LossConfig, metadata={"help": "image loss"})
    priors: PriorConfig = field(default_factory=PriorConfig, metadata={"help": "priors"})
    init: InitConfig = field(default_factory=InitConfig, metadata={"help": "initial maps"})
    geometry: GeometryConfig = field(default_factory=GeometryConfig,
                                     metadata={"help": "camera and vertex refinement"})
    skip: SkipConfig = field(default_factory=SkipConfig,
                             metadata={"help": "what the fit leaves out where not needed"})


@dataclass
class ExportConfig:
    """The real-time package."""

    glb: bool = _f(True, "write material.glb (glTF 2.0)")
    compress: bool = _f(True, "also write BC1 copies of the colour maps and a BC5 copy of "
                        "the normal map, with full mip chains, as DDS files (the viewer's "
                        "compressed textures; the EXRs stay the exact data)")


@dataclass
class ViewConfig:
    """Viewer screenshots."""

    camera: int = _f(-1, "dataset frame whose camera and lights the screenshots use "
                     "(-1 = first held-out frame, else first frame)")
    techniques: list[str] = _f(list(DEFAULT_TECHNIQUES), "mapping techniques to "
                               "screenshot (invrender.mapping.techniques.TECHNIQUES); the "
                               "last one is the window's and the turntable's")
    render: RenderSettings = field(default_factory=RenderSettings,
                                   metadata={"help": "the viewer's sampling"})
    turntable_frames: int = _f(72, "views in one full turn of `invrender view --turntable`",
                               min=2, max=3600)
    turntable_fps: int = _f(24, "frames per second of the turntable video", min=1, max=240)
    compressed_textures: bool = _f(True, "screenshots, window and turntable: upload the "
                                   "package's BC1 / BC5 maps where it has them and the "
                                   "driver decodes them (false: the float maps)")


@dataclass
class Config:
    """An experiment: scene → dataset → fit → export → view."""

    name: str = _f("demo", "run name; outputs go to <output_dir>/<name>")
    output_dir: str = _f("runs", "folder of the run directories")
    allow_outside_paths: bool = _f(False, "let a dataset's transforms.json name files outside "
                                   "its folder (its mesh, images, masks and maps); by default "
                                   "such a path is a one-line error")
    scene: SceneConfig = field(default_factory=SceneConfig, metadata={"help": "scene"})
    material: MaterialConfig = field(default_factory=MaterialConfig,
                                     metadata={"help": "material"})
    render: RenderConfig = field(default_factory=RenderConfig, metadata={"help": "render"})
    fit: FitConfig = field(default_factory=FitConfig, metadata={"help": "fit"})
    export: ExportConfig = field(default_factory=ExportConfig, metadata={"help": "export"})
    view: ViewConfig = field(default_factory=ViewConfig, metadata={"help": "view"})

    @property
    def run_dir(self) -> Path:
        return Path(self.output_dir) / self.name


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        return f"list of {len(typing.get_args(tp))} numbers"
    if origin is list:
        (arg,) = typing.get_args(tp)
        return f"list of {_type_name(arg)}"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, key: str, meta: dict) -> Any:
    """Check ``value`` against type ``tp`` and the metadata bounds; return it converted."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            if key in MOVED_VALUES:
                raise InvrenderError(f"config key '{key}' is a section now; set "
                                     f"'{MOVED_VALUES[key]}' instead")
            raise InvrenderError(f"config key '{key}' must be a mapping, got {value!r}")
        return _build(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise InvrenderError(f"config key '{key}' must be a list of {len(args)} entries, "
                                 f"got {value!r}")
        item_meta = {k: v for k, v in meta.items() if k != "length"}
        return tuple(_convert(v, a, f"{key}[{i}]", item_meta)
                     for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise InvrenderError(f"config key '{key}' must be a {_type_name(tp)}, got {value!r}")
        if "length" in meta and len(value) != meta["length"]:
            raise InvrenderError(f"config key '{key}' must have {meta['length']} entries, "
                                 f"got {len(value)}")
        item_meta = {k: v for k, v in meta.items() if k != "length"}
        return [_convert(v, arg, f"{key}[{i}]", item_meta) for i, v in enumerate(value)]
    if origin is dict:
        key_t, val_t = typing.get_args(tp)
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise InvrenderError(f"config key '{key}' must be a mapping of names to "
                                 f"{_type_name(val_t)}, got {value!r}")
        return {k: _convert(v, val_t, f"{key}.{k}", meta) for k, v in value.items()}
    if origin in (typing.Union, types.UnionType):
        raise TypeError("union config fields are not supported")
    if tp is bool:
        if not isinstance(value, bool):
            raise InvrenderError(f"config key '{key}' must be true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvrenderError(f"config key '{key}' must be an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InvrenderError(f"config key '{key}' must be a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise InvrenderError(f"config key '{key}' must be a number, got NaN")
    elif tp is str:
        if isinstance(value, bool) and {"on", "off"} & set(meta.get("choices", ())):
            value = "on" if value else "off"  # YAML reads a bare off / on as a boolean
        if not isinstance(value, str):
            raise InvrenderError(f"config key '{key}' must be a string, got {value!r}")
    if "choices" in meta and value not in meta["choices"]:
        raise InvrenderError(f"config key '{key}' must be one of {meta['choices']}, "
                             f"got {value!r}")
    if "min" in meta and value < meta["min"]:
        raise InvrenderError(f"config key '{key}' must be >= {meta['min']}, got {value!r}")
    if "max" in meta and value > meta["max"]:
        raise InvrenderError(f"config key '{key}' must be <= {meta['max']}, got {value!r}")
    return value


def _build(cls: type, data: dict, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in fields:
            where = f"{prefix}.{k}" if prefix else k
            if where in MOVED_KEYS:
                raise InvrenderError(f"config key '{where}' moved to '{MOVED_KEYS[where]}'")
            raise InvrenderError(f"unknown config key '{where}'; known keys here: "
                                 f"{', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            key = f"{prefix}.{name}" if prefix else name
            value = data[name]
            if (dataclasses.is_dataclass(hints[name]) and isinstance(value, dict)
                    and f.default_factory is not dataclasses.MISSING):
                value = _merge(to_dict(f.default_factory()), value)  # the section's defaults
            kwargs[name] = _convert(value, hints[name], key, dict(f.metadata))
    try:
        return cls(**kwargs)
    except InvrenderError as e:  # a settings object's own cross-field checks
        raise InvrenderError(f"config section '{prefix or cls.__name__}': {e}") from None


def _set_dotted(d: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    cur = d
    for p in parts[:-1]:
        nxt = cur.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise InvrenderError(f"config key '{dotted}': '{p}' is not a section")
        cur = nxt
    cur[parts[-1]] = value


def parse_overrides(items: list[str]) -> dict:
    """``["fit.steps=300", "render.views=12"]`` → a nested dict (values parsed as YAML)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise InvrenderError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise InvrenderError(f"override {item!r} has an empty key")
        try:
            value = read_yaml(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        _set_dotted(out, key, value)
    return out


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a YAML config (or the defaults) and apply dotted overrides.

    Raises:
        InvrenderError: missing file, malformed YAML, unknown key, wrong type or range.
    """
    data = ({} if path is None else
            read_yaml_mapping(path, "config", "must hold a mapping of config keys"))
    data = _merge(data, parse_overrides(overrides or []))
    cfg = _build(Config, data)
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Cross-field checks that a single field's range cannot express."""
    if cfg.render.test_views >= cfg.render.views:
        raise InvrenderError(f"config key 'render.test_views' must be < render.views "
                             f"({cfg.render.views}), got {cfg.render.test_views}")
    from invrender.mapping.techniques import TECHNIQUES
    from invrender.shading.models import MODELS

    if cfg.material.model not in MODELS:
        raise InvrenderError(f"config key 'material.model' must be one of {sorted(MODELS)}, "
                             f"got {cfg.material.model!r}")
    cfg.material.as_material()  # unknown constants
    bad = [t for t in cfg.view.techniques if t not in TECHNIQUES]
    if bad:
        raise InvrenderError(f"config key 'view.techniques' has {bad}; known techniques: "
                             f"{', '.join(TECHNIQUES)}")
    dev = cfg.fit.device
    if dev != "cpu" and not (dev == "cuda" or (dev.startswith("cuda:")
                                               and dev[5:].isdigit())):
        raise InvrenderError(f"config key 'fit.device' must be 'cpu', 'cuda' or 'cuda:N', "
                             f"got {dev!r}")
    lo, hi = cfg.scene.roughness_range
    if lo > hi:
        raise InvrenderError("config key 'scene.roughness_range' must be [min, max] with "
                             f"min <= max, got {cfg.scene.roughness_range}")


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def to_dict(cfg: Any) -> dict:
    """The config as plain data (for YAML: tuples become lists)."""
    return _plain(dataclasses.asdict(cfg))


def to_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def describe(cls: type = Config, prefix: str = "", defaults: Any = None) -> list[str]:
    """One line per key: ``key (type, default): help`` — for ``invrender config``
    (``defaults``: the section's default instance, where its parent sets one)."""
    lines = []
    defaults = cls() if defaults is None else defaults
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = typing.get_type_hints(cls)[f.name]
        default = getattr(defaults, f.name)
        if dataclasses.is_dataclass(tp):
            lines += describe(tp, key + ".", default)
            continue
        lines.append(f"{key} ({_type_name(tp)}, default {default!r}): {f.metadata['help']}")
    return lines
