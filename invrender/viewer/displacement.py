"""The viewer's geometry (:class:`Geometry`): the package's mesh as one interleaved
vertex buffer (:func:`vertex_data`), and the geometry of the ``displacement`` technique
(:class:`DisplacedGeometry`), with the vertex array of each program.

Displacement draws the surface of :func:`invrender.mapping.displace.displaced_mesh`
with the base frame kept (``keep_frame=True``, what the PyTorch twin renders):
``p' = p + N (s · h(uv) − b)`` over the mesh subdivided linearly until no edge spans more
than ``ReliefSettings.texels_per_edge`` height-map texels, shaded by normal mapping in
the base surface's frame. Two paths draw it (``Viewer.last_info["displacement"]``):

- ``"tessellation"`` (OpenGL ≥ 4.0, :data:`TESSELLATION_GL`): ``shaders/displace.*.glsl``.
  The tessellation control stage cuts each edge into ``ceil(span / texels_per_edge)``
  segments (``span``: the edge's extent in height-map texels, ``max(|du| W, |dv| H)``,
  the measure of :func:`~invrender.mapping.displace.subdivision_levels`), at most
  :data:`MAX_TESS_LEVEL` (the least ``GL_MAX_TESS_GEN_LEVEL`` of any GL 4.0); where an
  edge needs more, the base mesh is first subdivided on the CPU
  (:func:`~invrender.mapping.displace.subdivide`, undisplaced) by
  :func:`presubdivision_levels`. The evaluation stage interpolates every attribute
  linearly and displaces along the normalised interpolated normal (the height read
  bilinearly at level 0), and a geometry stage gives each displaced triangle its face
  normal for the horizon rule (oriented like its vertex normals, as
  :func:`~invrender.scene.mesh.face_normals` of the twin's displaced triangles).
- ``"cpu subdivision"`` (GL 3.3, or ``Viewer.tessellation = False``): the twin's
  ``displaced_mesh`` itself (with the height read in ``settings.texture.wrap``, as the
  tessellation stage reads it), uploaded as an ordinary mesh.

The two differ only in how the triangles are cut (GL's tessellation pattern vs 1 → 4
midpoint splits): the same surface sampled at other points. The shadow-map pass
(:mod:`invrender.viewer.shadows`) draws the base mesh, not the displaced one, and
``"auto"`` shadows follow the base mesh (the twin traces its shadow rays against the
displaced mesh).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from invrender.errors import InvrenderError
from invrender.export.package import Package
from invrender.mapping.displace import displaced_mesh, face_spans, subdivide, subdivision_levels
from invrender.mapping.metric import vertex_uv_metric
from invrender.mapping.techniques import Technique
from invrender.scene.camera import Camera, clip_range
from invrender.scene.mesh import Mesh, face_normals
from invrender.shading.settings import ReliefSettings, RenderSettings
from invrender.viewer.glsl import assemble_shader

__all__ = ["VERTEX_LAYOUT", "TESSELLATION_GL", "MAX_TESS_LEVEL", "DISPLACEMENT_PATHS",
           "vertex_data", "vertex_array", "can_tessellate", "presubdivision_levels",
           "tessellation_stages", "tessellation_draws", "TESSELLATED_PER_DRAW", "height_range",
           "relief_extent", "has_relief",
           "DisplacedGeometry", "Geometry"]

#: ``(attribute, floats)`` of the interleaved, unindexed vertex buffers.
VERTEX_LAYOUT = (("in_position", 3), ("in_normal", 3), ("in_tangent", 4), ("in_uv", 2),
                 ("in_face_normal", 3), ("in_uv_metric", 4))
#: The OpenGL version (``ctx.version_code``) that has tessellation shaders.
TESSELLATION_GL = 400
#: The most segments the tessellator cuts an edge into (GL 4.0's least maximum).
MAX_TESS_LEVEL = 64
#: The most triangles one draw call of the tessellation path is planned to generate
#: (:func:`tessellation_draws`). Mesa's llvmpipe drops whole patches of a larger draw:
#: a two-triangle quad with a 256² height map (32 patches at level 64, about 2^17
#: triangles) lost a fifth of its pixels in one draw and none in draws of 16 patches.
TESSELLATED_PER_DRAW = 1 << 16
DISPLACEMENT_PATHS = ("tessellation", "cpu subdivision")
_TESSELLATION_SHADERS = {"vertex_shader": "displace.vert.glsl",
                         "tess_control_shader": "displace.tesc.glsl",
                         "tess_evaluation_shader": "displace.tese.glsl",
                         "geometry_shader": "displace.geom.glsl"}


def height_range(package: Package) -> tuple[float, float] | None:
    """``(min, max)`` of the package's height map (None without one)."""
    h = package.maps.get("height")
    return None if h is None else (float(h.min()), float(h.max()))


def relief_extent(heights: tuple[float, float] | None, height_scale: float,
                  bias: float = 0.0) -> float:
    """``max |s · h − b|`` over heights ``h`` in ``heights = (min, max)`` (0 without a
    height map or with ``s = 0``): how far the relief leaves the base surface."""
    if heights is None or not height_scale > 0:
        return 0.0
    return max(abs(height_scale * h - bias) for h in heights)


def has_relief(package: Package, bias: float = 0.0) -> bool:
    """Whether the relief ``s · h − b`` of the package's height map is anywhere non-zero
    (a height map, ``height_scale > 0``, and not ``h ≡ b / s``): the ``has_height`` of
    :func:`~invrender.mapping.techniques.resolve_technique` in the viewer. Without
    relief every height technique is exactly normal mapping (and is drawn as it)."""
    return relief_extent(height_range(package), package.height_scale, bias) > 0.0


def vertex_data(mesh: Mesh) -> np.ndarray:
    """``[3F, 19]`` float32: ``mesh`` unindexed, three vertices per triangle (position,
    normal, tangent with handedness, uv, the triangle's face normal — the same at its
    three vertices — and the surface metric ``P``), in :data:`VERTEX_LAYOUT` order."""
    faces = mesh.faces.long()
    fn = face_normals(mesh.positions, faces, mesh.normals)
    per_vertex = torch.cat([mesh.positions.float(), mesh.normals.float(),
                            mesh.tangents.float(), mesh.uvs.float()], 1)[faces.reshape(-1)]
    metric = vertex_uv_metric(mesh).float()[faces.reshape(-1)]
    attrs = torch.cat([per_vertex, fn.float().repeat_interleave(3, 0), metric], 1)
    data = np.ascontiguousarray(attrs.detach().cpu().numpy(), dtype="f4")
    assert data.shape[1] == sum(n for _, n in VERTEX_LAYOUT)
    return data


def vertex_array(ctx: Any, prog: Any, vbo: Any) -> Any:
    """A vertex array of ``prog`` over an interleaved :data:`VERTEX_LAYOUT` buffer (the
    attributes the compiler dropped are skipped)."""
    fmt = " ".join(f"{n}f" if name in prog else f"{4 * n}x" for name, n in VERTEX_LAYOUT)
    names = [name for name, _ in VERTEX_LAYOUT if name in prog]
    return ctx.vertex_array(prog, [(vbo, fmt, *names)])


def can_tessellate(ctx: Any) -> bool:
    """Whether ``ctx`` runs tessellation shaders (OpenGL ≥ 4.0)."""
    return int(getattr(ctx, "version_code", 0) or 0) >= TESSELLATION_GL


def presubdivision_levels(mesh: Mesh, map_size: tuple[int, int],
                          relief: ReliefSettings) -> int:
    """The 1 → 4 splits after which every edge of ``mesh`` needs at most
    :data:`MAX_TESS_LEVEL` segments of ``texels_per_edge`` texels of a ``map_size =
    (H, W)`` map (e.g. 1 for a two-triangle quad with a 128² map and 1 texel per edge)."""
    return subdivision_levels(mesh, map_size, relief.texels_per_edge * MAX_TESS_LEVEL)


def tessellation_draws(mesh: Mesh, map_size: tuple[int, int], texels_per_edge: float,
                       budget: int = TESSELLATED_PER_DRAW) -> tuple[tuple[int, int], ...]:
    """``(first vertex, vertices)`` of the draw calls that together draw ``mesh``'s
    patches (:func:`vertex_data`'s order), consecutive patches grouped while the
    triangles they generate stay within ``budget``: a patch's edges get the levels of
    ``displace.tesc.glsl`` (``ceil(span / texels_per_edge)`` within
    ``[1, MAX_TESS_LEVEL]``) and it makes at most ``n²`` triangles at its largest level
    ``n``; a patch over the budget is drawn alone."""
    faces = mesh.num_faces
    if faces == 0:
        return ()
    level = (face_spans(mesh, map_size) / texels_per_edge).ceil().clamp(1, MAX_TESS_LEVEL)
    draws, first, load = [], 0, 0
    for k, made in enumerate((level * level).long().tolist()):
        if load and load + made > budget:
            draws.append((3 * first, 3 * (k - first)))
            first, load = k, 0
        load += made
    draws.append((3 * first, 3 * (faces - first)))
    return tuple(draws)


def tessellation_stages(defines: Mapping[str, Any] | None = None
                        ) -> dict[str, tuple[str, list[str]]]:
    """``{moderngl stage keyword: (GLSL 400 source, files)}`` of the displacement
    pipeline's vertex, tessellation and geometry stages."""
    defs = {"MAX_TESS_LEVEL": MAX_TESS_LEVEL, **(defines or {})}
    return {stage: assemble_shader(name, defines=defs, version=TESSELLATION_GL)
            for stage, name in _TESSELLATION_SHADERS.items()}


class DisplacedGeometry:
    """The vertex buffer the ``displacement`` technique draws, rebuilt when what it
    depends on changes: for ``"tessellation"`` the pre-subdivided base mesh
    (``texels_per_edge``), for ``"cpu subdivision"`` the displaced mesh (also the
    height scale, the bias and the height map's wrap mode).

    Attributes:
        vbo: the buffer (:data:`VERTEX_LAYOUT`), None before :meth:`update`;
        vertices: its vertex count; draws: ``(first, vertices)`` of its draw calls
        (:func:`tessellation_draws` on the tessellation path, else one);
        path: the path it was built for;
        built: the mesh in the buffer; key: what it was built from.
    """

    def __init__(self, ctx: Any, mesh: Mesh, height: torch.Tensor) -> None:
        if height.ndim == 2:
            height = height[..., None]
        self.ctx, self.mesh, self.height = ctx, mesh, height
        self.vbo: Any = None
        self.vertices = 0
        self.draws: tuple[tuple[int, int], ...] = ()
        self.path: str | None = None
        self.built: Mesh | None = None
        self.key: tuple | None = None
        self._can_shadow: bool | None = None  # of ``built``, computed on first use

    def update(self, path: str, height_scale: float, bias: float, relief: ReliefSettings,
               wrap: str) -> bool:
        """Make :attr:`vbo` the geometry of ``path``; returns whether it was rebuilt."""
        if path not in DISPLACEMENT_PATHS:
            raise ValueError(f"path must be one of {DISPLACEMENT_PATHS}, got {path!r}")
        tpe = float(relief.texels_per_edge)
        key = ((path, tpe) if path == "tessellation" else
               (path, tpe, float(height_scale), float(bias), wrap))
        if key == self.key:
            return False
        size = (int(self.height.shape[0]), int(self.height.shape[1]))
        if path == "tessellation":
            mesh = subdivide(self.mesh, presubdivision_levels(self.mesh, size, relief))
        else:
            mesh = displaced_mesh(self.mesh, self.height.to(self.mesh.positions.dtype),
                                  float(height_scale), float(bias),
                                  subdivision_levels(self.mesh, size, tpe), keep_frame=True,
                                  wrap=wrap)
        data = vertex_data(mesh)
        self.release()
        self.vbo = self.ctx.buffer(data.tobytes())
        self.vertices, self.path, self.key, self.built = len(data), path, key, mesh
        self.draws = (tessellation_draws(mesh, size, tpe) if path == "tessellation"
                      else ((0, len(data)),))
        self._can_shadow = None
        return True

    def can_shadow(self) -> bool:
        """Whether :attr:`built` can shadow itself
        (:func:`~invrender.render.visibility.can_self_shadow`, once per build)."""
        if self._can_shadow is None:
            from invrender.render.visibility import can_self_shadow

            self._can_shadow = can_self_shadow(self.built)
        return self._can_shadow

    def release(self) -> None:
        """Free the buffer."""
        if self.vbo is not None:
            self.vbo.release()
            self.vbo = None
        self.key = None


class Geometry:
    """What a :class:`~invrender.viewer.renderer.Viewer` draws: the package's mesh
    (uploaded once, unindexed) and displacement's :class:`DisplacedGeometry`, with one
    vertex array per program.

    Attributes:
        vbo, vertices: the mesh's buffer and vertex count;
        center, radius: a sphere enclosing the mesh, the radius grown by the height
            scale (the relief can rise that far above it).
    """

    def __init__(self, ctx: Any, package: Package) -> None:
        self.ctx, self.package = ctx, package
        data = vertex_data(package.mesh)
        self.vbo = ctx.buffer(data.tobytes())
        self.vertices = len(data)
        p = package.mesh.positions.double().numpy()
        self.center = 0.5 * (p.min(0) + p.max(0))
        self.radius = float(np.linalg.norm(p - self.center, axis=1).max()) + 1e-6
        self.radius += abs(package.height_scale)
        self._tessellation = can_tessellate(ctx)
        self._displaced: DisplacedGeometry | None = None
        self._caster: DisplacedGeometry | None = None  # displacement's shadow-map geometry
        self._mesh_can_shadow: bool | None = None  # can_self_shadow(mesh), computed once
        self._vaos: dict[tuple, Any] = {}

    def rescale(self, package: Package) -> None:
        """Follow a new height scale (the bound grows with it; the CPU-displaced mesh is
        rebuilt at its next use)."""
        self.radius += abs(package.height_scale) - abs(self.package.height_scale)
        self.package = package

    @property
    def tessellation(self) -> bool:
        """Whether displacement is drawn by tessellation shaders (default: where the
        context has OpenGL 4.0) or by uploading the CPU subdivision; settable."""
        return self._tessellation

    @tessellation.setter
    def tessellation(self, value: bool) -> None:
        if value and not can_tessellate(self.ctx):
            code = int(getattr(self.ctx, "version_code", 0) or 0)
            raise InvrenderError(f"tessellation needs OpenGL 4.0; this context has "
                                 f"{code // 100}.{code // 10 % 10}")
        self._tessellation = bool(value)

    def clip_planes(self, camera: Camera, margin: float = 0.0) -> tuple[float, float]:
        """``(near, far)`` enclosing the bounding sphere grown by ``margin`` (depth along
        the view axis)."""
        w2c = camera.world_to_camera()
        depth = -(w2c[:3, :3] @ self.center + w2c[:3, 3])[2]
        radius = self.radius + margin
        return clip_range(depth - radius, depth + radius)

    def path(self, tech: Technique) -> str:
        """What ``tech`` draws: ``"mesh"``, or displacement's path
        (:data:`DISPLACEMENT_PATHS`)."""
        if not tech.displaces:
            return "mesh"
        return DISPLACEMENT_PATHS[0] if self._tessellation else DISPLACEMENT_PATHS[1]

    def vertex_array(self, key: tuple, prog: Any, tech: Technique, bias: float,
                     settings: RenderSettings) -> tuple[Any, int, tuple[tuple[int, int], ...]]:
        """``(vertex array, primitive, draws)`` of program ``prog`` (cached under
        ``key``, whose last item is :meth:`path`) drawing ``tech``'s geometry with the
        parallax bias ``bias`` and ``settings``."""
        import moderngl

        vbo, draws = self.vbo, ((0, self.vertices),)
        if tech.displaces:
            if self._displaced is None:
                self._displaced = DisplacedGeometry(self.ctx, self.package.mesh,
                                                    self.package.maps["height"])
            if self._displaced.update(key[-1], self.package.height_scale, bias,
                                      settings.relief, settings.texture.wrap):
                for stale in [k for k in self._vaos if k[-1] != "mesh"]:
                    self._vaos.pop(stale).release()
            vbo, draws = self._displaced.vbo, self._displaced.draws
        if key not in self._vaos:
            self._vaos[key] = vertex_array(self.ctx, prog, vbo)
        if key[-1] != DISPLACEMENT_PATHS[0]:
            return self._vaos[key], moderngl.TRIANGLES, draws
        self.ctx.patch_vertices = 3
        return self._vaos[key], moderngl.PATCHES, draws

    def caster(self, tech: Technique, bias: float, settings: RenderSettings
               ) -> DisplacedGeometry | None:
        """What the shadow maps of ``tech`` hold where it is not the mesh itself:
        displacement's displaced mesh (the CPU subdivision, whichever path draws the
        frame); None for the other techniques."""
        if not tech.displaces:
            return None
        if self._caster is None:
            self._caster = DisplacedGeometry(self.ctx, self.package.mesh,
                                             self.package.maps["height"])
        self._caster.update(DISPLACEMENT_PATHS[1], self.package.height_scale, bias,
                            settings.relief, settings.texture.wrap)
        return self._caster

    def can_shadow(self, tech: Technique, bias: float, settings: RenderSettings) -> bool:
        """Whether the geometry ``tech`` draws can shadow itself (cached;
        :func:`~invrender.render.visibility.can_self_shadow`)."""
        caster = self.caster(tech, bias, settings)
        if caster is not None:
            return caster.can_shadow()
        if self._mesh_can_shadow is None:
            from invrender.render.visibility import can_self_shadow

            self._mesh_can_shadow = can_self_shadow(self.package.mesh)
        return self._mesh_can_shadow

    def release(self) -> None:
        """Free the buffers and vertex arrays."""
        for vao in self._vaos.values():
            vao.release()
        self._vaos = {}
        for name in ("_displaced", "_caster"):
            if getattr(self, name) is not None:
                getattr(self, name).release()
                setattr(self, name, None)
        if self.vbo is not None:
            self.vbo.release()
            self.vbo = None
