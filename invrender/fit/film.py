"""The film filter of a dataset's images where the dataset does not say.

Mitsuba's default film filter is a Gaussian (σ = ½ pixel, cut at 2 pixels); the box
keeps each sample in its own pixel. The two tell themselves apart at the silhouette: a
box-filtered pixel that the mesh does not reach holds the background, while the Gaussian
spreads the lit pixel beside it over it (an empty pixel whose centre lies ½–1 pixel from
the edge gets 2–16 % of its neighbour's radiance). :func:`resolve_film` rasterizes a few
train cameras' coverage at ``8 × 8`` samples per pixel in windows around their
silhouettes (so a pixel counted empty is at most 1/64 covered; up to 4 cameras, until
200 lit rim pixels are read), takes their empty pixels beside a fully covered, lit one
("rim" pixels), and calls the film Gaussian where most of them hold more than
:data:`RIM_SPILL` of their neighbour's radiance.

The Gaussian's width is then the one of :data:`_STDDEVS` whose predicted rim (the share
of each rim pixel's filter weight on the mesh, over its covered neighbours' share, from
the same 8 × 8 samples) is nearest the images' (median absolute difference). Mitsuba's
default 0.5 stays unless another width halves that error (:data:`_CLEARLY`): a curved
silhouette darkens toward its edge (the light and the view graze it), which the uniform
radiance of the prediction does not, and reads a little narrow (``sphere_flash`` through
σ = 0.5: 0.4, at 0.69 times 0.5's error). Mitsuba's Gaussian at σ = 0.3 and 0.8 read as
0.3 and 0.8; a tent of radius 1 or 1.5 as the Gaussian of about its variance, 0.4 and 0.6.

The box stays, as the dataset format says, where there is nothing to read: a background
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
from invrender.fit.frames import group_by_camera
from invrender.render.gbuffer import pixel_coverage, sample_hits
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
#: The Gaussian's widths (pixels) the rim is matched against; 0.5 is Mitsuba's default.
_STDDEVS = (0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 1.0, 1.2)
_CLEARLY = 0.5  # another width replaces 0.5 where its median error is below this share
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


def _around(x: torch.Tensor) -> torch.Tensor:
    """``[h, w]`` the sum over each pixel's 3 × 3 neighbourhood."""
    ones = torch.ones(1, 1, 3, 3, dtype=x.dtype, device=x.device)
    return F.conv2d(x[None, None], ones, padding=1)[0, 0]


def _covered_mean(x: torch.Tensor, inner: torch.Tensor) -> torch.Tensor:
    """``[h, w]`` the mean of ``x`` over each pixel's fully covered (``inner``) 3 × 3
    neighbours."""
    return _around(x * inner) / _around(inner).clamp(min=1)


def _spill(hits: torch.Tensor, rim: torch.Tensor, inner: torch.Tensor, film: PixelFilter
           ) -> np.ndarray:
    """At the ``rim`` pixels (``[h, w]`` bool), what a film with ``film`` predicts for
    the rim's value over its mean fully covered (``inner``) neighbour's, for a uniform
    radiance on the mesh, from the ``[h·S, w·S]`` sample hits (``S = _SUPERSAMPLE``). The
    neighbours near the edge lose some of their own weight too, which the ratio keeps.
    The separable filter runs along each axis in turn."""
    S = _SUPERSAMPLE
    reach = int(np.ceil(film.support - 0.5))
    t = (np.arange(-reach * S, (reach + 1) * S) + 0.5) / S - 0.5  # from the pixel's centre
    k = torch.from_numpy(film.weight(t) / film.weight(t).sum()).float().view(1, 1, -1).to(
        hits.device)
    x = F.conv1d(hits.float()[:, None], k, stride=S, padding=reach * S)  # [h·S, 1, w]
    x = F.conv1d(x[:, 0].T.contiguous()[:, None], k, stride=S, padding=reach * S)  # [w, 1, h]
    value = x[:, 0].T.double()
    return (value / _covered_mean(value, inner).clamp(min=1e-12))[rim].numpy()


def _camera_rims(dataset: Dataset, mesh: Mesh, fids: list[int]) -> dict:
    """For one camera's frames, each frame's channels summed: the rim pixels' values
    (``rim``), their brightest and their mean fully covered neighbour (``neighbour``,
    ``mean``), per window its sample hits and rim (``windows``, for :func:`_spill`), the
    far background's values (``far``) and the covered pixels' mean (``level``). The rim is
    read in windows of the image around its silhouette, rasterized at 8 × 8 samples per
    pixel."""
    cam = dataset.frames[fids[0]].camera
    img = torch.from_numpy(sum(dataset.load_image(i).astype(np.float64) for i in fids)).sum(-1)
    coarse = pixel_coverage(mesh, cam, 2)
    far = (coarse <= 0) & (_pool((coarse > 0).double(), 7) == 0)
    level = float(img[coarse > 0].mean()) if bool((coarse > 0).any()) else 0.0
    edge = torch.nonzero((coarse > 0) & (coarse < 1))
    out: dict[str, list] = {"rim": [], "neighbour": [], "mean": [], "windows": []}
    for k in np.linspace(0, len(edge) - 1, min(_WINDOWS, len(edge))).round().astype(int):
        h, w = min(_WINDOW, cam.height), min(_WINDOW, cam.width)
        r0 = int(min(max(int(edge[k, 0]) - h // 2, 0), cam.height - h))
        c0 = int(min(max(int(edge[k, 1]) - w // 2, 0), cam.width - w))
        window = replace(cam, width=w, height=h, cx=cam.cx - c0, cy=cam.cy - r0)
        hits = sample_hits(mesh, window, _SUPERSAMPLE)
        cov = hits.view(h, _SUPERSAMPLE, w, _SUPERSAMPLE).double().mean((1, 3))
        sub = img[r0:r0 + h, c0:c0 + w]
        inner = (cov >= 1.0 - 1e-9).double()
        rim = (cov <= 0) & (_pool(inner, 3) > 0)
        out["rim"].append(sub[rim].numpy())
        out["neighbour"].append(_pool(sub * inner, 3)[rim].numpy())
        out["mean"].append(_covered_mean(sub, inner)[rim].numpy())
        out["windows"].append((hits, rim, inner))
    cat = {k: np.concatenate(out[k]) if out[k] else np.zeros(0)
           for k in ("rim", "neighbour", "mean")}
    return {**cat, "windows": out["windows"], "far": img[far].numpy(), "level": level}


def _stddev(observed: np.ndarray, predicted: np.ndarray) -> tuple[float, float, float]:
    """``(stddev, its median error, Mitsuba's default's)``: the candidate width whose
    predicted spill is nearest the observed (median absolute difference), Mitsuba's
    default 0.5 unless another is clearly nearer (:data:`_CLEARLY`)."""
    errors = np.median(np.abs(predicted - observed[None]), axis=1)
    default = _STDDEVS.index(0.5)
    best = int(np.argmin(errors))
    if errors[best] >= _CLEARLY * errors[default]:
        best = default
    return _STDDEVS[best], float(errors[best]), float(errors[default])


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
    groups = group_by_camera(dataset, train)
    order = np.linspace(0, len(groups) - 1, min(_CAMERAS, len(groups))).round().astype(int)
    parts: list[dict] = []
    for k in order:  # spread over the cameras, until enough lit rim pixels are read
        parts.append(_camera_rims(dataset, mesh, groups[k]))
        level = float(np.mean([p["level"] for p in parts]))
        if sum(int((p["neighbour"] > _LIT * level).sum()) for p in parts) >= _ENOUGH_RIM:
            break
    far = np.concatenate([p["far"] for p in parts])
    if level <= 0:
        return dataset, FilmChoice(BOX, "box (the format's default): the cameras read see "
                                   "no lit surface")
    if len(far) and float(np.quantile(np.abs(far), 0.9)) > _BLACK * level:
        return dataset, FilmChoice(BOX, "box (the format's default): the background is not "
                                   "black, so the silhouettes cannot tell the film's filter; "
                                   "declare 'pixel_filter' if it is not the box")
    rim, neighbour, mean = (np.concatenate([p[k] for p in parts])
                            for k in ("rim", "neighbour", "mean"))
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
    windows = [w for p in parts for w in p["windows"]]
    predicted = np.stack([np.concatenate([_spill(*w, PixelFilter("gaussian", stddev=sd))
                                          for w in windows]) for sd in _STDDEVS])
    sd, err, err_default = _stddev(rim[lit] / np.maximum(mean[lit], 1e-30), predicted[:, lit])
    gauss = PixelFilter("gaussian", stddev=sd)
    width = ("Mitsuba's default film" if sd == 0.5 else "the width whose spill is nearest: "
             f"{100 * err:.2f} % off, 0.5's {100 * err_default:.2f} %")
    return with_pixel_filter(dataset, gauss), FilmChoice(
        gauss, f"gaussian, stddev {sd:g} ({width}): {seen}", n, spilled)
