"""Mapping techniques: one :class:`Technique` declaration each, read by the viewer, the
config's choices and the tests.

A technique decides, for a surface sample seen from a direction, where the maps are
read (the uv) and which normal shades it. Each has a GLSL version (a file under the
viewer's ``shaders/`` defining ``Surface technique(Frame f, vec3 v)``) and a PyTorch
twin (:attr:`Technique.surface`, differentiable with respect to the maps), and the
tests hold the two to the same pictures.

- ``none``: the interpolated normal at the interpolated uv;
- ``normal``: normal mapping, ``n = T n.x + B n.y + N n.z`` (:func:`perturb_normal`);
- ``parallax``: parallax mapping with offset limiting (the lecture notes:
  ``h_n = s·h(uv) − b``, ``offset = h_n · V.xy`` with ``V`` the unit view vector in
  tangent space, no division by ``V.z``), the offset a surface step along ``T, B``
  turned into a uv step by the fragment's metric ``P``
  (:func:`~invrender.mapping.metric.vertex_uv_metric`), then normal mapping there;
- ``steep``, ``pom``, ``relief``: the eye ray marched through the height field
  (:mod:`invrender.mapping.relief`: steep parallax, parallax occlusion mapping, relief
  mapping's linear then binary search), then normal mapping at the hit;
- ``relief_shadow``: relief mapping, and each light sample dimmed by the relief's
  soft self-shadow from the hit (:func:`~invrender.mapping.relief.relief_visibility`);
- ``displacement``: real geometry: the mesh subdivided and its vertices moved by the
  height (:func:`~invrender.mapping.displace.displace`, keeping the base surface's
  frame), shaded with normal mapping (the viewer: tessellation shaders, or the same
  subdivision on the CPU where those are missing).

A technique that needs the height is drawn as normal mapping where there is no height
map or the height scale is 0 (the same image, none of the height-field work).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from invrender.errors import InvrenderError
from invrender.mapping.frame import SurfaceFrame, perturb_normal, to_tangent
from invrender.mapping.relief import HeightRay, height_ray, march
from invrender.shading.settings import ReliefSettings

__all__ = ["Technique", "SurfaceQuery", "SurfaceHit", "SurfaceMapping", "TECHNIQUES",
           "DEFAULT_TECHNIQUES",
           "register_technique", "get_technique", "parallax_uv", "resolve_technique"]

Lookup = Callable[[torch.Tensor], torch.Tensor]
FREQUENCIES = ("flat", "gouraud", "phong")


@dataclass(frozen=True)
class SurfaceQuery:
    """What a technique's PyTorch twin sees of ``N`` samples.

    Attributes:
        uv: ``[N, 2]`` interpolated uv; frame: the interpolated surface frame;
        view_dir: ``[N, 3]`` unit direction to the eye;
        normal_map: ``uv [N, 2] -> [N, 3]`` the tangent-space normal map's lookup;
        height_map: ``uv -> [N, 1]`` the height map's lookup (None: no height map);
        uv_per_world: ``[N, 2, 2]`` the surface metric ``P`` at the samples;
        height_scale: world units of height 1; parallax_bias: the lecture notes' ``b``;
        relief: the marches' layer counts (:class:`ReliefSettings`).
    """

    uv: torch.Tensor
    frame: SurfaceFrame
    view_dir: torch.Tensor
    normal_map: Lookup
    height_map: Lookup | None = None
    uv_per_world: torch.Tensor | None = None
    height_scale: float = 0.0
    parallax_bias: float = 0.0
    relief: ReliefSettings = ReliefSettings()

    def ray(self) -> HeightRay:
        """The eye ray through the relief (:func:`~invrender.mapping.relief.height_ray`)."""
        if self.height_map is None or self.uv_per_world is None:
            raise ValueError("height-field techniques need a height map and the surface metric")
        return height_ray(self.frame, self.view_dir, self.uv, self.uv_per_world,
                          self.height_map, self.height_scale, self.parallax_bias)


@dataclass(frozen=True)
class SurfaceHit:
    """What a technique's PyTorch twin decides for ``N`` samples.

    Attributes:
        uv: ``[N, 2]`` where the maps are read; normal: ``[N, 3]`` unit world shading
            normal; height: ``[N]`` the hit's height above the base surface (world units;
            None: on the base surface), where the self-shadow ray starts.
    """

    uv: torch.Tensor
    normal: torch.Tensor
    height: torch.Tensor | None = None


@dataclass(frozen=True)
class SurfaceMapping:
    """How a renderer draws a surface: the technique, the height field it reads and the
    shading frequency.

    Attributes:
        technique: a key of :data:`TECHNIQUES`.
        height_scale: world units of height 1 (``s``); parallax_bias: ``b``.
        frequency: ``"phong"`` (per sample), ``"gouraud"`` (per vertex) or ``"flat"``
            (per triangle); the height-field techniques need ``"phong"``.
    """

    technique: str = "normal"
    height_scale: float = 0.0
    parallax_bias: float = 0.0
    frequency: str = "phong"

    def __post_init__(self) -> None:
        get_technique(self.technique)
        if self.frequency not in FREQUENCIES:
            raise ValueError(f"frequency must be one of {FREQUENCIES}, got {self.frequency!r}")
        for name in ("height_scale", "parallax_bias"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not (
                    abs(float(value)) < float("inf")):
                raise InvrenderError(f"{name} must be a finite number, got {value!r}")
        if self.height_scale < 0:
            raise InvrenderError(f"height_scale must be >= 0, got {self.height_scale}")


@dataclass(frozen=True)
class Technique:
    """A registered mapping technique.

    Attributes:
        name: the registry key, the config's choice and the screenshot's file name.
        shader: the GLSL file defining ``Surface technique(Frame f, vec3 v)``.
        description: one line for listings.
        surface: the PyTorch twin, ``surface(query) -> SurfaceHit``.
        needs_height: the technique displaces by the height map; without relief it is
            drawn as normal mapping (the same image, none of the height-field work).
        self_shadow: the light samples are dimmed by the relief's self-shadow
            (:func:`~invrender.mapping.relief.relief_visibility`) from the hit.
        displaces: the geometry itself is displaced (subdivided and moved by the height)
            before ``surface`` runs on it.
        march: the eye ray's march through the relief (``"steep"``, ``"pom"`` or
            ``"relief"``, :func:`~invrender.mapping.relief.march`); None: no march.
    """

    name: str
    shader: str
    description: str
    surface: Callable[[SurfaceQuery], SurfaceHit]
    needs_height: bool = False
    self_shadow: bool = False
    displaces: bool = False
    march: str | None = None


TECHNIQUES: dict[str, Technique] = {}
DEFAULT_TECHNIQUES: tuple[str, ...] = ("none", "normal", "parallax", "pom", "relief_shadow",
                                       "displacement")
"""What the viewer screenshots by default: no mapping, normal and parallax mapping, and
the relief techniques (POM, relief with self-shadowing, displacement)."""


def register_technique(technique: Technique) -> Technique:
    """Add a technique to :data:`TECHNIQUES`."""
    if technique.name in TECHNIQUES:
        raise ValueError(f"technique {technique.name!r} is already registered")
    TECHNIQUES[technique.name] = technique
    return technique


def get_technique(name: str) -> Technique:
    """The registered technique ``name``; :class:`InvrenderError` lists the known ones."""
    try:
        return TECHNIQUES[name]
    except KeyError:
        raise InvrenderError(f"unknown mapping technique {name!r}; choose from "
                             f"{', '.join(TECHNIQUES)}") from None


def resolve_technique(name: str, has_height: bool, height_scale: float) -> Technique:
    """The technique drawn for ``name``: ``normal`` where ``name`` needs a height field
    and there is none (no height map, or a zero height scale)."""
    tech = get_technique(name)
    if tech.needs_height and (not has_height or not height_scale > 0):
        return TECHNIQUES["normal"]
    return tech


def parallax_uv(q: SurfaceQuery) -> torch.Tensor:
    """``[N, 2]`` the uv after one parallax step with offset limiting."""
    if q.height_map is None or q.uv_per_world is None:
        raise ValueError("parallax needs a height map and the surface metric")
    v = to_tangent(q.frame, q.view_dir)
    hn = q.height_scale * q.height_map(q.uv)[..., :1] - q.parallax_bias
    offset = hn * v[..., :2]
    return q.uv + (q.uv_per_world @ offset[..., None])[..., 0]


def _none(q: SurfaceQuery) -> SurfaceHit:
    return SurfaceHit(q.uv, q.frame.normal)


def _normal(q: SurfaceQuery) -> SurfaceHit:
    return SurfaceHit(q.uv, perturb_normal(q.frame, q.normal_map(q.uv)))


def _parallax(q: SurfaceQuery) -> SurfaceHit:
    uv = parallax_uv(q)
    return SurfaceHit(uv, perturb_normal(q.frame, q.normal_map(uv)))


def _marched(kind: str) -> Callable[[SurfaceQuery], SurfaceHit]:
    def surface(q: SurfaceQuery) -> SurfaceHit:
        uv, z = march(q.ray(), q.relief, kind)
        return SurfaceHit(uv, perturb_normal(q.frame, q.normal_map(uv)), z)
    return surface


register_technique(Technique("none", "technique_none.glsl",
                             "interpolated vertex normal, no normal or height map", _none))
register_technique(Technique("normal", "technique_normal.glsl",
                             "normal mapping (TBN from the vertex tangent and handedness)",
                             _normal))
register_technique(Technique("parallax", "technique_parallax.glsl",
                             "parallax mapping with offset limiting, then normal mapping",
                             _parallax, needs_height=True))
register_technique(Technique("steep", "technique_steep.glsl",
                             "steep parallax mapping (linear search of the height field)",
                             _marched("steep"), needs_height=True, march="steep"))
register_technique(Technique("pom", "technique_pom.glsl",
                             "parallax occlusion mapping (linear search, interpolation of "
                             "the last two layers)", _marched("pom"), needs_height=True,
                             march="pom"))
register_technique(Technique("relief", "technique_relief.glsl",
                             "relief mapping (linear then binary search)", _marched("relief"),
                             needs_height=True, march="relief"))
register_technique(Technique("relief_shadow", "technique_relief_shadow.glsl",
                             "relief mapping with soft self-shadowing toward each light",
                             _marched("relief"), needs_height=True, self_shadow=True,
                             march="relief"))
register_technique(Technique("displacement", "technique_normal.glsl",
                             "displacement mapping: subdivided, displaced geometry, then "
                             "normal mapping", _normal, needs_height=True, displaces=True))
