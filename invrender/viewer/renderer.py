"""The moderngl renderer of a package: :class:`Viewer`.

Orientation, once (DESIGN.md):

- Textures: the map arrays are uploaded row 0 first, and OpenGL puts the first row
  of data at ``t = 0``. Our ``v = 0`` is row 0 as well, so GL's ``(s, t)`` *is* our
  ``(u, v)``: no uv or texture flip exists anywhere in the viewer (see
  :meth:`Viewer._upload_map`, the one place that decides it).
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
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from invrender.errors import InvrenderError
from invrender.export.package import Package
from invrender.mapping.metric import vertex_uv_metric
from invrender.mapping.techniques import get_technique
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.scene.mesh import face_normals
from invrender.shading.settings import AlphaSettings, RenderSettings, grid_size
from invrender.viewer.glsl import (
    ALPHA_CODES,
    AMBIENT_CODES,
    GL_REQUIRE,
    assemble_shader,
    pack_lights,
    viewer_spec,
)
from invrender.viewer.shadows import (
    DEFAULT_SHADOW_MAP_SIZE,
    ShadowMaps,
    ShadowUniforms,
    wants_shadows,
)
from invrender.viewer.textures import apply_filter

__all__ = ["Viewer", "create_gl_context", "fit_camera", "DEFAULT_MAX_LIGHTS"]

DEFAULT_MAX_LIGHTS = 8

_VERTEX_LAYOUT = (("in_position", 3), ("in_normal", 3), ("in_tangent", 4), ("in_uv", 2),
                  ("in_face_normal", 3), ("in_uv_metric", 4))
_GEOMETRY_SAMPLERS = ("height", "normal", "alpha", "lightmap")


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
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InvrenderError(
            f"cannot create an OpenGL {GL_REQUIRE // 100}.{GL_REQUIRE // 10 % 10} context "
            f"(backend={backend!r}: {msg}); install Mesa's EGL/GL drivers (Debian: libegl1 "
            "libgl1-mesa-dri) or pick another backend") from None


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
    """Render a :class:`~invrender.export.package.Package` with moderngl (see the module
    docstring for what each setting does).

    The mesh is uploaded once, unindexed (positions, normals, tangents with ``w``, uv,
    the face normal and the surface metric per vertex), and every map of the package as
    a float texture (RGBA32F / R32F).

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

    ``parallax_bias`` (the lecture notes' ``b`` in ``h_n = s·h − b``, default 0: the
    mesh is the ``height = 0`` surface) is a uniform and may be set between frames.
    ``last_info`` holds the timings of the latest frame (``draw_ms``: the shadow pass,
    the draw and ``glFinish``; ``frame_ms``: also readback and downsampling;
    ``shadow_ms``: the shadow pass alone, a GL time query), its ``shadows``
    (:attr:`shadow_description`) and ``shadow_maps`` (lights with a map).
    """

    def __init__(self, package: Package, width: int, height: int,
                 settings: RenderSettings | None = None, alpha: AlphaSettings | None = None,
                 lightmap: bool | None = None, *, ctx: Any = None,
                 max_lights: int = DEFAULT_MAX_LIGHTS) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be >= 1, got {width}x{height}")
        if int(max_lights) < 1:
            raise ValueError(f"max_lights must be >= 1, got {max_lights}")
        self._shadow_map_size = DEFAULT_SHADOW_MAP_SIZE
        self._shadow_maps: ShadowMaps | None = None
        self._shadow_timer: Any = None  # GL time query of the shadow pass
        self._shadow_count = 0
        self._can_shadow: bool | None = None  # can_self_shadow(mesh), computed once
        self.spec = viewer_spec(package.model)
        self.alpha = self._resolve_alpha(package, alpha)
        self.use_lightmap = self._resolve_lightmap(package, lightmap)
        self.package = package
        self.width, self.height = int(width), int(height)
        self.max_lights = int(max_lights)
        self.parallax_bias = 0.0
        self.constants = dict(package.constants)
        self._settings = self._check_settings(settings)
        # texture units: geometry, alpha, light map, then the model's parameters
        self._units = {name: k for k, name in enumerate(_GEOMETRY_SAMPLERS)}
        self._units.update({p.name: len(_GEOMETRY_SAMPLERS) + k
                            for k, p in enumerate(self.spec.params)})
        self._shadow_unit = len(self._units)
        self._own_ctx = ctx is None
        self.ctx = create_gl_context("egl") if ctx is None else ctx
        # keyed by (technique, shadows drawn): one program each, whatever the lights
        self._programs: dict[tuple[str, bool], Any] = {}
        self._vaos: dict[tuple[str, bool], Any] = {}
        self._textures: dict[str, Any] = {}
        self._mipmapped: set[str] = set()
        self.last_info: dict[str, Any] = {}
        try:
            self._upload_mesh()
            for name in self._units:
                if name in package.maps:
                    self._textures[name] = self._upload_map(package.maps[name])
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
        """Whether the next frame draws shadow maps (``settings.shadows``: ``"on"``, or
        ``"auto"`` on a mesh that can shadow itself)."""
        mode = self._settings.shadows
        if mode == "auto" and self._can_shadow is None:
            self._can_shadow = wants_shadows(self.package.mesh, "auto")
        return wants_shadows(self.package.mesh, mode, self._can_shadow)

    @property
    def shadow_description(self) -> str:
        """``"shadow maps (N px)"`` or ``"off"`` (what ``view.json`` records)."""
        return f"shadow maps ({self.shadow_map_size} px)" if self.shadows_enabled else "off"

    # -- resources

    def _upload_mesh(self) -> None:
        """The mesh, unindexed: three vertices per triangle (position, normal, tangent,
        uv, the triangle's face normal, the surface metric ``P``)."""
        mesh = self.package.mesh
        faces = mesh.faces.long()
        fn = face_normals(mesh.positions, faces, mesh.normals)
        per_vertex = torch.cat([mesh.positions.float(), mesh.normals.float(),
                                mesh.tangents.float(), mesh.uvs.float()], 1)[faces.reshape(-1)]
        metric = vertex_uv_metric(mesh).float()[faces.reshape(-1)]
        attrs = torch.cat([per_vertex, fn.float().repeat_interleave(3, 0), metric], 1)
        data = np.ascontiguousarray(attrs.detach().cpu().numpy(), dtype="f4")
        assert data.shape[1] == sum(n for _, n in _VERTEX_LAYOUT)
        self._vbo = self.ctx.buffer(data.tobytes())
        self._num_vertices = int(faces.numel())
        p = mesh.positions.double().numpy()
        self._center = 0.5 * (p.min(0) + p.max(0))
        self._radius = float(np.linalg.norm(p - self._center, axis=1).max()) + 1e-6
        # parallax can lift the surface by up to height_scale
        self._radius += abs(self.package.height_scale)

    def _upload_map(self, tensor: torch.Tensor) -> Any:
        """Upload an ``[H, W, C]`` map as a float texture, row 0 first.

        This decides the texture orientation for the whole viewer: GL's first row of
        data is ``t = 0`` and our row 0 is ``v = 0``, so shaders sample at ``(u, v)``
        unchanged (no flip of the data, nor of the uv).
        """
        a = tensor.detach().cpu().float().numpy()
        h, w, c = a.shape
        if c == 3:  # RGBA32F (three-channel float textures are not colour-renderable)
            a = np.concatenate([a, np.ones((h, w, 1), np.float32)], axis=-1)
        return self.ctx.texture((w, h), a.shape[-1], np.ascontiguousarray(a, "f4").tobytes(),
                                dtype="f4")

    def _apply_texture_filter(self) -> None:
        for name, tex in self._textures.items():
            if apply_filter(tex, self._settings.texture, name in self._mipmapped):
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
        first use; with the shadow lookups where :attr:`shadows_enabled`)."""
        tech = get_technique(technique)
        key = (tech.name, self.shadows_enabled)
        if key in self._programs:
            return self._programs[key]
        defines = {"MAX_LIGHTS": self.max_lights, "ALPHA_MODE": ALPHA_CODES[self.alpha.mode],
                   "HAS_LIGHTMAP": int(self.use_lightmap), "SHADOWS": int(key[1])}
        vs, vfiles = assemble_shader("mesh.vert.glsl")
        fs, ffiles = assemble_shader("mesh.frag.glsl", tech, defines, self.spec.name)
        try:
            prog = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
        except Exception as e:
            raise RuntimeError(f"GLSL of technique {tech.name!r}, model {self.spec.name!r} "
                               f"does not compile (vertex files {vfiles}, fragment files "
                               f"{ffiles}; errors are 'file_index:line'):\n{e}") from None
        for name, unit in self._units.items():
            sampler = f"u_{name}" if name in _GEOMETRY_SAMPLERS else f"u_map_{name}"
            self._set_if(prog, sampler, unit)
        self._set_if(prog, "u_shadow_maps", self._shadow_unit)
        for name, value in self.constants.items():
            self._set_if(prog, f"u_c_{name}", float(value))
        self._set_if(prog, "u_alpha_cutoff", float(self.alpha.cutoff))
        self._set_if(prog, "u_height_scale", float(self.package.height_scale))
        # attributes the compiler dropped are skipped in the interleaved buffer
        fmt = " ".join(f"{n}f" if name in prog else f"{4 * n}x" for name, n in _VERTEX_LAYOUT)
        names = [name for name, _ in _VERTEX_LAYOUT if name in prog]
        self._vaos[key] = self.ctx.vertex_array(prog, [(self._vbo, fmt, *names)])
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
            technique: a key of :data:`invrender.mapping.techniques.TECHNIQUES`.
        """
        import moderngl

        prog = self.program(technique)
        self._shadow_pass(lights).upload(prog)
        cam = fit_camera(camera, self.width, self.height)
        near, far = _near_far(cam, self._center, self._radius)
        prog["u_world_to_clip"].write(cam.world_to_clip(near, far).T.astype("f4").tobytes())
        self._set_if(prog, "u_eye", tuple(float(x) for x in cam.position))
        self._set_if(prog, "u_parallax_bias", float(self.parallax_bias))
        self._set_lights(prog, lights)
        for name, tex in self._textures.items():
            tex.use(location=self._units[name])
        self.fbo.use()
        s = self.supersample
        self.ctx.viewport = (0, 0, self.width * s, self.height * s)
        self.fbo.clear(*self._settings.background, 0.0, depth=1.0)
        vao = self._vaos[(get_technique(technique).name, self.shadows_enabled)]
        self.ctx.enable_only(moderngl.DEPTH_TEST)  # no culling: back faces shade dark
        if self.alpha.mode != "blend":
            vao.render(moderngl.TRIANGLES, vertices=self._num_vertices)
            return
        self._draw_blended(vao)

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

    def _shadow_pass(self, lights: Sequence[Light]) -> ShadowUniforms:
        """Draw the shadow maps of ``lights`` when shadows are on (and bind them)."""
        self._shadow_count = 0
        if not self.shadows_enabled:
            return ShadowUniforms.none(self.max_lights)
        if self._shadow_maps is None:
            self._shadow_maps = ShadowMaps(
                self.ctx, self._vbo, (sum(n for _, n in _VERTEX_LAYOUT), self._num_vertices),
                self.shadow_map_size, (self._center, self._radius), self.max_lights)
            self._shadow_timer = self.ctx.query(time=True)
        pack_lights(lights, self.max_lights)  # the same checks as the frame's lights
        with self._shadow_timer:
            uniforms = self._shadow_maps.render(lights)
        if self._shadow_maps.texture is not None:
            self._shadow_maps.texture.use(location=self._shadow_unit)
        self._shadow_count = uniforms.maps
        return uniforms

    def _draw_blended(self, vao: Any) -> None:
        """A depth pre-pass keeps the nearest surface of each sample; it alone is then
        composited over the background (premultiplied "over"). moderngl applies a
        framebuffer's masks when it is bound: hence the ``use()`` calls."""
        import moderngl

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
        # no more than the frame's wall time (llvmpipe's first query reads 2^32 ns)
        shadow_ms = (min(self._shadow_timer.elapsed * 1e-6, 1e3 * (t1 - t0))
                     if self._shadow_count else 0.0)
        img = self._read_image()
        s = self.supersample
        if s > 1:
            img = img.reshape(self.height, s, self.width, s, 4).mean(axis=(1, 3))
        img = np.ascontiguousarray(img, dtype=np.float32)
        t2 = time.perf_counter()
        self.last_info = {"technique": technique, "width": self.width, "height": self.height,
                          "supersample": s, "lights": len(lights),
                          "light_types": sorted({getattr(lt, "type", "?") for lt in lights}),
                          "shadows": self.shadow_description,
                          "shadow_maps": self._shadow_count, "shadow_ms": shadow_ms,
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
        return self._center.copy()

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
        for group in ("_vaos", "_programs", "_textures"):
            for obj in getattr(self, group, {}).values():
                obj.release()
            setattr(self, group, {})
        self._release_framebuffer()
        if getattr(self, "_shadow_maps", None) is not None:
            self._shadow_maps.release()
            self._shadow_maps = None
        self._shadow_timer = None  # moderngl queries live as long as their context
        if getattr(self, "_vbo", None) is not None:
            self._vbo.release()
            self._vbo = None
        if getattr(self, "_own_ctx", False) and getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
