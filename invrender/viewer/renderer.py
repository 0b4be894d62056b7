"""The moderngl renderer of a package: :class:`Viewer`.

Orientation, once (DESIGN.md):

- Textures: the map arrays are uploaded row 0 first, and OpenGL puts the first row
  of data at ``t = 0``. Our ``v = 0`` is row 0 as well, so GL's ``(s, t)`` *is* our
  ``(u, v)``: no uv or texture flip exists anywhere in the viewer (see
  :func:`invrender.viewer.textures.upload_map`, the one place that decides it).
- Images: ``glReadPixels`` returns the bottom row first; :meth:`Viewer._read_image`
  flips it once so that row 0 is the top of the image (NDC ``y = +1``), as in the
  PyTorch renderer (:func:`invrender.render.image.render`). This is the only flip.

Every setting comes from the objects the PyTorch side reads
(:class:`~invrender.shading.settings.RenderSettings`,
:class:`~invrender.shading.settings.AlphaSettings`), with the same defaults:

- ``supersample``: each frame is drawn at ``s ×`` the size into an RGBA32F framebuffer
  and box-downsampled.
- ``light_samples`` / ``ambient_samples`` / ``ambient``: uniforms of
  ``shaders/lights.glsl`` (the sample sets of
  :func:`invrender.shading.lights.gather_incident`, point for point, with its one
  horizon rule); ``ambient="environment"`` integrates a uniform environment over
  cosine-weighted directions about the interpolated normal, ``"classic"`` adds
  ``L_a · ρ_d``.
- ``background``: linear RGB behind the mesh (and behind transparent texels).
- ``texture``: the GL sampler state of every map (parameters, normal, height, alpha,
  light map): ``mip="linear"`` → mipmaps and ``GL_LINEAR_MIPMAP_LINEAR``,
  ``"nearest"`` → ``GL_LINEAR_MIPMAP_NEAREST``, ``"none"`` → ``GL_LINEAR`` (bilinear
  only, anisotropy 1 as on the PyTorch side); ``max_anisotropy`` →
  ``GL_TEXTURE_MAX_ANISOTROPY``; ``wrap`` → ``GL_REPEAT`` / ``GL_MIRRORED_REPEAT`` /
  ``GL_CLAMP_TO_EDGE`` / ``GL_CLAMP_TO_BORDER`` (border colour 0, as
  :func:`invrender.ops.texture.sample`). GL's anisotropic filter is its own
  (llvmpipe: an EWA filter), so pixel-exact comparisons of minified views use
  ``mip="none"``.
- ``shadows``: shadow maps (:mod:`invrender.viewer.shadows`, ``shaders/shadows.glsl``)
  by the PyTorch side's rule: ``"off"`` none, ``"on"`` always, ``"auto"`` where
  :func:`~invrender.render.visibility.can_self_shadow` holds. One map per light of
  ``shadow_map_size²`` texels per face is drawn before each frame (its time is part of
  ``draw_ms``), and multiplies the light on top of the horizon rule; ambient light is
  not occluded (the PyTorch side and Mitsuba occlude it).

Alpha and light maps (conventions in :mod:`invrender.export.package`):

- ``alpha.mode == "test"``: fragments with ``α < alpha.cutoff`` are discarded (the
  background shows), the rest are opaque.
- ``alpha.mode == "blend"``: the fragment shader writes premultiplied colour
  ``(α·L, α)`` and the framebuffer blends with ``glBlendFunc(ONE,
  ONE_MINUS_SRC_ALPHA)`` over the cleared background ``(background, 0)``: straight
  alpha composited "over", ``α·L + (1 − α)·background``. A depth pre-pass first keeps
  only the nearest surface of each sample, which then blends over the background — as
  :func:`invrender.render.image.render` does. Surfaces behind a transparent one are
  therefore *not* seen through it (that needs sorting or order-independent
  transparency, which this renderer does not do).
- light map: ``L += ρ_d(uv) · lightmap(uv)`` (the model's ``diffuse_param`` map),
  added to the direct light, read at the technique's uv.

The lights are uploaded as one packed uniform array of ``max_lights`` entries
(:func:`~invrender.viewer.glsl.pack_lights`) and shaded in one loop, so any mix of types
costs no recompile; the shadow maps of any mix share one texture array (a technique has
two programs: with and without the shadow lookups, ``#define SHADOWS``). Parallax reads
the surface metric per fragment: each vertex carries
:func:`invrender.mapping.metric.vertex_uv_metric`.

Mapping techniques (:data:`~invrender.mapping.techniques.TECHNIQUES`): the marching ones
(steep, pom, relief, relief_shadow; ``shaders/relief.glsl``) read ``settings.relief``
as uniforms each frame and light the hit where the eye ray meets the relief; where
``settings.relief.silhouettes`` asks they draw the relief layer's top shell first
(``u_shell``, :mod:`invrender.mapping.silhouette`), then the mesh behind it;
``relief_shadow`` compiles with ``#define RELIEF_SHADOW 1`` (its self-shadow dims every
light sample); displacement draws displaced geometry (:mod:`invrender.viewer.displacement`:
tessellation shaders, or the same subdivision on the CPU). A technique that needs the
height is drawn as ``normal`` where there is no relief
(:func:`~invrender.viewer.displacement.has_relief`, by
:func:`~invrender.mapping.techniques.resolve_technique`); ``last_info["drawn"]`` says
which was drawn.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from invrender.errors import InvrenderError
from invrender.export.package import Package
from invrender.mapping.techniques import (
    TECHNIQUES,
    SurfaceMapping,
    Technique,
    get_technique,
    resolve_technique,
)
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.shading.settings import AlphaSettings, RenderSettings, grid_size
from invrender.viewer.displacement import (
    TESSELLATION_GL,
    VERTEX_LAYOUT,
    Geometry,
    height_range,
    relief_extent,
    tessellation_stages,
)
from invrender.viewer.glsl import (
    ALPHA_CODES,
    AMBIENT_CODES,
    GL_REQUIRE,
    assemble_shader,
    create_gl_context,
    pack_lights,
    viewer_spec,
)
from invrender.viewer.layers import Shell, draw_surface
from invrender.viewer.shadows import (
    DEFAULT_SHADOW_MAP_SIZE,
    ShadowMaps,
    ShadowUniforms,
)
from invrender.viewer.textures import apply_filter, upload_maps

__all__ = ["Viewer", "create_gl_context", "fit_camera", "DEFAULT_MAX_LIGHTS"]

DEFAULT_MAX_LIGHTS = 8

_GEOMETRY_SAMPLERS = ("height", "normal", "alpha", "lightmap")


def fit_camera(camera: Camera, width: int, height: int) -> Camera:
    """``camera`` with its intrinsics rescaled to a ``width × height`` image."""
    if (camera.width, camera.height) == (width, height):
        return camera
    sx, sy = width / camera.width, height / camera.height
    return Camera(np.asarray(camera.camera_to_world, dtype=np.float64), int(width), int(height),
                  camera.fl_x * sx, camera.fl_y * sy, camera.cx * sx, camera.cy * sy)


class Viewer:
    """Render a :class:`~invrender.export.package.Package` with moderngl (see the module
    docstring for what each setting does).

    The mesh is uploaded once, unindexed (positions, normals, tangents with ``w``, uv,
    the face normal and the surface metric per vertex), and every map of the package as
    a float texture (RGBA32F / R32F) or its BC1 / BC5 chain (``compressed_textures``).

    Args:
        package: the loaded package (any model whose ``ModelSpec`` has a GLSL function;
            constants from its material).
        width, height: output image size in pixels.
        settings: sampling, ambient convention, background and texture filter (default
            :class:`RenderSettings`, the PyTorch renderer's defaults). May be replaced
            between frames (``viewer.settings = replace(viewer.settings, ...)``).
        alpha: how the alpha map applies; None: the package's (``"opaque"`` without an
            alpha map).
        lightmap: add the package's light map; None: when it has one.
        ctx: an existing moderngl context to use (not released by :meth:`release`);
            None: a new offscreen EGL context (:func:`create_gl_context`).
        max_lights: size of the shader's packed light array (lights of any type).
        shadow_map_size: texels on a side of each shadow map (a cube face or a
            directional light's map), used where ``settings.shadows`` asks for shadows.
        compressed_textures: upload the package's BC1 / BC5 mip chains where it has them
            and the driver decodes them (:func:`~invrender.viewer.textures.upload_maps`;
            :attr:`texture_formats` and ``last_info["textures"]`` say what was used).

    ``parallax_bias`` (the lecture notes' ``b`` in ``h_n = s·h − b``; starts at the
    package's ``height_bias``, 0 in most: the mesh is the ``height = 0`` surface) is a
    uniform and may be set between frames; :attr:`tessellation` picks displacement's
    path; ``bake_constants`` (True) compiles the material's constants into the programs,
    so what they switch off (a lobe at ``k_s = 0``) is not in them (False: uniforms).
    ``last_info`` holds the latest frame's timings (``draw_ms``: the shadow pass, the draw
    and ``glFinish``; ``frame_ms``: also readback and downsampling; ``shadow_ms``: the
    shadow pass alone, a GL time query), its ``shadows`` (:attr:`shadow_description`),
    ``shadow_maps`` (lights with a map), ``drawn`` (:meth:`drawn_technique`) and
    ``displacement`` (``"tessellation"`` / ``"cpu subdivision"``; None for the others).
    """

    def __init__(self, package: Package, width: int, height: int,
                 settings: RenderSettings | None = None, alpha: AlphaSettings | None = None,
                 lightmap: bool | None = None, *, ctx: Any = None,
                 max_lights: int = DEFAULT_MAX_LIGHTS, compressed_textures: bool = True) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be >= 1, got {width}x{height}")
        if int(max_lights) < 1:
            raise ValueError(f"max_lights must be >= 1, got {max_lights}")
        self._shadow_map_size = DEFAULT_SHADOW_MAP_SIZE
        self._shadow_maps: ShadowMaps | None = None
        self._shadow_timer: Any = None  # GL time query of the shadow pass
        self._shadow_count = 0
        self.spec = viewer_spec(package.model)
        SurfaceMapping("normal", package.height_scale)  # a finite height_scale >= 0
        self._heights = height_range(package)
        self.alpha = self._resolve_alpha(package, alpha)
        self.use_lightmap = self._resolve_lightmap(package, lightmap)
        self.package = package
        self.width, self.height = int(width), int(height)
        self.max_lights = int(max_lights)
        self.parallax_bias = float(package.height_bias)
        self.constants, self.bake_constants = dict(package.constants), True
        self._settings = self._check_settings(settings)
        # texture units: geometry, alpha, light map, then the model's parameters
        self._units = {name: k for k, name in enumerate(_GEOMETRY_SAMPLERS)}
        self._units.update({p.name: len(_GEOMETRY_SAMPLERS) + k
                            for k, p in enumerate(self.spec.params)})
        self._shadow_unit = len(self._units)
        self._chart_unit = self._shadow_unit + 1
        self._own_ctx = ctx is None
        self.ctx = create_gl_context("egl") if ctx is None else ctx
        # keyed by (technique, shadows drawn, geometry path): one each, whatever the lights
        self._programs: dict[tuple[str, bool, str], Any] = {}
        self._textures: dict[str, Any] = {}
        self._mipmapped: set[str] = set()
        self.texture_formats: dict[str, str] = {}  # map → "float" or its BC format
        self.compressed_note: str | None = None  # why a compressed map fell back
        self.last_info: dict[str, Any] = {}
        try:
            self._geometry = Geometry(self.ctx, package)
            self._shell = Shell(self.ctx, package.mesh,
                                tuple(int(x) for x in package.maps["height"].shape[:2]))
            self._textures, self.texture_formats, self.compressed_note = upload_maps(
                self.ctx, package, self._units, compressed_textures)
            self._mipmapped = {k for k, f in self.texture_formats.items() if f != "float"}
            self._apply_texture_filter()
            self._make_framebuffer()
        except BaseException:
            self.release()
            raise

    # -- settings

    @staticmethod
    def _check_settings(settings: RenderSettings | None) -> RenderSettings:
        settings = RenderSettings() if settings is None else settings
        if not isinstance(settings, RenderSettings):
            raise TypeError(f"settings must be a RenderSettings, got {type(settings).__name__}")
        return settings

    @staticmethod
    def _resolve_alpha(package: Package, alpha: AlphaSettings | None) -> AlphaSettings:
        alpha = package.alpha_settings if alpha is None else alpha
        if not isinstance(alpha, AlphaSettings):
            raise TypeError(f"alpha must be an AlphaSettings, got {type(alpha).__name__}")
        if alpha.mode != "opaque" and package.alpha is None:
            raise InvrenderError(f"alpha mode {alpha.mode!r} needs an alpha map, and the "
                                 "package has none: export one (maps['alpha'])")
        return alpha

    @staticmethod
    def _resolve_lightmap(package: Package, lightmap: bool | None) -> bool:
        use = package.lightmap is not None if lightmap is None else bool(lightmap)
        if use and package.lightmap is None:
            raise InvrenderError("lightmap=True, but the package has no light map: export one "
                                 "(maps['lightmap'])")
        return use

    @property
    def settings(self) -> RenderSettings:
        """The :class:`RenderSettings` of the next frame."""
        return self._settings

    @settings.setter
    def settings(self, value: RenderSettings) -> None:
        old, self._settings = self._settings, self._check_settings(value)
        if value.texture != old.texture:
            self._apply_texture_filter()
        if value.supersample != old.supersample:
            self._release_framebuffer()
            self._make_framebuffer()

    @property
    def supersample(self) -> int:
        return self._settings.supersample

    @property
    def shadows_enabled(self) -> bool:
        """Whether a frame of the mesh itself draws shadow maps (:meth:`shadows_for`)."""
        return self.shadows_for(TECHNIQUES["normal"])

    def shadows_for(self, tech: Technique, bias: float | None = None) -> bool:
        """Whether a frame of ``tech`` draws shadow maps: under ``"auto"``, where the
        geometry it draws can shadow itself (displacement: its displaced mesh, with
        ``bias``, default :attr:`parallax_bias`)."""
        if self._settings.shadows != "auto":
            return self._settings.shadows == "on"
        return self._geometry.can_shadow(self.drawn_technique(tech.name), self.parallax_bias
                                         if bias is None else bias, self._settings)

    @property
    def shadow_description(self) -> str:
        """``"shadow maps (N px)"`` or ``"off"`` (what ``view.json`` records)."""
        return self._shadows_text(TECHNIQUES["normal"])

    def _shadows_text(self, tech: Technique) -> str:
        return f"shadow maps ({self.shadow_map_size} px)" if self.shadows_for(tech) else "off"

    @property
    def tessellation(self) -> bool:
        """Whether displacement is drawn by tessellation shaders (default: where the
        context has OpenGL 4.0) or by uploading the CPU subdivision; settable
        (:class:`~invrender.viewer.displacement.Geometry`)."""
        return self._geometry.tessellation

    @tessellation.setter
    def tessellation(self, value: bool) -> None:
        self._geometry.tessellation = value

    def drawn_technique(self, technique: str) -> Technique:
        """The technique drawn for ``technique``: ``normal`` where it needs the height
        and there is no relief (:func:`~invrender.viewer.displacement.has_relief` with
        the current ``parallax_bias``; exactly the same image)."""
        relief = relief_extent(self._heights, self.package.height_scale, self.parallax_bias)
        return resolve_technique(technique, relief > 0, self.package.height_scale)

    # -- resources

    def _apply_texture_filter(self) -> None:
        for name, tex in self._textures.items():
            if apply_filter(tex, self._settings.texture, name in self._mipmapped, name == "height"):
                self._mipmapped.add(name)

    def _make_framebuffer(self) -> None:
        import moderngl

        s = self.supersample
        size = (self.width * s, self.height * s)
        self._color = self.ctx.texture(size, 4, dtype="f4")  # RGBA32F: linear radiance
        self._color.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._depth = self.ctx.depth_renderbuffer(size)
        self.fbo = self.ctx.framebuffer(color_attachments=[self._color],
                                        depth_attachment=self._depth)

    def _release_framebuffer(self) -> None:
        for name in ("fbo", "_color", "_depth"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.release()
                setattr(self, name, None)

    def program(self, technique: str) -> Any:
        """The compiled program of ``technique`` under the current settings (compiled on
        first use; with the shadow lookups where :meth:`shadows_for`; displacement's
        with tessellation stages where :attr:`tessellation`)."""
        tech = get_technique(technique)
        key = (tech.name, self.shadows_for(tech), self._geometry.path(tech), self.bake_constants)
        if key in self._programs:
            return self._programs[key]
        defines = {"MAX_LIGHTS": self.max_lights, "ALPHA_MODE": ALPHA_CODES[self.alpha.mode],
                   "HAS_LIGHTMAP": int(self.use_lightmap), "SHADOWS": int(key[1]),
                   "RELIEF_SHADOW": int(tech.self_shadow),
                   **({"NORMAL_BC5": 1} if self.texture_formats.get("normal") == "BC5_UNORM"
                      else {})}
        tess = key[2] == "tessellation"
        stages = (tessellation_stages() if tess
                  else {"vertex_shader": assemble_shader("mesh.vert.glsl")})
        stages["fragment_shader"] = assemble_shader(
            "mesh.frag.glsl", tech, defines, self.spec.name,
            TESSELLATION_GL if tess else GL_REQUIRE, self.constants if key[3] else None)
        try:
            prog = self.ctx.program(**{k: src for k, (src, _) in stages.items()})
        except Exception as e:
            files = {k.replace("_shader", ""): f for k, (_, f) in stages.items()}
            raise RuntimeError(f"GLSL of technique {tech.name!r}, model {self.spec.name!r} "
                               f"does not compile (files per stage {files}; errors are "
                               f"'file_index:line'):\n{e}") from None
        for name, unit in self._units.items():
            sampler = f"u_{name}" if name in _GEOMETRY_SAMPLERS else f"u_map_{name}"
            self._set_if(prog, sampler, unit)
        self._set_if(prog, "u_shadow_maps", self._shadow_unit)
        self._set_if(prog, "u_chart", self._chart_unit)
        for name, value in self.constants.items():
            self._set_if(prog, f"u_c_{name}", float(value))
        self._set_if(prog, "u_alpha_cutoff", float(self.alpha.cutoff))
        if "height" in self.package.maps:
            h, w = self.package.maps["height"].shape[:2]
            self._set_if(prog, "u_height_texels", (float(w), float(h)))
        self._programs[key] = prog
        return prog

    @staticmethod
    def _set_if(prog: Any, name: str, value: Any) -> None:
        if name in prog:  # the compiler drops unused uniforms
            prog[name].value = value

    # -- drawing

    def _set_lights(self, prog: Any, lights: Sequence[Light]) -> None:
        """Upload ``lights`` (:func:`~invrender.viewer.glsl.pack_lights`), the sample
        grids and the ambient mode."""
        packed = pack_lights(lights, self.max_lights)
        self._set_if(prog, "u_num_lights", len(lights))
        for name, arr in packed.items():
            if name in prog:
                prog[name].write(arr.tobytes())
        s = self._settings
        self._set_if(prog, "u_light_grid", grid_size(s.light_samples))
        self._set_if(prog, "u_ambient_grid", grid_size(s.ambient_samples))
        self._set_if(prog, "u_ambient_mode", AMBIENT_CODES[s.ambient])

    def draw(self, camera: Camera, lights: Sequence[Light], technique: str = "normal") -> None:
        """Draw one frame into the supersampled float framebuffer (no readback).

        Args:
            camera: any size; its intrinsics are rescaled to the viewer's size.
            lights: at most ``max_lights`` lights of :mod:`invrender.scene.lights`, any
                mix of types.
            technique: a key of :data:`invrender.mapping.techniques.TECHNIQUES` (drawn as
                :meth:`drawn_technique` says).
        """
        tech = self.drawn_technique(technique)
        bias = SurfaceMapping(tech.name, self.package.height_scale,
                              self.parallax_bias).parallax_bias  # finite, else one line
        prog = self.program(tech.name)
        self._shadow_pass(lights, tech, bias).upload(prog)
        cam = fit_camera(camera, self.width, self.height)
        geo = self._geometry
        near, far = geo.clip_planes(cam, abs(bias) + self.package.height_scale)
        prog["u_world_to_clip"].write(cam.world_to_clip(near, far).T.astype("f4").tobytes())
        self._set_if(prog, "u_eye", tuple(float(x) for x in cam.position))
        self._set_if(prog, "u_parallax_bias", float(bias))
        self._set_if(prog, "u_height_scale", float(self.package.height_scale))
        self._set_relief(prog)
        self._set_lights(prog, lights)
        for name, tex in self._textures.items():
            tex.use(location=self._units[name])
        key = (tech.name, self.shadows_for(tech, bias), geo.path(tech))
        vao, mode, draws = geo.vertex_array(key, prog, tech, bias, self._settings)
        shell = self._shell.offset(tech, self.package.height_scale, bias,
                                   self._settings.relief.silhouettes)
        if shell > 0:
            self._shell.bind(self._chart_unit)
        self.fbo.use()
        s = self.supersample
        self.ctx.viewport = (0, 0, self.width * s, self.height * s)
        self.fbo.clear(*self._settings.background, 0.0, depth=1.0)
        draw_surface(self.ctx, self.fbo, prog, vao, mode, draws, shell,
                     self.alpha.mode == "blend")

    def _set_relief(self, prog: Any) -> None:
        """``settings.relief`` as the uniforms of ``shaders/relief.glsl`` and
        ``displace.tesc.glsl`` (each frame: the settings may change between frames)."""
        r = self._settings.relief
        for name in ("min_layers", "max_layers", "refine_steps", "shadow_layers"):
            self._set_if(prog, f"u_{name}", int(getattr(r, name)))
        self._set_if(prog, "u_shadow_sharpness", float(r.shadow_sharpness))
        self._set_if(prog, "u_texels_per_edge", float(r.texels_per_edge))

    @property
    def height_scale(self) -> float:
        """World units of height 1: the package's, settable between frames."""
        return self.package.height_scale

    @height_scale.setter
    def height_scale(self, value: float) -> None:
        SurfaceMapping("normal", value)  # finite and >= 0, else a one-line error
        self.package = dataclasses.replace(self.package, height_scale=float(value))
        self._geometry.rescale(self.package)

    @property
    def shadow_map_size(self) -> int:
        """Texels on a side of each shadow map (a cube face or a directional light's
        map); set it between frames (the maps are rebuilt at the next one)."""
        return self._shadow_map_size

    @shadow_map_size.setter
    def shadow_map_size(self, size: int) -> None:
        if isinstance(size, bool) or int(size) < 1:
            raise ValueError(f"shadow_map_size must be >= 1, got {size}")
        if int(size) != self._shadow_map_size and self._shadow_maps is not None:
            self._shadow_maps.release()
            self._shadow_maps = None
        self._shadow_map_size = int(size)

    def _shadow_pass(self, lights: Sequence[Light], tech: Technique, bias: float
                     ) -> ShadowUniforms:
        """Draw the shadow maps of ``lights`` for a frame of ``tech`` when it has
        shadows (and bind them)."""
        self._shadow_count = 0
        if not self.shadows_for(tech, bias):
            return ShadowUniforms.none(self.max_lights)
        if self._shadow_maps is None:
            geo = self._geometry
            self._shadow_maps = ShadowMaps(
                self.ctx, geo.vbo, (sum(n for _, n in VERTEX_LAYOUT), geo.vertices),
                self.shadow_map_size, (geo.center, geo.radius), self.max_lights)
            self._shadow_timer = self.ctx.query(time=True)
        pack_lights(lights, self.max_lights)  # the same checks as the frame's lights
        caster = self._geometry.caster(tech, bias, self._settings)
        with self._shadow_timer:
            uniforms = self._shadow_maps.render(
                lights, None if caster is None else (caster.vbo, caster.vertices))
        if self._shadow_maps.texture is not None:
            self._shadow_maps.texture.use(location=self._shadow_unit)
        self._shadow_count = uniforms.maps
        return uniforms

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
        # no more than the frame's wall time (llvmpipe's first query reads 2^32 ns)
        shadow_ms = (min(self._shadow_timer.elapsed * 1e-6, 1e3 * (t1 - t0))
                     if self._shadow_count else 0.0)
        img = self._read_image()
        s = self.supersample
        if s > 1:
            img = img.reshape(self.height, s, self.width, s, 4).mean(axis=(1, 3))
        img = np.ascontiguousarray(img, dtype=np.float32)
        t2 = time.perf_counter()
        drawn = self.drawn_technique(technique)
        self.last_info = {"technique": technique, "drawn": drawn.name,
                          "displacement": (self._geometry.path(drawn) if drawn.displaces
                                           else None),
                          "width": self.width, "height": self.height,
                          "supersample": s, "lights": len(lights),
                          "light_types": sorted({getattr(lt, "type", "?") for lt in lights}),
                          "shadows": self._shadows_text(drawn),
                          "shadow_maps": self._shadow_count, "shadow_ms": shadow_ms,
                          "textures": dict(self.texture_formats),
                          "compressed_fallback": self.compressed_note,
                          "draw_ms": 1e3 * (t1 - t0), "frame_ms": 1e3 * (t2 - t0)}
        return img

    def render(self, camera: Camera, lights: Sequence[Light],
               technique: str = "normal") -> np.ndarray:
        """One frame as ``[H, W, 3]`` float32 linear radiance, row 0 at the top
        (uncovered pixels are the background)."""
        return self.render_rgba(camera, lights, technique)[..., :3].copy()

    def time_frames(self, camera: Camera, lights: Sequence[Light], technique: str,
                    frames: int = 5) -> dict[str, float]:
        """Median ``draw_ms`` / ``frame_ms`` / ``shadow_ms`` over ``frames`` renders (after
        one warm-up)."""
        self.render_rgba(camera, lights, technique)
        keys = ("draw_ms", "frame_ms", "shadow_ms")
        times: dict[str, list[float]] = {k: [] for k in keys}
        for _ in range(max(1, frames)):
            self.render_rgba(camera, lights, technique)
            for k in keys:
                times[k].append(self.last_info[k])
        out: dict[str, float] = {k: statistics.median(v) for k, v in times.items()}
        out["frames"] = max(1, frames)
        return out

    @property
    def center(self) -> np.ndarray:
        """``[3]`` centre of the mesh's bounding box (what the window orbits)."""
        return self._geometry.center.copy()

    @property
    def color_texture(self) -> Any:
        """The supersampled RGBA32F colour attachment of the latest frame."""
        return self._color

    @property
    def device(self) -> str:
        """The GL renderer string (e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)``)."""
        return str(self.ctx.info.get("GL_RENDERER", "unknown"))

    # -- lifetime

    def release(self) -> None:
        """Free the GL objects (and the context if the viewer created it)."""
        if getattr(self, "_geometry", None) is not None:  # before the programs
            self._geometry.release()
            self._geometry = None
        for group in ("_programs", "_textures"):
            for obj in getattr(self, group, {}).values():
                obj.release()
            setattr(self, group, {})
        self._release_framebuffer()
        if getattr(self, "_shell", None) is not None:
            self._shell.release()
        if getattr(self, "_shadow_maps", None) is not None:
            self._shadow_maps.release()
            self._shadow_maps = None
        self._shadow_timer = None  # moderngl queries live as long as their context
        if getattr(self, "_own_ctx", False) and getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
