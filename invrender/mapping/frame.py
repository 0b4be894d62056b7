"""The tangent frame of a surface point and normal mapping.

Conventions (DESIGN.md, glTF): ``T`` is ``∂p/∂u`` made orthogonal to the interpolated
normal ``N``; ``B = w · (N × T)`` with the handedness sign ``w`` stored per vertex, so
``B`` points toward decreasing ``v`` (the normal map's ``+Y``); a tangent-space normal
``n`` maps to ``n.x T + n.y B + n.z N``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from invrender.shading.brdf import safe_normalize

__all__ = ["SurfaceFrame", "surface_frame", "perturb_normal", "to_tangent"]


@dataclass(frozen=True)
class SurfaceFrame:
    """An orthonormal frame per point.

    Attributes:
        normal, tangent, bitangent: ``[..., 3]`` unit ``N``, ``T``, ``B``.
    """

    normal: torch.Tensor
    tangent: torch.Tensor
    bitangent: torch.Tensor

    def rows(self, index) -> SurfaceFrame:
        """The frames of the points ``index`` (any index of the leading dimension)."""
        return SurfaceFrame(self.normal[index], self.tangent[index], self.bitangent[index])


def surface_frame(normal: torch.Tensor, tangent: torch.Tensor) -> SurfaceFrame:
    """The frame from an interpolated (not necessarily unit) normal ``[..., 3]`` and a
    tangent ``[..., 4]`` (``xyz = ∂p/∂u``, ``w`` = handedness sign)."""
    if normal.shape[-1:] != (3,) or tangent.shape[-1:] != (4,):
        raise ValueError(f"normal must be [..., 3] and tangent [..., 4], got "
                         f"{tuple(normal.shape)} and {tuple(tangent.shape)}")
    n = safe_normalize(normal)
    t3 = tangent[..., :3]
    t = safe_normalize(t3 - n * (n * t3).sum(-1, keepdim=True))
    sign = torch.where(tangent[..., 3:4] < 0, -1.0, 1.0).to(n.dtype)
    return SurfaceFrame(n, t, sign * torch.linalg.cross(n, t, dim=-1))


def perturb_normal(frame: SurfaceFrame, tangent_normal: torch.Tensor) -> torch.Tensor:
    """Normal mapping: the unit world normal ``[..., 3]`` of the tangent-space normal
    ``[..., 3]`` (renormalised first, so bilinearly filtered map values may be given)."""
    nt = safe_normalize(tangent_normal)
    return safe_normalize(nt[..., 0:1] * frame.tangent + nt[..., 1:2] * frame.bitangent
                          + nt[..., 2:3] * frame.normal)


def to_tangent(frame: SurfaceFrame, direction: torch.Tensor) -> torch.Tensor:
    """World direction ``[..., 3]`` → tangent space ``(·T, ·B, ·N)`` ``[..., 3]``."""
    return torch.stack([(direction * frame.tangent).sum(-1),
                        (direction * frame.bitangent).sum(-1),
                        (direction * frame.normal).sum(-1)], -1)
