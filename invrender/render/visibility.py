"""Visibility: shadow rays from the shading points toward every light sample.

Mitsuba's ``direct`` integrator traces a shadow ray per light sample, so a forward model
without them is exact only for meshes that cannot shadow themselves.
:func:`can_self_shadow` decides that once per mesh (exactly: a mesh whose every vertex
lies on or behind every face's plane — a planar patch, a closed convex solid — cannot
block a ray that leaves a face on its front side, and the horizon rule already covers
rays that leave it on the back). Otherwise :class:`RayOccluder` casts the rays: through
Mitsuba's ray tracer (Embree / Dr.Jit LLVM) when its vectorised variant works, else
by a chunked Möller–Trumbore test in PyTorch (exact, slower). It is an
:data:`~invrender.shading.lights.Occlusion`; with fixed geometry the fit calls it once
per camera and folds the result into its light tables.
"""

from __future__ import annotations

import numpy as np
import torch

from invrender.scene.mesh import Mesh, face_normals
from invrender.shading.lights import IncidentLight

__all__ = ["can_self_shadow", "RayOccluder", "occluder_for"]

_RAY_CHUNK = 1 << 22
_BRUTE_CHUNK = 1 << 24  # ray-triangle pairs per chunk of the PyTorch fallback
# vertex-face pairs above which can_self_shadow tests the convex hull's vertices only
# (below, testing them all is faster than importing scipy and building the hull)
_HULL_ABOVE = 1 << 25


def can_self_shadow(mesh: Mesh, rel_tol: float = 1e-5) -> bool:
    """Whether some part of ``mesh`` can block light from another (False for planar
    patches and closed convex meshes: every vertex within ``rel_tol × diameter`` of or
    behind every face's plane)."""
    p = mesh.positions.detach().double().cpu()
    f = mesh.faces.cpu().long()
    if len(f) == 0:
        return False
    scale = float((p.max(0).values - p.min(0).values).norm()) or 1.0
    cand = p
    if len(p) * len(f) > _HULL_ABOVE:  # only the convex hull's vertices can lie in front
        try:
            from scipy.spatial import ConvexHull

            cand = p[torch.from_numpy(ConvexHull(p.numpy()).vertices)]
        except Exception:  # flat or degenerate point sets: test every vertex
            pass
    # degenerate faces (a UV sphere's pole triangles have two corners at the pole) bound
    # no plane and block nothing: their normalized cross products are rounding noise
    e1, e2 = p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    f = f[torch.linalg.cross(e1, e2, dim=-1).norm(dim=-1) > 1e-12 * scale * scale]
    if len(f) == 0:
        return False
    n = face_normals(p, f, mesh.normals.double().cpu())
    base = p[f[:, 0]]
    step = max(1, (1 << 24) // max(1, len(cand)))
    for i in range(0, len(f), step):
        d = n[i:i + step] @ cand.T - (n[i:i + step] * base[i:i + step]).sum(-1, keepdim=True)
        if float(d.max()) > rel_tol * scale:
            return True
    return False


class RayOccluder:
    """Shadow rays against a mesh: ``occluder(position [N, 3], incident) -> [N, S, 1]``
    (1 where the segment from the point to the light sample is free).

    Args:
        mesh: the occluding geometry (the same mesh the points lie on).
        backend: ``"auto"`` (Mitsuba where its LLVM variant works, else PyTorch),
            ``"mitsuba"`` or ``"torch"``.
    """

    def __init__(self, mesh: Mesh, backend: str = "auto"):
        if backend not in ("auto", "mitsuba", "torch"):
            raise ValueError(f"backend must be 'auto', 'mitsuba' or 'torch', got {backend!r}")
        p = mesh.positions.detach().double().cpu()
        self.scale = float((p.max(0).values - p.min(0).values).norm()) or 1.0
        self.mesh = mesh
        self._scene = None
        if backend in ("auto", "mitsuba"):
            self._scene = _mitsuba_scene(mesh, required=backend == "mitsuba")
        self.backend = "mitsuba" if self._scene is not None else "torch"
        self.rays_cast = 0

    def __call__(self, position: torch.Tensor, incident: IncidentLight) -> torch.Tensor:
        shape = incident.direction.shape  # [N, S, 3]
        live = (incident.radiance.detach().abs().sum(-1).reshape(-1) > 0).cpu()
        idx = torch.nonzero(live).squeeze(1)
        # Mitsuba traces in float32: gather the live rays straight in it
        dtype = torch.float32 if self._scene is not None else torch.float64
        d_ = incident.direction.detach().reshape(-1, 3).cpu()[idx].to(dtype)
        t_ = incident.distance.detach().reshape(-1).cpu()[idx].to(dtype)
        o_ = position.detach().reshape(-1, 3).cpu().to(dtype)[
            torch.div(idx, shape[-2], rounding_mode="floor")]
        eps = 1e-5 * self.scale
        tmax = (t_ - 2 * eps).clamp_min(0.0)
        o_ = o_ + eps * d_  # start off the surface, toward the light
        hit = (self._mitsuba_hits(o_, d_, tmax) if self._scene is not None
               else _torch_hits(self.mesh, o_, d_, tmax))
        free = torch.ones(len(live), dtype=torch.bool)
        free[idx] = ~hit
        self.rays_cast += len(idx)
        out = free.to(incident.radiance.dtype).to(incident.radiance.device)
        return out.view(*shape[:-1], 1)

    def _mitsuba_hits(self, o: torch.Tensor, d: torch.Tensor, tmax: torch.Tensor
                      ) -> torch.Tensor:
        from invrender.data.mitsuba_variant import load_mitsuba

        mi = load_mitsuba()
        out = []
        for i in range(0, len(o), _RAY_CHUNK):
            oo, dd = (x[i:i + _RAY_CHUNK].T.contiguous().numpy() for x in (o, d))
            ray = mi.Ray3f(mi.Point3f(*(mi.Float(oo[k]) for k in range(3))),
                           mi.Vector3f(*(mi.Float(dd[k]) for k in range(3))))
            ray.maxt = mi.Float(tmax[i:i + _RAY_CHUNK].contiguous().numpy())
            out.append(torch.from_numpy(np.asarray(self._scene.ray_test(ray)).astype(bool)))
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.bool)


def _mitsuba_scene(mesh: Mesh, required: bool):
    """A Mitsuba scene holding only ``mesh`` on a vectorised variant, or None."""
    try:
        from invrender.data.mitsuba_scene import mitsuba_mesh
        from invrender.data.mitsuba_variant import load_mitsuba

        mi = load_mitsuba()
        if mi.variant().startswith("scalar"):
            raise RuntimeError("the scalar variant traces one ray per call")
        return mi.load_dict({"type": "scene", "mesh": mitsuba_mesh(mi, mesh, None)})
    except Exception as e:
        if required:
            raise RuntimeError(f"Mitsuba cannot trace the shadow rays: {e}") from None
        return None


def _torch_hits(mesh: Mesh, o: torch.Tensor, d: torch.Tensor, tmax: torch.Tensor
                ) -> torch.Tensor:
    """Möller–Trumbore: ``[M]`` True where the segment ``o + t d``, ``0 < t < tmax``,
    crosses a triangle (float64, chunked over ray-triangle pairs)."""
    p = mesh.positions.detach().double().cpu()
    f = mesh.faces.cpu().long()
    v0, e1, e2 = p[f[:, 0]], p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    hit = torch.zeros(len(o), dtype=torch.bool)
    rays = max(1, _BRUTE_CHUNK // max(1, len(f)))
    for i in range(0, len(o), rays):
        oo, dd, tt = o[i:i + rays, None], d[i:i + rays, None], tmax[i:i + rays, None]
        pv = torch.linalg.cross(dd.expand(-1, len(f), -1), e2[None].expand(len(oo), -1, -1))
        det = (e1[None] * pv).sum(-1)
        ok = det.abs() > 1e-14
        inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
        tv = oo - v0[None]
        u = (tv * pv).sum(-1) * inv
        qv = torch.linalg.cross(tv, e1[None].expand_as(tv))
        v = (dd * qv).sum(-1) * inv
        t = (e2[None] * qv).sum(-1) * inv
        inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < tt)
        hit[i:i + rays] = inside.any(-1)
    return hit


def occluder_for(mesh: Mesh, shadows: str) -> RayOccluder | None:
    """The occluder that ``RenderSettings.shadows`` asks for on ``mesh``: None for
    ``"off"``, and for ``"auto"`` on a mesh that cannot shadow itself."""
    if shadows == "off" or (shadows == "auto" and not can_self_shadow(mesh)):
        return None
    return RayOccluder(mesh)
