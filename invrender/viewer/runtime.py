"""The moderngl real-time runtime: the shading models of the PyTorch side in GLSL,
with normal / parallax mapping, light maps and alpha maps, offscreen (EGL) or in a
window.

Orientation, once (DESIGN.md):

- Textures: the map arrays are uploaded row 0 first, and OpenGL puts the first row
  of data at ``t = 0``. Our ``v = 0`` is row 0 as well, so GL's ``(s, t)`` *is* our
  ``(u, v)``: no uv or texture flip exists anywhere in the viewer (see
  :meth:`Viewer._upload_map`, the one place that decides it).
- Images: ``glReadPixels`` returns the bottom row first; :meth:`Viewer._read_image`
  flips it once so that row 0 is the top of the image (NDC ``y = +1``), as in the
  PyTorch renderer. This is the only flip.

Techniques live in one registry, :data:`TECHNIQUES`: each is a GLSL file under
``shaders/`` defining ``Surface technique(Frame f, vec3 v)`` (the uv to read the
maps at and the world shading normal), spliced into ``mesh.frag.glsl`` at
``#include <technique>``. POM, relief or displacement mapping plug in by adding a
file and a :func:`register_technique` call.

Shading models live in :data:`SHADER_MODELS` (:func:`register_shader_model`): each
names the GLSL function of one registered :class:`~invrender.shading.models.ModelSpec`,
whose arguments are ``(n, l, v)``, then the model's parameters in ``ParamSpec`` order
(``vec3`` for 3 channels, ``float`` for 1), then its constants in ``ModelSpec``
order (``float``), then ``vec3 tangent`` for models that need one. The glue — one
sampler ``u_map_<param>`` per parameter map, one ``uniform float u_c_<constant>`` per
constant, ``struct Params``, ``read_params(uv, frame)``, ``brdf(n, l, v, params)`` and
``diffuse_reflectance(params)`` — is generated from the ``ModelSpec`` by
:func:`model_glsl`, so a model's maps are bound by name from the package. The 29
Cook-Torrance configurations share one GLSL function; their wrappers are generated
from :data:`~invrender.shading.microfacet.CONFIGURATIONS`.

Alpha and light maps (conventions in :mod:`invrender.export.package`):

- ``alpha_mode="test"``: fragments with ``α < alpha_cutoff`` are discarded (the
  background shows), the rest are opaque.
- ``alpha_mode="blend"``: the fragment shader writes premultiplied colour
  ``(α·L, α)`` and the framebuffer blends with ``glBlendFunc(ONE,
  ONE_MINUS_SRC_ALPHA)`` over the cleared background ``(background, 0)``: straight
  alpha composited "over", ``α·L + (1 − α)·background``. A depth pre-pass first
  keeps only the nearest surface of each sample, which then blends over the
  background — as :func:`invrender.shading.render.render` does. Surfaces behind a
  transparent one are therefore *not* seen through it: that needs the transparent
  triangles sorted back to front (or order-independent transparency), which this
  runtime does not do.
- light map: ``L += ρ_d(uv) · lightmap(uv)`` (the model's ``diffuse_param`` map),
  added to the direct light, read at the technique's uv.

Lights (``shaders/lights.glsl``, one GLSL function per type): every light of
:mod:`invrender.scene.lights`, with the sample sets of
:func:`invrender.shading.lights.incident` point for point — point (``kc, kl, kq``),
directional, rectangle and disk (area sampling on the midpoints of a ``k × k`` grid,
the concentric map for the disk), sphere (uniform cone sampling), box and sphere
volumes (cone of the bounding sphere, chord lengths) and ambient. ``k =
round(√light_samples)`` for area and volume lights. Ambient light follows
``ambient``: ``"environment"`` (the default: a uniform environment of radiance
``L_a`` as ``k × k`` cosine-weighted samples about the geometric normal, ``k =
round(√ambient_samples)``, every model's glossy lobe sees it; what Mitsuba's
``constant`` emitter renders and the fit assumes, so the viewer shows what the dataset
shows) or ``"classic"`` (``L_a · ρ_d``, the lecture notes' ambient term). Both sample
counts default to :data:`~invrender.shading.lights.DEFAULT_SAMPLES` (64), the default
of :func:`invrender.shading.render.render`; the fit uses 16 and 256
(``fit.light_samples``, ``fit.ambient_samples``). As on the PyTorch side no shadows are
traced: a sample is dark where ``l`` or ``v`` is below the geometric normal, the
triangle's face normal (each vertex carries it: the mesh is drawn unindexed).
The lights are uploaded as one packed uniform array of ``max_lights`` entries (type,
position, colour, two axes, radius) and shaded in one loop, so any mix of types costs
no recompile.
"""

from __future__ import annotations

import math
import os
import re
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from invrender.errors import InvrenderError
from invrender.export.package import Package, load_package
from invrender.io import write_exr, write_json, write_png
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import (
    LIGHT_TYPES,
    AmbientLight,
    BoxVolumeLight,
    DirectionalLight,
    DiskLight,
    Light,
    PointLight,
    RectangleLight,
    SphereLight,
    SphereVolumeLight,
)
from invrender.shading.lights import DEFAULT_SAMPLES

DEFAULT_MAX_LIGHTS = 8
GL_REQUIRE = 330
ALPHA_MODES = ("opaque", "test", "blend")
AMBIENT_MODES = ("classic", "environment")
DEFAULT_AMBIENT = "environment"
#: The shader's light type codes (``LIGHT_*`` in ``shaders/lights.glsl``).
LIGHT_CODES = {name: k for k, name in enumerate(LIGHT_TYPES)}
_LIGHT_CLASSES = {"point": PointLight, "directional": DirectionalLight,
                  "rectangle": RectangleLight, "disk": DiskLight, "sphere": SphereLight,
                  "box_volume": BoxVolumeLight, "sphere_volume": SphereVolumeLight,
                  "ambient": AmbientLight}


def grid_size(samples: int) -> int:
    """``k`` of the ``k × k`` sample grid for ``samples``, as
    :func:`invrender.shading.lights.grid` rounds it."""
    return max(1, int(round(math.sqrt(samples))))


# --------------------------------------------------------------------------- techniques


@dataclass(frozen=True)
class Technique:
    """A mapping technique of the viewer.

    Attributes:
        name: the key in :data:`TECHNIQUES` and the screenshot's file name.
        shader: the GLSL file (in ``shaders/``) defining
            ``Surface technique(Frame f, vec3 v)``.
        description: one line for ``--help`` texts and reports.
        needs_height: the technique displaces by the height map (parallax, POM,
            relief, displacement); on a package without relief it is drawn as normal
            mapping instead (the same image, none of the height-field work).
    """

    name: str
    shader: str
    description: str
    needs_height: bool = False


TECHNIQUES: dict[str, Technique] = {}


def register_technique(technique: Technique) -> Technique:
    """Add a technique to :data:`TECHNIQUES` (its shader file must exist)."""
    if technique.name in TECHNIQUES:
        raise ValueError(f"technique {technique.name!r} is already registered")
    TECHNIQUES[technique.name] = technique
    return technique


register_technique(Technique("none", "technique_none.glsl",
                             "interpolated vertex normal, no normal or height map"))
register_technique(Technique("normal", "technique_normal.glsl",
                             "normal mapping (TBN from the vertex tangent and handedness)"))
register_technique(Technique("parallax", "technique_parallax.glsl",
                             "parallax mapping with offset limiting, then normal mapping",
                             needs_height=True))


def get_technique(name: str) -> Technique:
    """The registered technique ``name``; an :class:`InvrenderError` lists the known ones."""
    try:
        return TECHNIQUES[name]
    except KeyError:
        raise InvrenderError(f"unknown viewer technique {name!r}; choose from "
                             f"{', '.join(TECHNIQUES)}") from None


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class ShaderModel:
    """The GLSL side of a registered shading model.

    Attributes:
        name: the :class:`~invrender.shading.models.ModelSpec` name.
        shader: the GLSL file (in ``shaders/``) with the model's function.
        function: the GLSL function, called as ``function(n, l, v, <parameters in
            ParamSpec order>, <constants in ModelSpec order>[, tangent])``.
        body: generated GLSL defining ``function`` (spliced after ``shader``), or "".
    """

    name: str
    shader: str
    function: str
    body: str = ""


SHADER_MODELS: dict[str, ShaderModel] = {}


def register_shader_model(model: ShaderModel) -> ShaderModel:
    """Add a model to :data:`SHADER_MODELS` (its ``ModelSpec`` must be registered)."""
    from invrender.shading.models import get_model

    get_model(model.name)
    if model.name in SHADER_MODELS:
        raise ValueError(f"shader model {model.name!r} is already registered")
    SHADER_MODELS[model.name] = model
    return model


def _glsl_type(channels: int) -> str:
    if channels == 3:
        return "vec3"
    if channels == 1:
        return "float"
    raise ValueError(f"GLSL parameters have 1 or 3 channels, not {channels}")


def _cook_torrance_wrapper(name: str, dist: str, geom: str, fres: str) -> str:
    """The GLSL wrapper of one Cook-Torrance configuration: its ``ModelSpec``'s
    arguments, forwarded to ``cook_torrance(...)`` with ``D, G, F`` fixed."""
    from invrender.shading.models import get_model

    spec = get_model(name)
    args = [f"{_glsl_type(p.channels)} {p.name}" for p in spec.params]
    args += [f"float {c}" for c in spec.constants]
    names = {p.name: p.name for p in spec.params} | {c: f"vec3({c})" for c in spec.constants}
    f0 = names.get("f0", "vec3(0.04)")
    eta = names.get("eta", "vec3(1.5)")
    k = names.get("k", "vec3(0.0)")
    return (f"vec3 brdf_{name}(vec3 n, vec3 l, vec3 v, {', '.join(args)}) {{\n"
            f"    return cook_torrance(n, l, v, albedo, roughness, k_s, {f0}, {eta}, {k}, "
            f"D_{dist.upper()}, G_{geom.upper()}, F_{fres.upper()});\n}}\n")


def _register_shader_models() -> None:
    from invrender.shading.microfacet import CONFIGURATIONS

    register_shader_model(ShaderModel("lambert_ggx", "lambert_ggx.glsl", "brdf_lambert_ggx"))
    for name in ("lambert", "phong", "phong_normalized", "blinn_phong",
                 "blinn_phong_normalized", "oren_nayar", "oren_nayar_qualitative"):
        register_shader_model(ShaderModel(name, "classic.glsl", f"brdf_{name}"))
    for name, (dist, geom, fres) in CONFIGURATIONS.items():
        register_shader_model(ShaderModel(name, "microfacet.glsl", f"brdf_{name}",
                                          _cook_torrance_wrapper(name, dist, geom, fres)))
    for name in ("gaussian", "ward", "principled"):
        register_shader_model(ShaderModel(name, "microfacet.glsl", f"brdf_{name}"))


_register_shader_models()

#: Models the viewer shades (every registered ModelSpec with a GLSL function).
VIEWER_MODELS: tuple[str, ...] = tuple(SHADER_MODELS)


def get_shader_model(name: str) -> ShaderModel:
    """The GLSL model ``name``; an :class:`InvrenderError` says which models exist."""
    try:
        return SHADER_MODELS[name]
    except KeyError:
        raise InvrenderError(f"the viewer has no GLSL version of model {name!r}; it shades "
                             f"{', '.join(SHADER_MODELS)}") from None


def model_glsl(name: str) -> str:
    """The GLSL block generated from model ``name``'s ``ModelSpec``: the parameter
    samplers ``u_map_<param>``, the constants ``u_c_<constant>``, ``struct Params``,
    ``Params read_params(vec2 uv, Frame f)``, ``vec3 brdf(n, l, v, Params)`` and
    ``vec3 diffuse_reflectance(Params)`` (the ``diffuse_param`` map, 0 without one)."""
    from invrender.shading.models import get_model

    spec = get_model(name)
    sm = get_shader_model(name)
    lines = [f"// generated from ModelSpec {name!r} (invrender.viewer.runtime.model_glsl)"]
    lines += [f"uniform sampler2D u_map_{p.name};  // {p.channels} channel(s), "
              f"[{p.lo:g}, {p.hi:g}]" for p in spec.params]
    lines += [f"uniform float u_c_{c};" for c in spec.constants]
    lines.append("struct Params {")
    lines += [f"    {_glsl_type(p.channels)} {p.name};" for p in spec.params]
    lines.append("    vec3 tangent;  // T of the frame (dp/du orthogonal to the normal)")
    lines.append("};")
    lines.append("Params read_params(vec2 uv, Frame f) {")
    lines.append("    Params p;")
    for prm in spec.params:
        swz = "rgb" if prm.channels == 3 else "r"
        lines.append(f"    p.{prm.name} = texture(u_map_{prm.name}, uv).{swz};")
    lines.append("    p.tangent = f.T;")
    lines.append("    return p;")
    lines.append("}")
    if sm.body:
        lines.append(sm.body)
    args = ["n", "l", "v"] + [f"p.{prm.name}" for prm in spec.params]
    args += [f"u_c_{c}" for c in spec.constants]
    if spec.needs_tangent:
        args.append("p.tangent")
    lines.append("vec3 brdf(vec3 n, vec3 l, vec3 v, Params p) {")
    lines.append(f"    return {sm.function}({', '.join(args)});")
    lines.append("}")
    d = next((prm for prm in spec.params if prm.name == spec.diffuse_param), None)
    rho = "vec3(0.0)" if d is None else (f"p.{d.name}" if d.channels == 3 else
                                         f"vec3(p.{d.name})")
    lines.append(f"vec3 diffuse_reflectance(Params p) {{ return {rho}; }}")
    return "\n".join(lines) + "\n"


def gauss_legendre_glsl() -> str:
    """GLSL constants of the Gaussian distribution's quadrature, from
    :mod:`invrender.shading.terms` (the same nodes and weights)."""
    from invrender.shading import terms

    def arr(xs) -> str:
        return ", ".join(f"{x:.9e}" for x in xs)

    n = len(terms.GL_NODES)
    return (f"const int GL_N = {n};\n"
            f"const float GL_NODES[{n}] = float[{n}]({arr(terms.GL_NODES)});\n"
            f"const float GL_WEIGHTS[{n}] = float[{n}]({arr(terms.GL_WEIGHTS)});\n"
            f"const float GAUSSIAN_CUTOFF = {terms.GAUSSIAN_CUTOFF:.9e};\n")


# --------------------------------------------------------------------------- shaders


_INCLUDE = re.compile(r'^\s*#include\s+(?:"([^"]+)"|<([^>]+)>)\s*$')


def shader_source(name: str) -> str:
    """The text of ``shaders/<name>`` (package data)."""
    res = resources.files("invrender.viewer").joinpath("shaders", name)
    if not res.is_file():
        raise FileNotFoundError(f"viewer shader {name!r} is missing from invrender/viewer/shaders")
    return res.read_text()


def assemble_shader(name: str, technique: Technique | None = None,
                    defines: dict[str, Any] | None = None, model: str | None = None
                    ) -> tuple[str, list[str]]:
    """Resolve ``#include "file.glsl"`` (each file once) and the runtime's blocks:
    ``#include <technique>`` (the technique's file), ``<brdf>`` (the model's GLSL
    file), ``<model>`` (:func:`model_glsl`) and ``<gauss_legendre>``.

    Returns:
        ``(source, files)``: the GLSL 330 source with a ``#line 1 k`` before the text
        of ``files[k]`` (generated blocks appear as ``<name>``), so compiler messages
        name ``k:line``.
    """
    files: list[str] = []
    seen: set[str] = set()
    blocks: dict[str, str] = {"gauss_legendre": "<gauss_legendre>"}
    generated: dict[str, str] = {"<gauss_legendre>": gauss_legendre_glsl()}
    if technique is not None:
        blocks["technique"] = technique.shader
    if model is not None:
        blocks["brdf"] = get_shader_model(model).shader
        blocks["model"] = "<model>"
        generated["<model>"] = model_glsl(model)

    def expand(fname: str) -> str:
        if fname in seen:
            return ""
        seen.add(fname)
        index = len(files)
        files.append(fname)
        out = [f"#line 1 {index}"]
        text = generated[fname] if fname in generated else shader_source(fname)
        for lineno, line in enumerate(text.splitlines(), start=1):
            m = _INCLUDE.match(line)
            if m is None:
                out.append(line)
                continue
            target = m.group(1)
            if m.group(2) is not None:
                if m.group(2) not in blocks:
                    raise ValueError(f"{fname}:{lineno}: unknown include <{m.group(2)}>")
                target = blocks[m.group(2)]
            out.append(expand(target))
            out.append(f"#line {lineno + 1} {index}")
        return "\n".join(out)

    header = [f"#version {GL_REQUIRE} core"]
    header += [f"#define {k} {v}" for k, v in (defines or {}).items()]
    return "\n".join(header) + "\n" + expand(name) + "\n", files


# --------------------------------------------------------------------------- context


def has_display() -> bool:
    """True when a window could be opened (``DISPLAY`` or ``WAYLAND_DISPLAY`` is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def create_gl_context(backend: str | None = "egl"):
    """A standalone (offscreen) moderngl context, OpenGL 3.3 core or newer.

    Args:
        backend: ``"egl"`` (headless, e.g. Mesa llvmpipe) or ``None`` for the platform
            default (GLX/WGL/CGL, needs a display on Linux).
    Raises:
        InvrenderError: no context could be created.
    """
    import moderngl

    try:
        kwargs = {"backend": backend} if backend else {}
        return moderngl.create_standalone_context(require=GL_REQUIRE, **kwargs)
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InvrenderError(
            f"cannot create an OpenGL {GL_REQUIRE // 100}.{GL_REQUIRE // 10 % 10} context "
            f"(backend={backend!r}: {msg}); install Mesa's EGL/GL drivers (Debian: libegl1 "
            "libgl1-mesa-dri) or pick another backend") from None


# --------------------------------------------------------------------------- viewer


def _near_far(camera: Camera, center: np.ndarray, radius: float) -> tuple[float, float]:
    """Clip planes that enclose the mesh's bounding sphere (depth along the view axis)."""
    w2c = camera.world_to_camera()
    depth = -(w2c[:3, :3] @ center + w2c[:3, 3])[2]
    far = max(depth + radius, 1e-3) * 1.01 + 1e-3
    near = max(depth - radius, 0.0) * 0.99
    return max(near, far * 1e-5), far


def fit_camera(camera: Camera, width: int, height: int) -> Camera:
    """``camera`` with its intrinsics rescaled to a ``width × height`` image."""
    if (camera.width, camera.height) == (width, height):
        return camera
    sx, sy = width / camera.width, height / camera.height
    return Camera(np.asarray(camera.camera_to_world, dtype=np.float64), int(width), int(height),
                  camera.fl_x * sx, camera.fl_y * sy, camera.cx * sx, camera.cy * sy)


class Viewer:
    """Render a :class:`~invrender.export.package.Package` with moderngl.

    The mesh is uploaded once (positions, normals, tangents with ``w``, uv) and every
    map of the package as a float texture (RGBA32F / R32F, ``GL_LINEAR``,
    ``GL_CLAMP_TO_EDGE``, no mipmaps: the PyTorch reference samples bilinear with
    clamp). Each frame is drawn at ``supersample ×`` the size into an RGBA32F
    framebuffer and box-downsampled.

    Args:
        package: the loaded package (any model of :data:`VIEWER_MODELS`; constants from
            its material, defaults from the ``ModelSpec``).
        width, height: output image size in pixels.
        backend: moderngl standalone backend (``"egl"`` offscreen); ignored with ``ctx``.
        supersample: samples per pixel along each axis (``s × s`` box filter).
        max_lights: size of the shader's packed light array (lights of any type).
        ctx: an existing moderngl context to use (not released by :meth:`release`).
        parallax_bias: the lecture notes' ``b`` in ``h_n = s·h − b`` (0: the mesh is
            the ``height = 0`` surface).
        alpha_mode: ``"opaque"``, ``"test"`` or ``"blend"`` (see the module docstring);
            None: the package's (``"opaque"`` without an alpha map).
        alpha_cutoff: the alpha-test threshold; None: the package's (0.5).
        lightmap: add the package's light map; None: when it has one.
        background: linear RGB behind the mesh (and behind transparent texels).
        ambient: ``"environment"`` (default) or ``"classic"``: how ambient lights shade
            (see the module docstring and :func:`invrender.shading.lights.shade`).
        light_samples: samples per area or volume light and fragment (rounded to a
            square ``k²``; :func:`invrender.shading.render.render`'s ``samples``).
        ambient_samples: cosine-weighted samples per ambient light and fragment with
            ``ambient="environment"`` (rounded to a square ``k²``).

    ``ambient``, ``light_samples`` and ``ambient_samples`` are uniforms: they may be
    changed between frames. ``last_info`` holds the timings of the latest frame
    (``draw_ms``: draw and ``glFinish``; ``frame_ms``: also readback and downsampling).
    """

    def __init__(self, package: Package, width: int, height: int, backend: str | None = "egl",
                 supersample: int = 2, max_lights: int = DEFAULT_MAX_LIGHTS, ctx=None,
                 parallax_bias: float = 0.0, alpha_mode: str | None = None,
                 alpha_cutoff: float | None = None, lightmap: bool | None = None,
                 background: Sequence[float] = (0.0, 0.0, 0.0),
                 ambient: str = DEFAULT_AMBIENT, light_samples: int = DEFAULT_SAMPLES,
                 ambient_samples: int = DEFAULT_SAMPLES) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be >= 1, got {width}x{height}")
        if int(supersample) < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        if package.model not in VIEWER_MODELS:
            raise InvrenderError(f"the viewer shades {', '.join(VIEWER_MODELS)} only; the "
                                 f"package's model is {package.model!r}")
        mode = package.alpha_mode if alpha_mode is None else str(alpha_mode)
        if mode not in ALPHA_MODES:
            raise InvrenderError(f"alpha_mode must be one of {', '.join(ALPHA_MODES)}, got "
                                 f"{mode!r}")
        if mode != "opaque" and package.alpha is None:
            raise InvrenderError(f"alpha_mode {mode!r} needs an alpha map, and the package has "
                                 "none: export one (export_package(..., alpha=...))")
        use_lightmap = package.lightmap is not None if lightmap is None else bool(lightmap)
        if use_lightmap and package.lightmap is None:
            raise InvrenderError("lightmap=True, but the package has no light map: export one "
                                 "(export_package(..., lightmap=...))")
        bg = tuple(float(x) for x in background)
        if len(bg) != 3:
            raise ValueError(f"background must be 3 numbers (linear RGB), got {background!r}")
        self.ambient = ambient
        self.light_samples = light_samples
        self.ambient_samples = ambient_samples
        self._check_sampling()
        self.package = package
        self.width, self.height = int(width), int(height)
        self.supersample = int(supersample)
        self.max_lights = int(max_lights)
        self.parallax_bias = float(parallax_bias)
        self.alpha_mode = mode
        self.alpha_cutoff = float(package.alpha_cutoff if alpha_cutoff is None else alpha_cutoff)
        self.use_lightmap = use_lightmap
        self.background = bg
        self.constants = package.constants
        self.spec = package.spec
        # texture units: geometry, alpha, light map, then the model's parameters
        self._units = {"height": 0, "normal": 1, "alpha": 2, "lightmap": 3}
        for k, prm in enumerate(self.spec.params):
            self._units[prm.name] = 4 + k
        self._own_ctx = ctx is None
        self.ctx = create_gl_context(backend) if ctx is None else ctx
        self._programs: dict[str, Any] = {}
        self._vaos: dict[str, Any] = {}
        self.last_info: dict[str, Any] = {}
        try:
            self._upload_mesh()
            self._textures = {name: self._upload_map(package.maps[name])
                              for name in self._units if name in package.maps}
            self._make_framebuffer()
        except BaseException:
            self.release()
            raise

    # -- resources

    def _upload_mesh(self) -> None:
        """The mesh, unindexed: three vertices per triangle (position, normal, tangent,
        uv), each with the triangle's face normal
        (:func:`invrender.shading.render.face_normals`, the geometric normal)."""
        from invrender.shading.render import face_normals

        mesh = self.package.mesh
        faces = mesh.faces.reshape(-1)
        attrs = np.concatenate([mesh.positions.numpy(), mesh.normals.numpy(),
                                mesh.tangents.numpy(), mesh.uvs.numpy()], axis=1)[faces.numpy()]
        fn = np.repeat(face_normals(mesh).detach().cpu().float().numpy(), 3, axis=0)
        attrs = np.concatenate([attrs, fn], axis=1)
        self._vbo = self.ctx.buffer(np.ascontiguousarray(attrs, dtype="f4").tobytes())
        self._num_vertices = int(faces.numel())
        p = mesh.positions.double().numpy()
        self._center = 0.5 * (p.min(0) + p.max(0))
        self._radius = float(np.linalg.norm(p - self._center, axis=1).max()) + 1e-6
        # parallax can lift the surface by up to height_scale
        self._radius += abs(self.package.height_scale)

    def _upload_map(self, tensor) -> Any:
        """Upload an ``[H, W, C]`` map as a float texture, row 0 first.

        This decides the texture orientation for the whole viewer: GL's first row of
        data is ``t = 0`` and our row 0 is ``v = 0``, so shaders sample at ``(u, v)``
        unchanged (no flip of the data, nor of the uv).
        """
        import moderngl

        a = tensor.detach().cpu().float().numpy()
        h, w, c = a.shape
        if c == 3:  # RGBA32F (three-channel float textures are not colour-renderable)
            a = np.concatenate([a, np.ones((h, w, 1), np.float32)], axis=-1)
        tex = self.ctx.texture((w, h), a.shape[-1], np.ascontiguousarray(a, "f4").tobytes(),
                               dtype="f4")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = False  # GL_CLAMP_TO_EDGE
        tex.repeat_y = False
        return tex

    def _make_framebuffer(self) -> None:
        s = self.supersample
        size = (self.width * s, self.height * s)
        self._color = self.ctx.texture(size, 4, dtype="f4")  # RGBA32F: linear radiance
        import moderngl

        self._color.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._depth = self.ctx.depth_renderbuffer(size)
        self.fbo = self.ctx.framebuffer(color_attachments=[self._color],
                                        depth_attachment=self._depth)

    def program(self, technique: str):
        """The compiled program of ``technique`` (compiled on first use)."""
        tech = get_technique(technique)
        if tech.name not in self._programs:
            defines = {"MAX_LIGHTS": self.max_lights,
                       "ALPHA_MODE": ALPHA_MODES.index(self.alpha_mode),
                       "HAS_LIGHTMAP": int(self.use_lightmap)}
            vs, vfiles = assemble_shader("mesh.vert.glsl")
            fs, ffiles = assemble_shader("mesh.frag.glsl", tech, defines, self.package.model)
            try:
                prog = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
            except Exception as e:
                raise RuntimeError(f"GLSL of technique {tech.name!r}, model "
                                   f"{self.package.model!r} does not compile "
                                   f"(vertex files {vfiles}, fragment files {ffiles}; "
                                   f"errors are 'file_index:line'):\n{e}") from None
            for name, unit in self._units.items():
                sampler = f"u_{name}" if name in ("height", "normal", "alpha", "lightmap") \
                    else f"u_map_{name}"
                self._set_if(prog, sampler, unit)
            for name, value in self.constants.items():
                self._set_if(prog, f"u_c_{name}", float(value))
            self._set_if(prog, "u_alpha_cutoff", self.alpha_cutoff)
            self._set_if(prog, "u_height_scale", float(self.package.height_scale))
            self._set_if(prog, "u_uv_scale", tuple(float(x) for x in self.package.uv_scale))
            self._set_if(prog, "u_parallax_bias", self.parallax_bias)
            attrs = ("in_position", "in_normal", "in_tangent", "in_uv", "in_face_normal")
            names = [n for n in attrs if n in prog]
            fmt = " ".join(f if n in names else f"{int(f[0]) * 4}x" for n, f in
                           zip(attrs, ("3f", "3f", "4f", "2f", "3f"), strict=True))
            self._vaos[tech.name] = self.ctx.vertex_array(prog, [(self._vbo, fmt, *names)])
            self._programs[tech.name] = prog
        return self._programs[tech.name]

    @staticmethod
    def _set_if(prog, name: str, value) -> None:
        if name in prog:  # the compiler drops unused uniforms
            prog[name].value = value

    # -- drawing

    def _check_sampling(self) -> None:
        """Validate ``ambient``, ``light_samples`` and ``ambient_samples``."""
        if self.ambient not in AMBIENT_MODES:
            raise InvrenderError(f"ambient must be one of {', '.join(AMBIENT_MODES)}, got "
                                 f"{self.ambient!r}")
        for name in ("light_samples", "ambient_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise InvrenderError(f"{name} must be an integer >= 1, got {value!r}")

    def _set_lights(self, prog, lights: Sequence[Light]) -> None:
        """Pack ``lights`` into the shader's light array (see ``shaders/lights.glsl``)
        and set the sample grids and the ambient mode."""
        self._check_sampling()
        lights = list(lights)
        if len(lights) > self.max_lights:
            raise InvrenderError(f"{len(lights)} lights, but the viewer was built for at most "
                                 f"{self.max_lights}: pass max_lights={len(lights)}")
        m = self.max_lights
        kind = np.zeros(m, np.int32)
        arrays = {name: np.zeros((m, 3), np.float64) for name in
                  ("u_light_position", "u_light_color", "u_light_axis0", "u_light_axis1")}
        pos, color, ax0, ax1 = arrays.values()
        radius = np.zeros(m, np.float64)
        for k, lt in enumerate(lights):
            name = getattr(lt, "type", None)
            if name not in _LIGHT_CLASSES or not isinstance(lt, _LIGHT_CLASSES[name]):
                raise InvrenderError(f"light {k} is a {type(lt).__name__} object; the viewer "
                                     f"shades lights of invrender.scene.lights "
                                     f"({', '.join(LIGHT_TYPES)})")
            kind[k] = LIGHT_CODES[name]
            if isinstance(lt, PointLight):
                pos[k], color[k], ax0[k] = lt.position, lt.intensity, (lt.kc, lt.kl, lt.kq)
            elif isinstance(lt, DirectionalLight):
                d = -np.asarray(lt.direction, np.float64)
                color[k], ax0[k] = lt.irradiance, d / max(float(np.linalg.norm(d)), 1e-300)
            elif isinstance(lt, RectangleLight):
                pos[k], color[k] = lt.center, lt.radiance
                ax0[k], ax1[k] = lt.u_axis, lt.v_axis
            elif isinstance(lt, DiskLight):
                nrm = np.asarray(lt.normal, np.float64)
                pos[k], color[k], radius[k] = lt.center, lt.radiance, lt.radius
                ax0[k] = nrm / max(float(np.linalg.norm(nrm)), 1e-300)
            elif isinstance(lt, SphereLight):
                pos[k], color[k], radius[k] = lt.center, lt.radiance, lt.radius
            elif isinstance(lt, BoxVolumeLight):
                pos[k], color[k], ax0[k] = lt.center, lt.emission, lt.half_size
            elif isinstance(lt, SphereVolumeLight):
                pos[k], color[k], radius[k] = lt.center, lt.emission, lt.radius
            else:  # ambient
                color[k] = lt.radiance
        if not np.isfinite(np.concatenate([*arrays.values(), radius[:, None]], 1)).all():
            raise InvrenderError("a light has a non-finite number (position, colour, axis or "
                                 "radius)")
        self._set_if(prog, "u_num_lights", len(lights))
        if "u_light_type" in prog:
            prog["u_light_type"].write(kind.tobytes())
        for name, arr in (*arrays.items(), ("u_light_radius", radius)):
            if name in prog:
                prog[name].write(arr.astype(np.float32).tobytes())
        self._set_if(prog, "u_light_grid", grid_size(int(self.light_samples)))
        self._set_if(prog, "u_ambient_grid", grid_size(int(self.ambient_samples)))
        self._set_if(prog, "u_ambient_mode", AMBIENT_MODES.index(self.ambient))

    def draw(self, camera: Camera, lights: Sequence[Light],
             technique: str = "normal") -> None:
        """Draw one frame into the supersampled float framebuffer (no readback).

        Args:
            camera: any size; its intrinsics are rescaled to the viewer's size.
            lights: at most ``max_lights`` lights of :mod:`invrender.scene.lights`, any
                mix of types.
            technique: a key of :data:`TECHNIQUES`.
        """
        import moderngl

        prog = self.program(technique)
        cam = fit_camera(camera, self.width, self.height)
        near, far = _near_far(cam, self._center, self._radius)
        prog["u_world_to_clip"].write(cam.world_to_clip(near, far).T.astype("f4").tobytes())
        self._set_if(prog, "u_eye", tuple(float(x) for x in cam.position))
        self._set_lights(prog, lights)
        for name, tex in self._textures.items():
            tex.use(location=self._units[name])
        self.fbo.use()
        self.ctx.viewport = (0, 0, self.width * self.supersample, self.height * self.supersample)
        self.fbo.clear(*self.background, 0.0, depth=1.0)
        vao = self._vaos[get_technique(technique).name]
        if self.alpha_mode != "blend":
            self.ctx.enable_only(moderngl.DEPTH_TEST)  # no culling: back faces shade dark
            vao.render(moderngl.TRIANGLES, vertices=self._num_vertices)
            return
        # blend: a depth pre-pass keeps the nearest surface of each sample; it alone
        # is then composited over the background (premultiplied "over"). moderngl
        # applies a framebuffer's masks when it is bound: hence the use() calls.
        self.ctx.enable_only(moderngl.DEPTH_TEST)
        self.fbo.color_mask = (False, False, False, False)
        self.fbo.use()
        vao.render(moderngl.TRIANGLES, vertices=self._num_vertices)
        self.fbo.color_mask = (True, True, True, True)
        self.fbo.depth_mask = False
        self.fbo.use()
        self.ctx.depth_func = "<="
        self.ctx.enable_only(moderngl.DEPTH_TEST | moderngl.BLEND)
        self.ctx.blend_func = moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
        try:
            vao.render(moderngl.TRIANGLES, vertices=self._num_vertices)
        finally:
            self.fbo.color_mask = (True, True, True, True)
            self.fbo.depth_mask = True
            self.fbo.use()
            self.ctx.depth_func = "<"
            self.ctx.enable_only(moderngl.DEPTH_TEST)

    def _read_image(self) -> np.ndarray:
        """The framebuffer as ``[H·s, W·s, 4]`` float32, row 0 at the top: the one
        flip of the viewer (``glReadPixels`` starts at the bottom row)."""
        s = self.supersample
        data = self.fbo.read(components=4, dtype="f4", attachment=0)
        img = np.frombuffer(data, dtype=np.float32).reshape(self.height * s, self.width * s, 4)
        return img[::-1]

    def render_rgba(self, camera: Camera, lights: Sequence[Light],
                    technique: str = "normal") -> np.ndarray:
        """One frame as ``[H, W, 4]`` float32: linear radiance composited over the
        background, and alpha in [0, 1]: the mean over the ``s × s`` samples of
        coverage × the alpha map (coverage alone when opaque)."""
        t0 = time.perf_counter()
        self.draw(camera, lights, technique)
        self.ctx.finish()
        t1 = time.perf_counter()
        img = self._read_image()
        s = self.supersample
        if s > 1:
            img = img.reshape(self.height, s, self.width, s, 4).mean(axis=(1, 3))
        img = np.ascontiguousarray(img, dtype=np.float32)
        t2 = time.perf_counter()
        self.last_info = {"technique": technique, "width": self.width, "height": self.height,
                          "supersample": s, "lights": len(lights),
                          "light_types": sorted({getattr(lt, "type", "?") for lt in lights}),
                          "draw_ms": 1e3 * (t1 - t0), "frame_ms": 1e3 * (t2 - t0)}
        return img

    def render(self, camera: Camera, lights: Sequence[Light],
               technique: str = "normal") -> np.ndarray:
        """One frame as ``[H, W, 3]`` float32 linear radiance, row 0 at the top.

        Uncovered pixels are the background (0 by default).
        """
        return self.render_rgba(camera, lights, technique)[..., :3].copy()

    def time_frames(self, camera: Camera, lights: Sequence[Light], technique: str,
                    frames: int = 5) -> dict[str, float]:
        """Median ``draw_ms`` / ``frame_ms`` over ``frames`` renders (after one warm-up)."""
        self.render_rgba(camera, lights, technique)
        draw, frame = [], []
        for _ in range(max(1, frames)):
            self.render_rgba(camera, lights, technique)
            draw.append(self.last_info["draw_ms"])
            frame.append(self.last_info["frame_ms"])
        return {"draw_ms": statistics.median(draw), "frame_ms": statistics.median(frame),
                "frames": max(1, frames)}

    @property
    def device(self) -> str:
        """The GL renderer string (e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)``)."""
        return str(self.ctx.info.get("GL_RENDERER", "unknown"))

    # -- lifetime

    def release(self) -> None:
        """Free the GL objects (and the context if the viewer created it)."""
        for vao in getattr(self, "_vaos", {}).values():
            vao.release()
        for prog in getattr(self, "_programs", {}).values():
            prog.release()
        for tex in getattr(self, "_textures", {}).values():
            tex.release()
        for name in ("fbo", "_color", "_depth", "_vbo"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.release()
                setattr(self, name, None)
        self._vaos, self._programs, self._textures = {}, {}, {}
        if self._own_ctx and getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


# --------------------------------------------------------------------------- outputs


def screenshot(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Save a rendered ``[H, W, 3|4]`` linear image: ``.png`` as 8-bit sRGB (via
    :func:`invrender.io.write_png`), ``.exr`` as linear float32."""
    path = Path(path)
    rgb = np.asarray(image, dtype=np.float32)[..., :3]
    if path.suffix.lower() == ".png":
        write_png(path, rgb, srgb=True)
    elif path.suffix.lower() == ".exr":
        write_exr(path, rgb)
    else:
        raise InvrenderError(f"screenshot {path}: use a .png or .exr file name")
    return path


def has_relief(package: Package) -> bool:
    """Whether the package's height map displaces anything (a non-zero ``height_scale``
    and a height map that is not constant)."""
    h = package.maps.get("height")
    if h is None or package.height_scale == 0:
        return False
    return float(h.max() - h.min()) * abs(package.height_scale) > 0.0


def view_package(package_dir: str | os.PathLike, cameras: Camera | Sequence[Camera],
                 lights: Sequence[Light], out_dir: str | os.PathLike,
                 techniques: Sequence[str] = ("none", "normal", "parallax"),
                 width: int | None = None, height: int | None = None, supersample: int = 2,
                 backend: str | None = "egl", timing_frames: int = 3,
                 ambient: str = DEFAULT_AMBIENT, light_samples: int = DEFAULT_SAMPLES,
                 ambient_samples: int = DEFAULT_SAMPLES) -> dict[str, Path]:
    """Offscreen screenshots of a package, one per technique (and camera).

    Writes ``out_dir/<technique>.png`` (sRGB) and ``.exr`` (linear) — with several
    cameras ``<technique>_<k:03d>.*`` — and ``out_dir/view.json`` with the device,
    the size, the model, the alpha mode and light-map use (the package's defaults),
    the light types, the ambient mode and sample counts, and the median ms per frame
    of each technique.

    Args:
        package_dir: a directory written by :func:`invrender.export.export_package`.
        cameras: one camera or several; ``width``/``height`` default to the first's.
        lights: any lights of :mod:`invrender.scene.lights` (a dataset frame's).
        techniques: keys of :data:`TECHNIQUES`.
        ambient, light_samples, ambient_samples: as :class:`Viewer` (the default
            ``"environment"`` shades ambient light as the dataset's renderer does).
    Returns:
        ``{name: png path}`` for each image (name = the file stem), plus ``"info"`` →
        the ``view.json`` path.
    """
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if not cams:
        raise InvrenderError("view needs at least one camera: give the dataset or a camera")
    techs = [get_technique(t).name for t in techniques]
    if not techs:
        raise InvrenderError(f"no technique to view; choose from {', '.join(TECHNIQUES)}")
    package = load_package(package_dir)
    width = int(width or cams[0].width)
    height = int(height or cams[0].height)
    out = Path(out_dir)
    written: dict[str, Path] = {}
    info: dict[str, Any] = {"package": str(package_dir), "width": width, "height": height,
                            "supersample": supersample, "lights": len(lights),
                            "light_types": [getattr(lt, "type", "?") for lt in lights],
                            "ambient": ambient, "light_samples": light_samples,
                            "ambient_samples": ambient_samples,
                            "cameras": len(cams), "techniques": {}, "files": {}}
    with Viewer(package, width, height, backend=backend, supersample=supersample,
                max_lights=max(DEFAULT_MAX_LIGHTS, len(lights)), ambient=ambient,
                light_samples=light_samples, ambient_samples=ambient_samples) as viewer:
        info["device"] = viewer.device
        info.update(model=package.model, alpha_mode=viewer.alpha_mode,
                    lightmap=viewer.use_lightmap)
        flat = not has_relief(package)
        for tech in techs:
            drawn = tech
            if flat and get_technique(tech).needs_height:
                # nothing to displace: the same image as normal mapping, without the
                # height-field march
                drawn = "normal"
                info.setdefault("skipped", {})[tech] = (
                    "flat height map (or height_scale 0): drawn with normal mapping")
            for k, cam in enumerate(cams):
                name = tech if len(cams) == 1 else f"{tech}_{k:03d}"
                image = viewer.render(cam, lights, drawn)
                written[name] = screenshot(out / f"{name}.png", image)
                screenshot(out / f"{name}.exr", image)
                info["files"][name] = {"png": f"{name}.png", "exr": f"{name}.exr"}
            info["techniques"][tech] = viewer.time_frames(cams[0], lights, drawn,
                                                          timing_frames)
    info["ms_per_frame"] = {t: v["frame_ms"] for t, v in info["techniques"].items()}
    write_json(out / "view.json", info)
    written["info"] = out / "view.json"
    return written


# --------------------------------------------------------------------------- window


def run_window(package_dir: str | os.PathLike, camera: Camera, lights: Sequence[Light],
               technique: str = "normal", width: int | None = None, height: int | None = None,
               supersample: int = 2, max_frames: int | None = None,
               screenshot_path: str | os.PathLike | None = None,
               ambient: str = DEFAULT_AMBIENT, light_samples: int = DEFAULT_SAMPLES,
               ambient_samples: int = DEFAULT_SAMPLES) -> dict[str, Any]:
    """An interactive window (GLFW): orbit the camera around the mesh's centre, starting
    from ``camera``'s position (the view is re-aimed at the centre).

    Keys: arrows orbit, ``+``/``-`` zoom, ``1``… switch technique (in
    :data:`TECHNIQUES` order), ``S`` saves ``screenshot_path``, ``Esc`` quits. The
    title shows ms per frame.

    Args:
        max_frames: stop after this many frames (``None``: until closed).
        screenshot_path: where ``S`` (and the last frame) is saved as the sRGB PNG
            shown on screen.
        ambient, light_samples, ambient_samples: as :class:`Viewer`.

    Returns:
        ``{"frames": n, "ms_per_frame": mean, "technique": last technique}``.
    Raises:
        InvrenderError: no display (``DISPLAY``/``WAYLAND_DISPLAY`` unset), or no
            ``glfw`` module, or no window could be opened.
    """
    if not has_display():
        raise InvrenderError("no display (DISPLAY and WAYLAND_DISPLAY are unset): use offscreen "
                             "screenshots instead (`invrender view` / view_package)")
    get_technique(technique)
    try:
        import glfw
    except ImportError:
        raise InvrenderError("the interactive viewer needs GLFW: `pip install glfw` (or use "
                             "offscreen screenshots with `invrender view`)") from None
    import moderngl

    package = load_package(package_dir)
    width = int(width or camera.width)
    height = int(height or camera.height)
    if not glfw.init():
        raise InvrenderError("GLFW could not initialise the display; use offscreen screenshots "
                             "(`invrender view`)")
    try:
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.RESIZABLE, False)
        window = glfw.create_window(width, height, "invrender", None, None)
        if not window:
            raise InvrenderError("could not open an OpenGL 3.3 window; use offscreen "
                                 "screenshots (`invrender view`)")
        glfw.make_context_current(window)
        glfw.swap_interval(1)
        ctx = moderngl.create_context(require=GL_REQUIRE)
        fb_w, fb_h = glfw.get_framebuffer_size(window)
        viewer = Viewer(package, fb_w, fb_h, ctx=ctx, supersample=supersample,
                        max_lights=max(DEFAULT_MAX_LIGHTS, len(lights)), ambient=ambient,
                        light_samples=light_samples, ambient_samples=ambient_samples)
        vs, _ = assemble_shader("present.vert.glsl")
        fs, _ = assemble_shader("present.frag.glsl")
        present = ctx.program(vertex_shader=vs, fragment_shader=fs)
        present["u_image"].value = 0
        present["u_supersample"].value = viewer.supersample
        quad = ctx.vertex_array(present, [])

        names = list(TECHNIQUES)
        state = {"technique": technique}
        target = viewer._center
        offset = camera.position - target
        radius = float(np.linalg.norm(offset)) or 1.0
        azimuth = math.atan2(offset[0], offset[2])
        elevation = math.asin(float(np.clip(offset[1] / radius, -1.0, 1.0)))
        frames, total_ms = 0, 0.0
        while not glfw.window_should_close(window):
            glfw.poll_events()
            if glfw.get_key(window, glfw.KEY_ESCAPE) == glfw.PRESS:
                break
            step = 0.03
            azimuth += step * ((glfw.get_key(window, glfw.KEY_RIGHT) == glfw.PRESS)
                               - (glfw.get_key(window, glfw.KEY_LEFT) == glfw.PRESS))
            elevation += step * ((glfw.get_key(window, glfw.KEY_UP) == glfw.PRESS)
                                 - (glfw.get_key(window, glfw.KEY_DOWN) == glfw.PRESS))
            elevation = float(np.clip(elevation, -1.5, 1.5))
            radius *= 1.0 + 0.02 * ((glfw.get_key(window, glfw.KEY_MINUS) == glfw.PRESS)
                                    - (glfw.get_key(window, glfw.KEY_EQUAL) == glfw.PRESS))
            for i, name in enumerate(names[:9]):
                if glfw.get_key(window, glfw.KEY_1 + i) == glfw.PRESS:
                    state["technique"] = name
            eye = target + radius * np.array([math.cos(elevation) * math.sin(azimuth),
                                              math.sin(elevation),
                                              math.cos(elevation) * math.cos(azimuth)])
            cam = Camera(look_at(eye, target), camera.width, camera.height, camera.fl_x,
                         camera.fl_y, camera.cx, camera.cy)
            t0 = time.perf_counter()
            viewer.draw(cam, lights, state["technique"])
            ctx.screen.use()
            ctx.viewport = (0, 0, fb_w, fb_h)
            ctx.disable(moderngl.DEPTH_TEST)
            viewer._color.use(location=0)
            quad.render(moderngl.TRIANGLES, vertices=3)
            ctx.finish()
            ms = 1e3 * (time.perf_counter() - t0)
            frames += 1
            total_ms += ms
            glfw.set_window_title(window, f"invrender — {state['technique']} — {ms:.1f} ms")
            last = max_frames is not None and frames >= max_frames
            if screenshot_path is not None and (
                    last or glfw.get_key(window, glfw.KEY_S) == glfw.PRESS):
                shown = np.frombuffer(ctx.screen.read(viewport=(0, 0, fb_w, fb_h),
                                                      components=3), dtype=np.uint8)
                shown = shown.reshape(fb_h, fb_w, 3)[::-1]  # the screen's bottom row first
                write_png(screenshot_path, shown / 255.0, srgb=False)
            glfw.swap_buffers(window)
            if last:
                break
        quad.release()
        present.release()
        viewer.release()
        glfw.destroy_window(window)
        return {"frames": frames, "ms_per_frame": total_ms / max(frames, 1),
                "technique": state["technique"]}
    finally:
        glfw.terminate()
