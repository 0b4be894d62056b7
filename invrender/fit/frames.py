"""The frames of a split as the fit sees them: grouped by camera (each distinct camera
rasterized once), concatenated into one :class:`~invrender.fit.forward.SampleBatch`
with its precomputed :class:`~invrender.fit.forward.FixedShading`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from invrender.data.dataset import Dataset
from invrender.fit.forward import (
    FixedShading,
    PixelBatch,
    SampleBatch,
    make_batch,
    prepare_fixed,
)
from invrender.fit.geometry import ViewTarget
from invrender.ops.metrics import psnr
from invrender.render.gbuffer import build_gbuffers
from invrender.scene.mesh import Mesh
from invrender.shading.lights import Occlusion
from invrender.shading.settings import RenderSettings

__all__ = ["FrameSet", "RasterizedFrames", "group_by_camera", "rasterize_frames",
           "build_frame_set", "build_views", "masked_psnr"]


def _camera_key(cam) -> tuple:
    return (tuple(np.round(cam.camera_to_world, 9).ravel()), cam.width, cam.height,
            round(cam.fl_x, 6), round(cam.fl_y, 6), round(cam.cx, 6), round(cam.cy, 6),
            cam.pixel_filter)


@dataclass(frozen=True)
class FrameSet:
    """Frames of a split, grouped by camera and flattened into one batch.

    Attributes:
        groups: per camera, its dataset frame indices; coverage: per camera ``[H·W]``
        at the start; images: per camera ``[F, H·W, 3]`` when kept (the re-rasterizing
        path needs them whole).
    """

    batch: SampleBatch
    fixed: FixedShading
    groups: list[list[int]]
    coverage: list[torch.Tensor]
    images: list[torch.Tensor] | None = None

    @property
    def cameras(self) -> int:
        return len(self.groups)

    @property
    def frames(self) -> int:
        return sum(len(g) for g in self.groups)

    @cached_property
    def pixels(self) -> PixelBatch:
        """Every covered pixel as one :class:`PixelBatch` (one object per frame set, so
        what is cached per batch, such as the fit's loss terms, is made once)."""
        return PixelBatch(self.fixed, self.batch.targets, self.batch.frame_valid)


def group_by_camera(dataset: Dataset, frame_ids: list[int]) -> list[list[int]]:
    """``frame_ids`` grouped by their camera (first-seen order)."""
    by_cam: dict[tuple, list[int]] = {}
    for i in frame_ids:
        by_cam.setdefault(_camera_key(dataset.frames[i].camera), []).append(i)
    return list(by_cam.values())


@dataclass(frozen=True)
class RasterizedFrames:
    """A split's cameras rasterized and its images loaded, before the fixed shading
    (which needs the maps' size) is prepared."""

    batch: SampleBatch
    groups: list[list[int]]
    coverage: list[torch.Tensor]
    images: list[torch.Tensor]

    def prepare(self, map_size: tuple[int, int], settings: RenderSettings,
                occlusion: Occlusion | None = None, keep_images: bool = False) -> FrameSet:
        """The :class:`FrameSet` with maps of ``map_size``."""
        return FrameSet(self.batch, prepare_fixed(self.batch, map_size, settings, occlusion),
                        self.groups, self.coverage, self.images if keep_images else None)


def rasterize_frames(dataset: Dataset, mesh: Mesh, frame_ids: list[int],
                     supersample: int, tangent_frame: str = "vertex"
                     ) -> RasterizedFrames | None:
    """Rasterize each distinct camera of ``frame_ids`` once (on the mesh's device) and
    load the images (None for no frames)."""
    if not frame_ids:
        return None
    dev = mesh.positions.device
    lights, targets = [], []
    groups = group_by_camera(dataset, frame_ids)
    gbs = build_gbuffers(mesh, [dataset.frames[g[0]].camera for g in groups], supersample,
                         tangent_frame=tangent_frame)
    for fids in groups:
        lights.append([dataset.frames[i].lights for i in fids])
        targets.append(torch.stack([torch.from_numpy(dataset.load_image(i)).reshape(-1, 3)
                                    for i in fids]).to(dev))
    return RasterizedFrames(make_batch(gbs, groups, lights, targets), groups,
                            [gb.coverage for gb in gbs], targets)


def build_frame_set(dataset: Dataset, mesh: Mesh, frame_ids: list[int],
                    map_size: tuple[int, int], settings: RenderSettings,
                    occlusion: Occlusion | None = None,
                    keep_images: bool = False) -> FrameSet | None:
    """:func:`rasterize_frames`, then the fixed shading for maps of ``map_size``."""
    raster = rasterize_frames(dataset, mesh, frame_ids, settings.supersample,
                              settings.tangent_frame)
    return None if raster is None else raster.prepare(map_size, settings, occlusion,
                                                      keep_images)


def build_views(dataset: Dataset, fs: FrameSet, first_index: int) -> list[ViewTarget]:
    """The re-rasterizing path's cameras of a frame set built with ``keep_images``: per
    camera, its images, the loss mask (pixels fully covered at the start) and the
    dataset's silhouette where a frame has one."""
    if fs.images is None:
        raise ValueError("build_views needs a frame set built with keep_images=True")
    views = []
    dev = fs.images[0].device
    for k, fids in enumerate(fs.groups):
        mask = next((m for m in (dataset.load_mask(i) for i in fids) if m is not None), None)
        views.append(ViewTarget(dataset.frames[fids[0]].camera, first_index + k,
                                [dataset.frames[i].lights for i in fids], fs.images[k],
                                fs.coverage[k] >= 1.0 - 1e-6,
                                None if mask is None else
                                torch.from_numpy(mask).to(dev, torch.float64)))
    return views


def masked_psnr(pred: torch.Tensor, fs: FrameSet) -> float:
    """PSNR (clip to [0, 1], peak 1) over the covered pixels of every real frame."""
    return psnr(pred, fs.batch.targets, fs.batch.frame_valid > 0)
