"""Shadow maps of the viewer: :class:`ShadowMaps` renders one map per light before the
frame, and hands the fragment shader what ``shaders/shadows.glsl`` reads.

When (:meth:`Viewer.shadows_for <invrender.viewer.renderer.Viewer.shadows_for>`, the
rule of :func:`invrender.render.visibility.occluder_for`): ``RenderSettings.shadows ==
"off"``: none; ``"on"``: always; ``"auto"``: where
:func:`~invrender.render.visibility.can_self_shadow` says the geometry drawn can shadow
itself.

What (layout in ``shaders/shadow_space.glsl``): one R32F 2D texture array of
``size × size`` layers, no depth buffer (layers are cleared to a huge distance and drawn
with ``glBlendEquation(GL_MIN)``); a geometry shader sends each triangle to the layers of
the light being drawn (``gl_Layer``), one draw per light:

- point lights: a cube map (six layers) of the distance to the light;
- directional lights: one orthographic layer fitted to the mesh's bounding sphere
  (:func:`ortho_matrix`), holding the depth along the light;
- rectangle, disk, sphere and volume lights: a cube map from the light's centre, read
  with a filter widened by :func:`light_size` (soft penumbrae: an approximation of the
  PyTorch side's ray per light sample, see ``shaders/shadows.glsl``);
- ambient light: no map, no occlusion (the PyTorch side and Mitsuba occlude the
  environment samples too).

Alpha maps do not cut holes in the shadows (the PyTorch side's rays ignore them too).
The maps hold the geometry drawn: the mesh, or for the ``displacement`` technique its
displaced mesh (:meth:`~invrender.viewer.displacement.Geometry.caster`, the CPU
subdivision also where the frame tessellates; the PyTorch twin traces its shadow rays
against the same displaced mesh, and ``"auto"`` asks whether that mesh can shadow
itself). A parallax-marched relief is not in them: ``relief_shadow`` shadows itself
by its own march. The shader arrays have ``MAX_LIGHTS`` rows whatever the mix of
lights: nothing is recompiled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from invrender.errors import InvrenderError
from invrender.scene.lights import (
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
from invrender.viewer.glsl import assemble_shader

__all__ = ["DEFAULT_SHADOW_MAP_SIZE", "ShadowMaps", "ShadowUniforms",
           "light_size", "ortho_matrix", "light_centre"]

DEFAULT_SHADOW_MAP_SIZE = 1024
#: What every layer is cleared to (no surface in that direction).
_FAR = 1e30
_CUBE_LAYERS = 6


def light_size(light: Light) -> float:
    """The equivalent radius of an emitter that widens its shadow filter (0 for point
    and directional lights): the radius of a disk, sphere or sphere volume;
    ``sqrt(2 (|u|² + |v|²) / 3)`` for a rectangle and ``sqrt(2/3) |half_size|`` for a
    box (the disk with the same mean squared radius)."""
    if isinstance(light, DiskLight | SphereLight | SphereVolumeLight):
        return float(light.radius)
    if isinstance(light, RectangleLight):
        u, v = (np.asarray(a, np.float64) for a in (light.u_axis, light.v_axis))
        return math.sqrt(2.0 * (u @ u + v @ v) / 3.0)
    if isinstance(light, BoxVolumeLight):
        return math.sqrt(2.0 / 3.0) * float(np.linalg.norm(light.half_size))
    return 0.0


def light_centre(light: Light) -> np.ndarray:
    """``[3]`` where a cube shadow map is rendered from: the position or centre."""
    if isinstance(light, PointLight):
        return np.asarray(light.position, np.float64)
    return np.asarray(light.center, np.float64)


def _perpendicular(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ``a, b`` with ``(a, b, w)`` orthonormal."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(helper, w)
    a /= np.linalg.norm(a)
    return a, np.cross(w, a)


def ortho_matrix(to_light: Sequence[float], center: np.ndarray, radius: float) -> np.ndarray:
    """``[4, 4]`` float64 world → ``(x, y, depth, 1)`` of a directional light's map:
    ``x, y`` in ``[-1, 1]`` over the bounding sphere ``(center, radius)`` seen along
    ``to_light``, ``depth = dot(center − p, l) + radius ∈ [0, 2 radius]`` (from the
    sphere's light-side tangent plane)."""
    l = np.asarray(to_light, np.float64)
    norm = float(np.linalg.norm(l))
    l = l / norm if norm > 0 else np.array([0.0, 1.0, 0.0])  # a zero direction lights nothing
    a, b = _perpendicular(l)
    c = np.asarray(center, np.float64)
    m = np.zeros((4, 4))
    m[0, :3], m[0, 3] = a / radius, -(a @ c) / radius
    m[1, :3], m[1, 3] = b / radius, -(b @ c) / radius
    m[2, :3], m[2, 3] = -l, l @ c + radius
    m[3, 3] = 1.0
    return m


@dataclass(frozen=True)
class ShadowUniforms:
    """What the fragment shader reads for one frame (``shaders/shadows.glsl``).

    Attributes:
        layers: ``[M]`` int32, light ``k``'s first layer, ``-1`` without a map.
        sizes: ``[M]`` float32, :func:`light_size`.
        matrices: ``[M, 4, 4]`` float32, :func:`ortho_matrix` of directional lights.
        texel: ``2 / size`` (one texel in ndc units).
        epsilon: the constant bias in world units.
    """

    layers: np.ndarray
    sizes: np.ndarray
    matrices: np.ndarray
    texel: float
    epsilon: float

    @property
    def maps(self) -> int:
        """How many lights have a shadow map."""
        return int((self.layers >= 0).sum())

    @staticmethod
    def none(max_lights: int) -> ShadowUniforms:
        """No shadow map for any light."""
        return ShadowUniforms(np.full(max_lights, -1, np.int32), np.zeros(max_lights, "f4"),
                              np.zeros((max_lights, 4, 4), "f4"), 1.0, 0.0)

    def upload(self, prog: Any) -> None:
        """Write the uniforms into ``prog`` (those the compiler kept)."""
        # the shader's matrices are column-major: send each transposed
        values = {"u_shadow_layer": self.layers, "u_shadow_light_size": self.sizes,
                  "u_shadow_matrix": np.ascontiguousarray(self.matrices.transpose(0, 2, 1))}
        for name, arr in values.items():
            if name in prog:
                prog[name].write(arr.tobytes())
        for name, value in (("u_shadow_texel", self.texel), ("u_shadow_epsilon", self.epsilon)):
            if name in prog:
                prog[name].value = value


class ShadowMaps:
    """The shadow-map pass of a :class:`~invrender.viewer.renderer.Viewer`.

    Args:
        ctx: the moderngl context.
        vbo: the viewer's interleaved vertex buffer (float32, the position first).
        layout: ``(floats per vertex, vertices)`` of ``vbo``.
        size: the side of each map in texels.
        bounds: ``(center [3], radius)``: a sphere enclosing the mesh.
        max_lights: rows of the shader's arrays.
    """

    def __init__(self, ctx: Any, vbo: Any, layout: tuple[int, int], size: int,
                 bounds: tuple[np.ndarray, float], max_lights: int) -> None:
        size = int(size)
        limit = int(ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384) or 16384)
        if not 1 <= size <= limit:
            raise InvrenderError(f"shadow_map_size must lie in [1, {limit}] (this GL's "
                                 f"largest texture), got {size}")
        self.ctx, self.size, self.max_lights = ctx, size, int(max_lights)
        self.center = np.asarray(bounds[0], np.float64)
        self.radius = float(bounds[1])
        stride, self._vertices = layout
        vs, _ = assemble_shader("shadow.vert.glsl")
        gs, _ = assemble_shader("shadow.geom.glsl")
        fs, _ = assemble_shader("shadow.frag.glsl")
        self._texture: Any = None
        self._fbo: Any = None
        self._stride = stride
        self.prog = ctx.program(vertex_shader=vs, geometry_shader=gs, fragment_shader=fs)
        try:
            self.vao = self._vertex_array(vbo)
        except BaseException:
            self.prog.release()
            raise
        self._other: tuple[Any, Any] | None = None  # (buffer, vertex array) of a caster

    def _vertex_array(self, vbo: Any) -> Any:
        return self.ctx.vertex_array(self.prog, [(vbo, f"3f {4 * (self._stride - 3)}x",
                                                  "in_position")])

    @property
    def texture(self) -> Any:
        """The R32F texture array of the latest maps (None before the first)."""
        return self._texture

    def _layers(self, lights: Sequence[Light]) -> list[int]:
        """Each light's first layer (``-1``: ambient, no map)."""
        out, n = [], 0
        for lt in lights:
            if isinstance(lt, AmbientLight):
                out.append(-1)
                continue
            out.append(n)
            n += 1 if isinstance(lt, DirectionalLight) else _CUBE_LAYERS
        return out

    def _target(self, layers: int) -> None:
        """A texture array of at least ``layers`` layers (grown, never shrunk)."""
        import moderngl

        if self._texture is not None and self._texture.layers >= layers:
            return
        limit = int(self.ctx.info.get("GL_MAX_ARRAY_TEXTURE_LAYERS", 256) or 256)
        if layers > limit:
            raise InvrenderError(f"{layers} shadow-map layers (6 per point, area or volume "
                                 f"light, 1 per directional light) exceed this GL's {limit}: "
                                 "use fewer lights or RenderSettings(shadows='off')")
        self._release_target()
        self._texture = self.ctx.texture_array((self.size, self.size, layers), 1, dtype="f4")
        self._texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._texture.repeat_x = self._texture.repeat_y = False
        self._fbo = self.ctx.framebuffer(color_attachments=[self._texture])

    def render(self, lights: Sequence[Light], caster: tuple[Any, int] | None = None
               ) -> ShadowUniforms:
        """Draw the maps of ``lights`` (the frame's, in the order packed) and return the
        uniforms of the fragment shader; ``caster``: ``(buffer, vertices)`` of geometry
        to draw instead of the viewer's mesh (same layout). Leaves blending off, with
        ``FUNC_ADD``."""
        import moderngl

        vao, vertices = self.vao, self._vertices
        if caster is not None:
            if self._other is None or self._other[0] is not caster[0]:
                if self._other is not None:
                    self._other[1].release()
                self._other = (caster[0], self._vertex_array(caster[0]))
            vao, vertices = self._other[1], int(caster[1])

        first = self._layers(lights)
        total = max((f + (1 if isinstance(lt, DirectionalLight) else _CUBE_LAYERS)
                     for f, lt in zip(first, lights, strict=True) if f >= 0), default=0)
        uniforms = ShadowUniforms.none(self.max_lights)
        if total == 0:
            return uniforms
        self._target(total)
        self._fbo.use()
        self.ctx.viewport = (0, 0, self.size, self.size)
        self._fbo.clear(_FAR, _FAR, _FAR, _FAR)
        self.ctx.enable_only(moderngl.BLEND)
        self.ctx.blend_equation = moderngl.MIN
        try:
            for k, (lt, layer) in enumerate(zip(lights, first, strict=True)):
                if layer >= 0:
                    self._draw_light(lt, layer, uniforms, k)
                    vao.render(moderngl.TRIANGLES, vertices=vertices)
        finally:
            self.ctx.blend_equation = moderngl.FUNC_ADD
            self.ctx.enable_only(moderngl.NOTHING)
        uniforms.layers[:len(first)] = first
        return ShadowUniforms(uniforms.layers, uniforms.sizes, uniforms.matrices,
                              2.0 / self.size, 1e-4 * self.radius)

    def _draw_light(self, light: Light, layer: int, uniforms: ShadowUniforms, k: int) -> None:
        """Set up one light's layers; fills row ``k`` of ``uniforms``' size and matrix."""
        prog = self.prog
        prog["u_first_layer"].value = layer
        ortho = isinstance(light, DirectionalLight)
        prog["u_ortho"].value = int(ortho)
        if ortho:
            m = ortho_matrix(-np.asarray(light.direction, np.float64), self.center,
                             self.radius)
            uniforms.matrices[k] = m
            prog["u_ortho_matrix"].write(m.T.astype("f4").tobytes())
            prog["u_depth_range"].value = 2.0 * self.radius
        else:
            centre = light_centre(light)
            uniforms.sizes[k] = light_size(light)
            reach = float(np.linalg.norm(centre - self.center)) + self.radius
            prog["u_light"].value = tuple(float(x) for x in centre)
            prog["u_near_far"].value = (1e-5 * reach, 2.0 * reach + 1e-6)

    def _release_target(self) -> None:
        for name in ("_fbo", "_texture"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.release()
                setattr(self, name, None)

    def release(self) -> None:
        """Free the GL objects."""
        self._release_target()
        if getattr(self, "_other", None) is not None:
            self._other[1].release()
            self._other = None
        for name in ("vao", "prog"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.release()
                setattr(self, name, None)
