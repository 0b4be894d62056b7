"""The viewer's GLSL: shader assembly, the glue generated from each model's
:class:`~invrender.shading.models.ModelSpec`, and the packed light array.

Nothing here needs an OpenGL context (or moderngl): the sources can be assembled and
inspected anywhere.

Shading models come from their one registry, :data:`invrender.shading.models.MODELS`:
a model is viewable when its spec has a :class:`~invrender.shading.models.GlslFunction`
(``spec.glsl``), called as ``function(n, l, v, <parameters in ParamSpec order>,
<constants in ModelSpec order>[, vec3 tangent])``. ``#include <brdf>`` in
``mesh.frag.glsl`` becomes the function's file (``shaders/<glsl.file>``, if any) and
then its generated ``glsl.source``; ``#include <model>`` becomes :func:`model_glsl`: one
sampler ``u_map_<param>`` per parameter map, one ``uniform float u_c_<constant>`` per
constant, ``struct Params``, ``read_params(uv, frame)``, ``brdf(n, l, v, params)`` and
``diffuse_reflectance(params)``, so that a package's maps are bound by name.

Mapping techniques come from :data:`invrender.mapping.techniques.TECHNIQUES`: each names
a file defining ``Surface technique(Frame f, vec3 v)``, spliced in at
``#include <technique>``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

import numpy as np

from invrender.errors import InvrenderError, first_line
from invrender.mapping.techniques import Technique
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
from invrender.shading.models import MODELS, ModelSpec, get_model

# VIEWER_MODELS is served by the module's __getattr__ (it follows the model registry)
__all__ = ["GL_REQUIRE", "LIGHT_CODES", "AMBIENT_CODES", "ALPHA_CODES", "viewer_models",  # noqa: F822
           "viewer_spec", "model_glsl", "gauss_legendre_glsl", "shader_source",
           "assemble_shader", "pack_lights", "VIEWER_MODELS", "create_gl_context"]

GL_REQUIRE = 330
#: The shader's light type codes (``LIGHT_*`` in ``shaders/lights.glsl``).
LIGHT_CODES: dict[str, int] = {name: k for k, name in enumerate(LIGHT_TYPES)}
#: ``u_ambient_mode`` of ``shaders/lights.glsl`` per ``RenderSettings.ambient``.
AMBIENT_CODES: dict[str, int] = {"classic": 0, "environment": 1}
#: ``ALPHA_MODE`` of ``shaders/mesh.frag.glsl`` per ``AlphaSettings.mode``.
ALPHA_CODES: dict[str, int] = {"opaque": 0, "test": 1, "blend": 2}
_LIGHT_CLASSES: dict[str, type] = {
    "point": PointLight, "directional": DirectionalLight, "rectangle": RectangleLight,
    "disk": DiskLight, "sphere": SphereLight, "box_volume": BoxVolumeLight,
    "sphere_volume": SphereVolumeLight, "ambient": AmbientLight}


# --------------------------------------------------------------------------- models


def viewer_models() -> tuple[str, ...]:
    """Names of the registered models whose ``ModelSpec`` has a GLSL function (now:
    a model registered later is included)."""
    return tuple(name for name, spec in MODELS.items() if spec.glsl is not None)


def __getattr__(name: str) -> Any:
    # VIEWER_MODELS is computed on access, so that it follows the registry
    if name == "VIEWER_MODELS":
        return viewer_models()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def viewer_spec(model: str) -> ModelSpec:
    """The ``ModelSpec`` of ``model`` if the viewer can shade it.

    Raises:
        InvrenderError: unknown model, or one without a GLSL function.
    """
    spec = get_model(model)
    if spec.glsl is None:
        raise InvrenderError(f"model {model!r} has no GLSL function (ModelSpec.glsl), so the "
                             f"viewer cannot shade it; it shades {', '.join(viewer_models())}")
    return spec


def glsl_type(channels: int) -> str:
    if channels == 3:
        return "vec3"
    if channels == 1:
        return "float"
    raise ValueError(f"GLSL parameters have 1 or 3 channels, not {channels}")


def _read_params_glsl(spec: ModelSpec, constants: Mapping[str, float] | None) -> list[str]:
    lines = [f"uniform sampler2D u_map_{p.name};  // {p.channels} channel(s), "
             f"[{p.lo:g}, {p.hi:g}]" for p in spec.params]
    if constants is None:
        lines += [f"uniform float u_c_{c};" for c in spec.constants]
    else:  # compiled in: branches on them (k_s != 0) fold away
        lines += [f"const float u_c_{c} = {float(constants[c]):.9e};" for c in spec.constants]
    lines.append("struct Params {")
    lines += [f"    {glsl_type(p.channels)} {p.name};" for p in spec.params]
    lines.append("    vec3 tangent;  // T of the frame (dp/du orthogonal to the normal)")
    lines.append("};")
    lines.append("Params read_params(vec2 uv, Frame f) {")
    lines.append("    Params p;")
    for prm in spec.params:
        swz = "rgb" if prm.channels == 3 else "r"
        lines.append(f"    p.{prm.name} = map_texture(u_map_{prm.name}, uv).{swz};")
    lines += ["    p.tangent = f.T;", "    return p;", "}"]
    return lines


def model_glsl(model: str, constants: Mapping[str, float] | None = None) -> str:
    """The GLSL block generated from ``model``'s ``ModelSpec``: the parameter samplers
    ``u_map_<param>``, the constants ``u_c_<constant>`` (uniforms, or with ``constants``
    compile-time ``const`` values, so that the compiler removes what they switch off),
    ``struct Params``, ``Params read_params(vec2 uv, Frame f)``,
    ``vec3 brdf(n, l, v, Params)`` and ``vec3 diffuse_reflectance(Params)`` (the
    ``diffuse_param`` map, 0 without one)."""
    spec = viewer_spec(model)
    assert spec.glsl is not None
    lines = [f"// generated from ModelSpec {model!r} (invrender.viewer.glsl.model_glsl)"]
    lines += _read_params_glsl(spec, constants)
    args = ["n", "l", "v"] + [f"p.{prm.name}" for prm in spec.params]
    args += [f"u_c_{c}" for c in spec.constants]
    if spec.needs_tangent:
        args.append("p.tangent")
    lines.append("vec3 brdf(vec3 n, vec3 l, vec3 v, Params p) {")
    lines.append(f"    return {spec.glsl.function}({', '.join(args)});")
    lines.append("}")
    d = next((prm for prm in spec.params if prm.name == spec.diffuse_param), None)
    rho = "vec3(0.0)" if d is None else (f"p.{d.name}" if d.channels == 3 else
                                         f"vec3(p.{d.name})")
    lines.append(f"vec3 diffuse_reflectance(Params p) {{ return {rho}; }}")
    return "\n".join(lines) + "\n"


def _brdf_glsl(model: str) -> str:
    """The ``<brdf>`` block: the model's shader file, then its generated source."""
    spec = viewer_spec(model)
    assert spec.glsl is not None
    head = f'#include "{spec.glsl.file}"\n' if spec.glsl.file else ""
    return head + spec.glsl.source + "\n"


def gauss_legendre_glsl() -> str:
    """GLSL constants of the Gaussian distribution's quadrature, from
    :mod:`invrender.shading.terms` (the same nodes and weights)."""
    from invrender.shading import terms

    def arr(xs: Sequence[float]) -> str:
        return ", ".join(f"{x:.9e}" for x in xs)

    n = len(terms.GL_NODES)
    return (f"const int GL_N = {n};\n"
            f"const float GL_NODES[{n}] = float[{n}]({arr(terms.GL_NODES)});\n"
            f"const float GL_WEIGHTS[{n}] = float[{n}]({arr(terms.GL_WEIGHTS)});\n"
            f"const float GAUSSIAN_CUTOFF = {terms.GAUSSIAN_CUTOFF:.9e};\n")


# --------------------------------------------------------------------------- assembly


_INCLUDE = re.compile(r'^\s*#include\s+(?:"([^"]+)"|<([^>]+)>)\s*$')


def shader_source(name: str) -> str:
    """The text of ``shaders/<name>`` (package data)."""
    res = resources.files("invrender.viewer").joinpath("shaders", name)
    if not res.is_file():
        raise FileNotFoundError(f"viewer shader {name!r} is missing from invrender/viewer/shaders")
    return res.read_text()


def assemble_shader(name: str, technique: Technique | None = None,
                    defines: Mapping[str, Any] | None = None, model: str | None = None,
                    version: int = GL_REQUIRE,
                    constants: Mapping[str, float] | None = None) -> tuple[str, list[str]]:
    """Resolve ``#include "file.glsl"`` (each file once) and the generated blocks:
    ``#include <technique>`` (``technique.shader``), ``<brdf>`` (the model's GLSL file
    and source), ``<model>`` (:func:`model_glsl`, with the model's ``constants``
    compiled in when given) and ``<gauss_legendre>``.

    Returns:
        ``(source, files)``: the GLSL source (``#version <version> core``, default 330;
        the tessellation stages need 400) with a ``#line 1 k`` before the text
        of ``files[k]`` (generated blocks appear as ``<name>``), so compiler messages
        name ``k:line``.
    """
    blocks: dict[str, str] = {"gauss_legendre": "<gauss_legendre>"}
    generated: dict[str, str] = {"<gauss_legendre>": gauss_legendre_glsl()}
    if technique is not None:
        blocks["technique"] = technique.shader
    if model is not None:
        blocks.update(brdf="<brdf>", model="<model>")
        generated.update({"<brdf>": _brdf_glsl(model), "<model>": model_glsl(model, constants)})
    files: list[str] = []

    def expand(fname: str) -> str:
        if fname in files:
            return ""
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

    header = [f"#version {int(version)} core"]
    header += [f"#define {k} {v}" for k, v in (defines or {}).items()]
    return "\n".join(header) + "\n" + expand(name) + "\n", files


# --------------------------------------------------------------------------- lights


def _unit(x: Sequence[float]) -> np.ndarray:
    a = np.asarray(x, np.float64)
    return a / max(float(np.linalg.norm(a)), 1e-300)


def _pack_one(lt: Light, k: int, arrays: dict[str, np.ndarray]) -> None:
    """Write light ``k``'s row of the packed arrays (layout in ``shaders/lights.glsl``)."""
    pos, color = arrays["u_light_position"], arrays["u_light_color"]
    ax0, ax1, radius = arrays["u_light_axis0"], arrays["u_light_axis1"], arrays["u_light_radius"]
    if isinstance(lt, PointLight):
        pos[k], color[k], ax0[k] = lt.position, lt.intensity, (lt.kc, lt.kl, lt.kq)
    elif isinstance(lt, DirectionalLight):
        color[k], ax0[k] = lt.irradiance, _unit(-np.asarray(lt.direction, np.float64))
    elif isinstance(lt, RectangleLight):
        pos[k], color[k], ax0[k], ax1[k] = lt.center, lt.radiance, lt.u_axis, lt.v_axis
    elif isinstance(lt, DiskLight):
        pos[k], color[k], radius[k], ax0[k] = lt.center, lt.radiance, lt.radius, \
            _unit(lt.normal)
    elif isinstance(lt, SphereLight):
        pos[k], color[k], radius[k] = lt.center, lt.radiance, lt.radius
    elif isinstance(lt, BoxVolumeLight):
        pos[k], color[k], ax0[k] = lt.center, lt.emission, lt.half_size
    elif isinstance(lt, SphereVolumeLight):
        pos[k], color[k], radius[k] = lt.center, lt.emission, lt.radius
    else:  # ambient
        color[k] = lt.radiance


def pack_lights(lights: Sequence[Light], max_lights: int) -> dict[str, np.ndarray]:
    """The uniform arrays of ``shaders/lights.glsl`` for ``lights``.

    Returns:
        ``{"u_light_type": int32 [M], "u_light_position" | "u_light_color" |
        "u_light_axis0" | "u_light_axis1": float32 [M, 3], "u_light_radius": float32
        [M]}`` with ``M = max_lights`` (unused rows are zero).
    Raises:
        InvrenderError: too many lights, an object that is not a light of
            :mod:`invrender.scene.lights`, or a non-finite number.
    """
    lights = list(lights)
    if len(lights) > max_lights:
        raise InvrenderError(f"{len(lights)} lights, but the viewer was built for at most "
                             f"{max_lights}: pass max_lights={len(lights)}")
    arrays = {name: np.zeros((max_lights, 3), np.float64) for name in
              ("u_light_position", "u_light_color", "u_light_axis0", "u_light_axis1")}
    arrays["u_light_radius"] = np.zeros(max_lights, np.float64)
    kind = np.zeros(max_lights, np.int32)
    for k, lt in enumerate(lights):
        name = getattr(lt, "type", None)
        if name not in _LIGHT_CLASSES or not isinstance(lt, _LIGHT_CLASSES[name]):
            raise InvrenderError(f"light {k} is a {type(lt).__name__} object; the viewer "
                                 f"shades lights of invrender.scene.lights "
                                 f"({', '.join(LIGHT_TYPES)})")
        kind[k] = LIGHT_CODES[name]
        _pack_one(lt, k, arrays)
    if not all(np.isfinite(a).all() for a in arrays.values()):
        raise InvrenderError("a light has a non-finite number (position, colour, axis or "
                             "radius)")
    out = {name: a.astype(np.float32) for name, a in arrays.items()}
    out["u_light_type"] = kind
    return out


def create_gl_context(backend: str | None = "egl") -> Any:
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
        msg = first_line(e)
        raise InvrenderError(
            f"cannot create an OpenGL {GL_REQUIRE // 100}.{GL_REQUIRE // 10 % 10} context "
            f"(backend={backend!r}: {msg}); install Mesa's EGL/GL drivers (Debian: libegl1 "
            "libgl1-mesa-dri) or pick another backend") from None
