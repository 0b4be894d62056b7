"""The per-sample shading core, shared by every PyTorch render path.

For each sample: the surface frame → the mapped normal (normal mapping,
:func:`~invrender.mapping.frame.perturb_normal`) → for each frame the light samples
(:func:`~invrender.shading.lights.gather_incident`: the one horizon rule and the
visibility term are already folded into their weights ``E``) → the model's BRDF → the
sum ``L_o = Σ_j f_r(n, l_j, v) · E_j · max(n·l_j, 0)``. The fit's cached path, its
re-rasterizing path and the direct renderer (:mod:`invrender.render.image`) all call
:func:`shade_texels`; only how the texels are looked up differs. It shades through the
fused native kernel (:mod:`invrender.render.native`) where that applies, else through
the PyTorch kernel below (the reference the native one is tested against).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from invrender.mapping.frame import SurfaceFrame, perturb_normal
from invrender.ops.texture import build_mips, max_minification, sample
from invrender.render.native import native_shade
from invrender.scene.lights import Light
from invrender.shading.brdf import safe_normalize
from invrender.shading.lights import Occlusion, ambient_radiance, gather_incident
from invrender.shading.models import Material, ModelSpec, get_model
from invrender.shading.settings import RenderSettings, TextureFilter

__all__ = ["texel_table", "split_texels", "LightSamples", "SurfacePoints", "shade_texels",
           "eager_kernel", "shade_points", "frame_incident", "classic_ambient", "look_up"]


def texel_table(values: Mapping[str, torch.Tensor], spec: ModelSpec) -> torch.Tensor:
    """``[H·W, C + 3]`` texel table: the model's parameter maps in the order of
    ``spec.params``, then the tangent-space normal map.

    Args:
        values: ``{param name: [H, W, channels], "normal": [H, W, 3]}``.
    """
    missing = [p.name for p in spec.params if p.name not in values] + (
        [] if "normal" in values else ["normal"])
    if missing:
        raise ValueError(f"maps of model {spec.name!r} lack {missing}; got {sorted(values)}")
    parts = [values[p.name] for p in spec.params] + [values["normal"]]
    return torch.cat(parts, dim=-1).reshape(-1, sum(spec.channels()) + 3)


def split_texels(texels: torch.Tensor, spec: ModelSpec) -> tuple[dict[str, torch.Tensor],
                                                                  torch.Tensor]:
    """``({param: [N, C_p]}, tangent-space normal [N, 3])`` from texels ``[N, C + 3]``."""
    params, start = {}, 0
    for p in spec.params:
        params[p.name] = texels[:, start:start + p.channels]
        start += p.channels
    return params, texels[:, start:start + 3]


@dataclass(frozen=True)
class LightSamples:
    """The light of ``F`` frames at ``N`` points, ``K`` samples per frame (padded with
    zero weights).

    Attributes:
        direction, weight: ``[N, F·K, 3]`` unit directions toward the light samples and
            their weights ``E`` (the horizon rule and visibility already applied).
        frames: ``F``.
    """

    direction: torch.Tensor
    weight: torch.Tensor
    frames: int

    @property
    def per_frame(self) -> int:
        """``K``, the light samples of each frame."""
        return int(self.direction.shape[1]) // max(self.frames, 1)

    def rows(self, index) -> LightSamples:
        """The light at the points ``index`` (any index of the leading dimension)."""
        return LightSamples(self.direction[index], self.weight[index], self.frames)


@dataclass(frozen=True)
class SurfacePoints:
    """Where and how ``N`` points are seen: ``position``, ``view_dir`` ``[N, 3]``, the
    unit surface ``frame``, for the horizon rule the ``face_normal`` ``[N, 3]``, and
    each point's sub-pixel sample ``stratum`` ``[N]`` in ``[0, strata)`` (``strata =
    s²`` of the G-buffer they came from: how the lights' samples are dealt out,
    :func:`~invrender.shading.lights.gather_incident`)."""

    position: torch.Tensor
    view_dir: torch.Tensor
    frame: SurfaceFrame
    face_normal: torch.Tensor | None = None
    stratum: torch.Tensor | None = None
    strata: int = 1


def _shade_kernel(texels: torch.Tensor, tangent: torch.Tensor, bitangent: torch.Tensor,
                  normal: torch.Tensor, view_dir: torch.Tensor, light_dir: torch.Tensor,
                  light_scale: torch.Tensor, frames: int, lights: int, model: str,
                  constants: dict[str, float]) -> torch.Tensor:
    """The elementwise part of :func:`shade_texels` on plain tensors (what
    :mod:`invrender.render.compile` fuses)."""
    spec = get_model(model)
    params, nt = split_texels(texels, spec)
    frame = SurfaceFrame(normal, tangent, bitangent)
    n = perturb_normal(frame, nt)
    args = {k: v[:, None] for k, v in params.items()}
    if spec.needs_tangent:
        t = safe_normalize(tangent - n * (n * tangent).sum(-1, keepdim=True))
        args["tangent"] = t[:, None]
    n_ = n[:, None]
    f = spec.brdf(n_, light_dir, view_dir[:, None], **args, **constants)
    cos_l = (n_ * light_dir).sum(-1, keepdim=True).clamp_min(0.0)
    rad = f * light_scale * cos_l
    return rad.view(-1, frames, lights, rad.shape[-1]).sum(2).reshape(-1, frames * 3)


Kernel = Callable[..., torch.Tensor]

#: The PyTorch shading kernel (what :func:`shade_texels` runs where no other applies).
eager_kernel: Kernel = _shade_kernel


def shade_texels(texels: torch.Tensor, frame: SurfaceFrame, view_dir: torch.Tensor,
                 light: LightSamples, material: Material, kernel: Kernel | None = None
                 ) -> torch.Tensor:
    """Per-point radiance ``[N, F·3]`` of ``F`` frames:
    ``L_o = Σ_j f_r(n, l_j, v) · E_j · max(n·l_j, 0)`` with the mapped normal ``n``.

    Args:
        texels: ``[N, C + 3]`` looked-up parameters and tangent-space normal
            (:func:`texel_table` order).
        frame: the unit surface frame; view_dir: ``[N, 3]`` unit direction to the eye.
        light: the frames' light samples at the points.
        kernel: the elementwise kernel (default: the native one where it applies,
            :mod:`invrender.render.native`, else :data:`eager_kernel`;
            :mod:`invrender.render.compile` has compiled ones).
    """
    if kernel is None:
        out = native_shade(texels, frame, view_dir, light, material)
        if out is not None:
            return out
    return (_shade_kernel if kernel is None else kernel)(
        texels, frame.tangent, frame.bitangent, frame.normal, view_dir, light.direction,
        light.weight, light.frames, light.per_frame, material.model, dict(material.constants))


def frame_incident(frame_lights: Sequence[Sequence[Light]], points: SurfacePoints,
                   settings: RenderSettings, occlusion: Occlusion | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per point and frame, the light sample directions and weights (the horizon rule
    of the points' interpolated and face normals,
    :func:`~invrender.shading.lights.gather_incident`).

    Args:
        frame_lights: per frame, the lights that were on.
    Returns:
        ``(light_dir, light_scale)``, both ``[N, F, K, 3]`` (``K`` = the most light
        samples of any frame; padding has zero weight). Differentiable with respect to
        the inputs.
    """
    sets = [gather_incident(lights, points.position, points.frame.normal, settings,
                            face_normal=points.face_normal, occlusion=occlusion,
                            stratum=points.stratum, strata=points.strata)
            for lights in frame_lights]
    k = max([s.direction.shape[-2] for s in sets] + [1])
    pad = torch.nn.functional.pad
    light_dir = torch.stack([pad(s.direction, (0, 0, 0, k - s.direction.shape[-2]))
                             for s in sets], 1)
    light_scale = torch.stack([pad(s.radiance, (0, 0, 0, k - s.radiance.shape[-2]))
                               for s in sets], 1)
    return light_dir, light_scale


def shade_points(material: Material, texels: torch.Tensor, points: SurfacePoints,
                 lights: Sequence[Light], settings: RenderSettings,
                 occlusion: Occlusion | None = None) -> torch.Tensor:
    """Radiance ``[N, 3]`` toward the viewer of points under ``lights`` (one frame):
    :func:`frame_incident` then :func:`shade_texels`.

    Args:
        texels: ``[N, C + 3]`` parameters and tangent-space normal
            (:func:`texel_table` order).
    """
    light_dir, light_scale = frame_incident([lights], points, settings, occlusion)
    n = len(texels)
    light = LightSamples(light_dir.reshape(n, -1, 3), light_scale.reshape(n, -1, 3), 1)
    return shade_texels(texels, points.frame, points.view_dir, light, material)


def classic_ambient(lights: Sequence[Light], diffuse: torch.Tensor) -> torch.Tensor | None:
    """The lecture notes' ambient term ``L_a · ρ_d`` ``[N, C]`` of the non-zero ambient
    lights (None when there is none), for ``RenderSettings.ambient == "classic"``."""
    amb = ambient_radiance(lights, diffuse)
    return None if amb is None else diffuse * amb


def look_up(image: torch.Tensor | Sequence[torch.Tensor], uv: torch.Tensor,
            uv_grad: torch.Tensor | None, texture: TextureFilter) -> torch.Tensor:
    """``[N, C]`` values of ``image [H, W, C]`` (or its pyramid, a list of levels) at
    ``uv [N, 2]``: prefiltered over the footprints ``uv_grad [N, 4]`` as ``texture``
    says where some sample is minified, bilinear at level 0 otherwise (and always
    without ``uv_grad``). Differentiable with respect to the image and ``uv``."""
    levels = [image] if isinstance(image, torch.Tensor) else list(image)
    size = tuple(levels[0].shape[:2])
    minified = (texture.mip != "none" and uv_grad is not None and len(uv)
                and max_minification(uv_grad.detach(), size) > 1.0)
    if not minified:
        return sample(levels[0], uv, filter="linear", wrap=texture.wrap)
    if len(levels) == 1:
        levels = build_mips(levels[0])
    return sample(levels, uv, uv_grad, filter="linear", mip=texture.mip, wrap=texture.wrap,
                  max_anisotropy=texture.max_anisotropy)
