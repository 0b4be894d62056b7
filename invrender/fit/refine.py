"""The fit's re-rasterizing path (``fit.geometry.refine_cameras`` / ``refine_vertices``):
every step rasterizes the train cameras again with the current poses and vertices and
shades them through the shared core (:func:`invrender.fit.geometry.render_view`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from invrender.data.dataset import Dataset
from invrender.fit.adam import Adam
from invrender.fit.frames import build_views
from invrender.fit.geometry import (
    GeometryParams,
    ViewTarget,
    render_view,
    soft_silhouette,
    texel_levels,
)
from invrender.fit.losses import image_loss
from invrender.ops.metrics import psnr
from invrender.render.core import texel_table

if TYPE_CHECKING:
    from invrender.fit.loop import Fitter

__all__ = ["RefinePath"]


class RefinePath:
    """Geometry parameters, the views to re-rasterize and the losses over them."""

    def __init__(self, fitter: Fitter, dataset: Dataset):
        self.fitter = fitter
        cfg = fitter.cfg.geometry
        cams = [dataset.frames[g[0]].camera for g in fitter.camera_groups]
        self.geometry = GeometryParams(fitter.mesh, cams, cfg.refine_vertices,
                                       cfg.refine_cameras)
        self.views = build_views(dataset, fitter.train, 0)
        self.test_views: list[ViewTarget] = []
        if fitter.test is not None:
            self.test_views = build_views(dataset, fitter.test, fitter.train.cameras)

    def render_views(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]
                     ) -> list[torch.Tensor]:
        """Re-rasterize ``views`` with the current geometry: per view ``[F, H·W, 3]``."""
        f = self.fitter
        levels = texel_levels(texel_table(maps, f.spec), f.resolution,
                              f.cfg.render.texture.mip)
        positions = self.geometry.positions()
        normals = self.geometry.normals(positions)
        out = [render_view(self.geometry, v, levels, f.material, f.cfg.render, positions,
                           normals, f.occlusion)[0] for v in views]
        f.rasterizations += len(views)
        return out

    def views_psnr(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]) -> float:
        """PSNR (clip to [0, 1]) over the loss pixels of every frame of ``views``."""
        with torch.no_grad():
            imgs = self.render_views(views, maps)
            pred = torch.cat([img[:, v.mask].reshape(-1, 3) for v, img in zip(views, imgs,
                                                                             strict=True)])
            want = torch.cat([v.targets[:, v.mask].reshape(-1, 3) for v in views])
        return psnr(pred, want)

    def views_loss(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]
                   ) -> torch.Tensor:
        """The image loss over the loss pixels of every frame of ``views`` (mean over
        pixels, frames and channels)."""
        cfg = self.fitter.cfg.loss
        total, count = 0.0, 0
        for v, img in zip(views, self.render_views(views, maps), strict=True):
            per = image_loss(img[:, v.mask], v.targets[:, v.mask], cfg.kind,
                             self.fitter.loss_scale, reduce=False)
            total = total + per.sum()
            count += per.numel()
        return total / max(count, 1)

    def loss(self, maps: dict[str, torch.Tensor]) -> torch.Tensor:
        f, cfg = self.fitter, self.fitter.cfg.geometry
        loss = self.views_loss(self.views, maps)
        with_masks = [v for v in self.views if v.silhouette is not None]
        if cfg.silhouette_weight > 0 and with_masks:
            sil = sum(((soft_silhouette(self.geometry, v, cfg.silhouette_sigma)
                        - v.silhouette) ** 2).mean() for v in with_masks)
            loss = loss + cfg.silhouette_weight * sil / len(with_masks)
            f.rasterizations += len(with_masks)
        if cfg.refine_vertices and cfg.vertex_smoothness > 0:
            loss = loss + cfg.vertex_smoothness * self.geometry.smoothness()
        return loss

    def image_scores(self, maps: dict[str, torch.Tensor], suffix: str) -> dict[str, float]:
        return {f"psnr_{name}{suffix}": self.views_psnr(views, maps)
                for name, views in (("train", self.views), ("test", self.test_views))
                if views}

    def align_test_cameras(self, maps: dict[str, torch.Tensor]) -> dict[str, float]:
        """Refine the held-out cameras' poses against their images with the fitted maps
        and geometry frozen (``fit.geometry.test_pose_steps`` Adam steps), so that the
        held-out PSNR scores the maps rather than the held-out poses' calibration error
        (the protocol of pose-refining NeRFs). Returns the PSNR before the alignment."""
        cfg = self.fitter.cfg.geometry
        if not (cfg.refine_cameras and self.test_views and cfg.test_pose_steps > 0):
            return {}
        before = {"psnr_test_before_alignment": self.views_psnr(self.test_views, maps)}
        geo = self.geometry
        rows = torch.tensor([v.index for v in self.test_views], device=geo.rotation.device)
        rot = geo.rotation.detach()[rows].clone().requires_grad_(True)
        tr = geo.translation.detach()[rows].clone().requires_grad_(True)
        opt = Adam([{"params": [rot, tr]}], lr=cfg.lr)
        frozen = {k: m.detach() for k, m in maps.items()}
        for _ in range(cfg.test_pose_steps):
            opt.zero_grad(set_to_none=True)
            geo.pose_override = {int(r): (rot[k], tr[k]) for k, r in enumerate(rows)}
            try:
                self.views_loss(self.test_views, frozen).backward()
            finally:
                geo.pose_override = {}
            opt.step()
        with torch.no_grad():
            geo.rotation[rows] = rot.detach()
            geo.translation[rows] = tr.detach()
        return before
