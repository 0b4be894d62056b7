"""The film filter of a dataset's images where the dataset does not say.

Mitsuba's default film filter is a Gaussian (σ = ½ pixel, cut at 2 pixels); the box
keeps each sample in its own pixel. The two tell themselves apart at the silhouette: a
box-filtered pixel that the mesh does not reach holds the background, while the Gaussian
spreads the lit pixel beside it over it (an empty pixel whose centre lies ½–1 pixel from
the edge gets 2–16 % of its neighbour's radiance). :func:`resolve_film` rasterizes a few
train cameras' coverage at ``8 × 8`` samples per pixel in a few windows around their
silhouettes (so a pixel counted empty is at most 1/64 covered; up to 4 cameras, until
200 lit rim pixels are read), takes their
empty pixels beside a fully covered, lit one ("rim" pixels), and calls the film Gaussian
where most of them hold more than :data:`RIM_SPILL` of their neighbour's radiance. It
keeps the box, as the dataset format says, where there is nothing to read: a background
that is not black, too few rim pixels, or images of a displaced surface (their
silhouette is not the base mesh's). A dataset that declares ``pixel_filter`` (top level
or on any frame) is taken at its word.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from invrender.data.dataset import Dataset
from invrender.render.gbuffer import pixel_coverage
from invrender.scene.mesh import Mesh
from invrender.scene.pixel_filter import BOX, PixelFilter

__all__ = ["FilmChoice", "resolve_film", "with_pixel_filter", "RIM_SPILL", "SPILLED_FRACTION"]

#: A rim pixel counts as spilled onto above this fraction of its neighbour's radiance.
RIM_SPILL = 0.005
#: The Gaussian is chosen where at least this fraction of the rim pixels is spilled onto.
SPILLED_FRACTION = 0.5
_MIN_RIM = 40  # lit rim pixels needed to decide
_ENOUGH_RIM = 200  # lit rim pixels after which no further camera is read
_CAMERAS = 4  # train cameras read at most
_SUPERSAMPLE = 8  # samples per pixel and axis of the rim's coverage
_WINDOWS, _WINDOW = 6, 32  # windows per camera around the silhouette, their size (pixels)
_LIT = 0.05  # a neighbour counts as lit above this fraction of the images' level
_BLACK = 1e-3  # the background counts as black below this fraction of the level


@dataclass(frozen=True)
class FilmChoice:
    """The film filter the fit models, and why (the plan's entry)."""

    pixel_filter: PixelFilter
    reason: str
    rim_pixels: int = 0
    spilled: float = 0.0  # fraction of the rim pixels above RIM_SPILL


def with_pixel_filter(dataset: Dataset, film: PixelFilter) -> Dataset:
    """``dataset`` with every frame's camera given ``film``."""
    frames = [replace(fr, camera=replace(fr.camera, pixel_filter=film)) for fr in dataset.frames]
    return replace(dataset, frames=frames)


def _pool(x: torch.Tensor, k: int) -> torch.Tensor:
    return F.max_pool2d(x[None, None], k, 1, k // 2)[0, 0]


def _camera_rims(dataset: Dataset, mesh: Mesh, fids: list[int]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """For one camera's frames: (rim values, their lit neighbours' values, far background
    values, the covered pixels' mean), each frame's channels summed. The rim is read in
    windows of the image around its silhouette, rasterized at 8 × 8 samples per pixel."""
    cam = dataset.frames[fids[0]].camera
    img = torch.from_numpy(sum(dataset.load_image(i).astype(np.float64) for i in fids)).sum(-1)
    coarse = pixel_coverage(mesh, cam, 2)
    far = (coarse <= 0) & (_pool((coarse > 0).double(), 7) == 0)
    level = float(img[coarse > 0].mean()) if bool((coarse > 0).any()) else 0.0
    edge = torch.nonzero((coarse > 0) & (coarse < 1))
    rims, neighbours = [], []
    for k in np.linspace(0, len(edge) - 1, min(_WINDOWS, len(edge))).round().astype(int):
        h, w = min(_WINDOW, cam.height), min(_WINDOW, cam.width)
        r0 = int(min(max(int(edge[k, 0]) - h // 2, 0), cam.height - h))
        c0 = int(min(max(int(edge[k, 1]) - w // 2, 0), cam.width - w))
        window = replace(cam, width=w, height=h, cx=cam.cx - c0, cy=cam.cy - r0)
        cov = pixel_coverage(mesh, window, _SUPERSAMPLE)
        sub = img[r0:r0 + h, c0:c0 + w]
        inner = (cov >= 1.0 - 1e-9).double()
        rim = (cov <= 0) & (_pool(inner, 3) > 0)
        rims.append(sub[rim].numpy())
        neighbours.append(_pool(sub * inner, 3)[rim].numpy())
    empty = [np.zeros(0)]
    return (np.concatenate(rims or empty), np.concatenate(neighbours or empty),
            img[far].numpy(), level)


def resolve_film(dataset: Dataset, mesh: Mesh) -> tuple[Dataset, FilmChoice]:
    """The dataset with its cameras' film filter, declared or read from the silhouettes
    (module docstring), and the choice with its reason."""
    train = dataset.split["train"]
    if not train:  # the fit says what is wrong with that
        return dataset, FilmChoice(BOX, "box (the format's default): no train frames")
    film = dataset.frames[train[0]].camera.pixel_filter
    if dataset.film_declared:
        return dataset, FilmChoice(film, f"declared by the dataset: {film.to_json()}")
    if dataset.surface != "normal_map":
        return dataset, FilmChoice(BOX, "box (the format's default): the images show a "
                                   "displaced surface, whose silhouette is not the mesh's")
    from invrender.fit.frames import group_by_camera

    groups = group_by_camera(dataset, train)
    order = np.linspace(0, len(groups) - 1, min(_CAMERAS, len(groups))).round().astype(int)
    parts: list[tuple] = []
    for k in order:  # spread over the cameras, until enough lit rim pixels are read
        parts.append(_camera_rims(dataset, mesh, groups[k]))
        level = float(np.mean([p[3] for p in parts]))
        if sum(int((p[1] > _LIT * level).sum()) for p in parts) >= _ENOUGH_RIM:
            break
    far = np.concatenate([p[2] for p in parts])
    if level <= 0:
        return dataset, FilmChoice(BOX, "box (the format's default): the cameras read see "
                                   "no lit surface")
    if len(far) and float(np.quantile(np.abs(far), 0.9)) > _BLACK * level:
        return dataset, FilmChoice(BOX, "box (the format's default): the background is not "
                                   "black, so the silhouettes cannot tell the film's filter; "
                                   "declare 'pixel_filter' if it is not the box")
    rim = np.concatenate([p[0] for p in parts])
    neighbour = np.concatenate([p[1] for p in parts])
    lit = neighbour > _LIT * level
    n = int(lit.sum())
    if n < _MIN_RIM:
        return dataset, FilmChoice(BOX, f"box (the format's default): {n} lit silhouette "
                                   "pixels are too few to tell the film's filter", n)
    ratio = rim[lit] / neighbour[lit]
    spilled = float((ratio > RIM_SPILL).mean())
    median = float(np.median(ratio))
    seen = (f"{100 * spilled:.0f} % of {n} empty pixels beside the lit silhouette hold more "
            f"than {100 * RIM_SPILL:g} % of their neighbour's radiance (median "
            f"{100 * median:.2f} %)")
    if spilled < SPILLED_FRACTION:
        return dataset, FilmChoice(BOX, f"box: {seen}", n, spilled)
    gauss = PixelFilter("gaussian")
    return with_pixel_filter(dataset, gauss), FilmChoice(
        gauss, f"gaussian, stddev 0.5 (Mitsuba's default film): {seen}", n, spilled)
