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
  (:func:`~invrender.mapping.metric.vertex_uv_metric`), then normal mapping there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from invrender.errors import InvrenderError
from invrender.mapping.frame import SurfaceFrame, perturb_normal, to_tangent

__all__ = ["Technique", "SurfaceQuery", "TECHNIQUES", "register_technique", "get_technique",
           "parallax_uv"]

Lookup = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class SurfaceQuery:
    """What a technique's PyTorch twin sees of ``N`` samples.

    Attributes:
        uv: ``[N, 2]`` interpolated uv; frame: the interpolated surface frame;
        view_dir: ``[N, 3]`` unit direction to the eye;
        normal_map: ``uv [N, 2] -> [N, 3]`` the tangent-space normal map's lookup;
        height_map: ``uv -> [N, 1]`` the height map's lookup (None: no height map);
        uv_per_world: ``[N, 2, 2]`` the surface metric ``P`` at the samples;
        height_scale: world units of height 1; parallax_bias: the lecture notes' ``b``.
    """

    uv: torch.Tensor
    frame: SurfaceFrame
    view_dir: torch.Tensor
    normal_map: Lookup
    height_map: Lookup | None = None
    uv_per_world: torch.Tensor | None = None
    height_scale: float = 0.0
    parallax_bias: float = 0.0


@dataclass(frozen=True)
class Technique:
    """A registered mapping technique.

    Attributes:
        name: the registry key, the config's choice and the screenshot's file name.
        shader: the GLSL file defining ``Surface technique(Frame f, vec3 v)``.
        description: one line for listings.
        surface: the PyTorch twin, ``surface(query) -> (uv [N, 2], normal [N, 3])``.
        needs_height: the technique displaces by the height map; without relief it is
            drawn as normal mapping (the same image, none of the height-field work).
    """

    name: str
    shader: str
    description: str
    surface: Callable[[SurfaceQuery], tuple[torch.Tensor, torch.Tensor]]
    needs_height: bool = False


TECHNIQUES: dict[str, Technique] = {}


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


def parallax_uv(q: SurfaceQuery) -> torch.Tensor:
    """``[N, 2]`` the uv after one parallax step with offset limiting."""
    if q.height_map is None or q.uv_per_world is None:
        raise ValueError("parallax needs a height map and the surface metric")
    v = to_tangent(q.frame, q.view_dir)
    hn = q.height_scale * q.height_map(q.uv)[..., :1] - q.parallax_bias
    offset = hn * v[..., :2]
    return q.uv + (q.uv_per_world @ offset[..., None])[..., 0]


def _none(q: SurfaceQuery) -> tuple[torch.Tensor, torch.Tensor]:
    return q.uv, q.frame.normal


def _normal(q: SurfaceQuery) -> tuple[torch.Tensor, torch.Tensor]:
    return q.uv, perturb_normal(q.frame, q.normal_map(q.uv))


def _parallax(q: SurfaceQuery) -> tuple[torch.Tensor, torch.Tensor]:
    uv = parallax_uv(q)
    return uv, perturb_normal(q.frame, q.normal_map(uv))


register_technique(Technique("none", "technique_none.glsl",
                             "interpolated vertex normal, no normal or height map", _none))
register_technique(Technique("normal", "technique_normal.glsl",
                             "normal mapping (TBN from the vertex tangent and handedness)",
                             _normal))
register_technique(Technique("parallax", "technique_parallax.glsl",
                             "parallax mapping with offset limiting, then normal mapping",
                             _parallax, needs_height=True))
