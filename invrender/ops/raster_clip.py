"""Clipping of clip-space triangles against the near (and, for the rare pieces behind
the eye, the far) plane, for the rasterizers (:mod:`invrender.ops.raster`,
:mod:`invrender.ops.soft_raster`): sub-triangles that keep their parent's id."""

from __future__ import annotations

import torch


def _plane_distance(v: torch.Tensor, plane: int) -> torch.Tensor:
    """Signed distance (inside ≥ 0) of clip-space points ``[..., 4]`` to the near
    (``plane = 1``: ``z + w``) or far (``plane = −1``: ``w − z``) plane."""
    return v[..., 3] + plane * v[..., 2]


def _lerp_in_out(v_in: torch.Tensor, v_out: torch.Tensor, plane: int) -> torch.Tensor:
    """Where the clip-space segment from an inside to an outside vertex meets the plane.
    Computed from the (inside, outside) pair alone, so the two triangles that share an
    edge get bit-identical points (watertight after clipping)."""
    d_in = _plane_distance(v_in, plane)
    d_out = _plane_distance(v_out, plane)
    t = d_in / (d_in - d_out)
    return v_in + t[:, None] * (v_out - v_in)


def _clip_plane(v: torch.Tensor, plane: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip triangles ``v [N, 3, 4 + A]`` (clip space, then any attributes that are
    interpolated along with it, e.g. parent barycentrics) against the near or far plane.

    Returns ``(tris [M, 3, 4], parent [M])``: the triangles entirely inside unchanged,
    those that cross the plane as one or two sub-triangles with the parent's winding (a
    Sutherland–Hodgman polygon, fanned), those entirely outside dropped.
    """
    dev = v.device
    inside = _plane_distance(v, plane) >= 0
    n_in = inside.sum(1)
    full = torch.nonzero(n_in == 3).squeeze(1)
    out_v, out_p = [v[full]], [full]
    k3 = torch.arange(3, device=dev)
    for count in (1, 2):
        idx = torch.nonzero(n_in == count).squeeze(1)
        if idx.numel() == 0:
            continue
        ins = inside[idx]
        # Rotate (winding kept) so that the odd vertex out comes first.
        first = (ins if count == 1 else ~ins).long().argmax(1)
        perm = (first[:, None] + k3) % 3
        va, vb, vc = v[idx].gather(1, perm[..., None].expand(-1, -1, v.shape[-1])).unbind(1)
        if count == 1:  # a inside: polygon (a, I_ab, I_ac)
            out_v.append(torch.stack([va, _lerp_in_out(va, vb, plane),
                                      _lerp_in_out(va, vc, plane)], 1))
            out_p.append(idx)
        else:  # a outside: polygon (I_ba, b, c, I_ca) → two triangles
            i_b = _lerp_in_out(vb, va, plane)
            i_c = _lerp_in_out(vc, va, plane)
            out_v += [torch.stack([i_b, vb, vc], 1), torch.stack([i_b, vc, i_c], 1)]
            out_p += [idx, idx]
    return torch.cat(out_v), torch.cat(out_p)


def _clip_triangles(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip ``v [N, 3, 4]`` to the part that can be seen: against the near plane, then,
    for the (rare) pieces that still have a vertex at ``w ≤ 0`` (which lies beyond the
    far plane), against the far plane too. Returns ``(tris [M, 3, 4], parent [M])``, all
    with ``w > 0``; the far plane of the others is left to the per-pixel depth test."""
    if not bool(((v[..., 2] + v[..., 3] < 0) | (v[..., 3] <= 0)).any()):
        return v, torch.arange(v.shape[0], device=v.device)
    v, parent = _clip_plane(v, 1)
    bad = (v[..., 3] <= 0).any(1)
    if bool(bad.any()):
        fv, fp = _clip_plane(v[bad], -1)
        v = torch.cat([v[~bad], fv])
        parent = torch.cat([parent[~bad], parent[bad][fp]])
        good = (v[..., 3] > 0).all(1)
        v, parent = v[good], parent[good]
    return v, parent
