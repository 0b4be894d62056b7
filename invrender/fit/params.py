"""Map parameterisations: unconstrained tensors → maps in their valid ranges.

Each map is the sum of a multi-resolution pyramid of parameter images (level ``k`` at
``R/2^k``, bilinearly upsampled as ``F.interpolate`` does, by one fixed sparse
product: :func:`~invrender.ops.texture.upsample_operator`), so that Adam moves low
frequencies as fast as high ones — a plain per-texel height converges like a diffusion
through central differences, i.e. very slowly at low frequencies. A level may carry a mask
``[h_k, w_k]`` in ``[0, 1]``: the detail it adds is scaled by the mask, so where the
pixels that see a texel cannot resolve level ``k`` (:mod:`invrender.fit.observation`)
the map keeps only the coarser levels' detail there.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import torch

from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import SurfaceMetric
from invrender.ops.texture import LinearOperator, upsample_operator
from invrender.shading.models import ModelSpec, ParamSpec

__all__ = ["PyramidImage", "MaterialParams", "pyramid_shapes"]


#: The part of each parameter's range a fit starts in or is moved to: a value on (or
#: next to) a bound would sit deep in the sigmoid's flat tail (logit ±9.2 at 1e-4 of the
#: range), further than Adam moves it in a whole fit; within [2 %, 98 %] the logit is
#: at most ±3.9.
MOVABLE = (0.02, 0.98)


def _logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


def _scaled(p: ParamSpec, value: float) -> float:
    """A parameter value in the space the fit moves it in: log for ``p.log`` parameters
    spanning decades (e.g. shininess), linear otherwise."""
    return math.log(value) if p.log else value


def pyramid_shapes(height: int, width: int, levels: int) -> list[tuple[int, int]]:
    """The ``(h_k, w_k)`` of the levels, finest first (``max(1, size >> k)``, stopping
    where a level would repeat the previous one)."""
    shapes: list[tuple[int, int]] = []
    for k in range(levels):
        h, w = max(1, height >> k), max(1, width >> k)
        if shapes and (h, w) == shapes[-1]:
            break
        shapes.append((h, w))
    return shapes


class PyramidImage(torch.nn.Module):
    """A ``[H, W, C]`` image as a sum of upsampled parameter images.

    Args:
        masks: per level ``[h_k, w_k]`` detail masks (None: every level free); the
            coarsest level is never masked.
        upsample: the coarser levels' :func:`~invrender.ops.texture.upsample_operator`
            (built here where None; images of one size can share it).
    """

    def __init__(self, height: int, width: int, channels: int, levels: int, init: float,
                 masks: Sequence[torch.Tensor] | None = None, device=None,
                 upsample: LinearOperator | None = None):
        super().__init__()
        self.size = (height, width)
        shapes = pyramid_shapes(height, width, levels)
        self.levels = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.zeros(1, channels, h, w, device=device))
             for h, w in shapes])
        with torch.no_grad():
            self.levels[-1].fill_(init)
        # the coarser levels' upsampling and sum: one sparse product, forward and backward
        if upsample is None and len(shapes) > 1:
            upsample = upsample_operator(shapes[1:], self.size)
        self._upsample = upsample
        self.masks: list[torch.Tensor | None] = [None] * len(shapes)
        self.factors: list[float] = [1.0] * len(shapes)  # the coarse-to-fine schedule
        # a fixed full-resolution image added to the levels (a starting point found by a
        # search, :meth:`restart_from`); zero until then
        self.register_buffer("base", torch.zeros(1, channels, height, width, device=device))
        if masks is not None:
            self.set_masks(masks)

    def set_masks(self, masks: Sequence[torch.Tensor]) -> None:
        """Replace the detail masks (one ``[h_k, w_k]`` per level; the coarsest's is
        ignored)."""
        shapes = [tuple(x.shape[-2:]) for x in self.levels]
        device = self.levels[0].device
        self.masks = [None] * len(shapes)
        for k in range(len(shapes) - 1):
            m = masks[k]
            if tuple(m.shape) != shapes[k]:
                raise ValueError(f"mask of level {k} is {tuple(m.shape)}, the level is "
                                 f"{shapes[k]}")
            if bool((m < 1).any()):
                self.masks[k] = m.to(device=device, dtype=torch.float32)[None, None]

    def unlock(self, progress: float, span: float) -> None:
        """The coarse-to-fine schedule: at ``progress`` in ``[0, 1]`` of the fit, level
        ``k`` (0 finest) adds its detail with a factor ramping from 0 to 1, coarsest
        first, the finest level fully free from ``progress = span`` on (``span = 0``:
        every level free from the start)."""
        n = len(self.levels)
        if span <= 0 or n == 1:
            self.factors = [1.0] * n
            return
        ramp = span / (n - 1)
        self.factors = [min(max((progress - span + (k + 1) * ramp) / ramp, 0.0), 1.0)
                        for k in range(n - 1)] + [1.0]

    def forward(self) -> torch.Tensor:
        def level(k: int) -> torch.Tensor:
            x = self.levels[k]
            if self.factors[k] != 1.0:
                x = x * self.factors[k]
            return x if self.masks[k] is None else x * self.masks[k]

        out = (level(0) + self.base)[0].permute(1, 2, 0)
        if self._upsample is None:
            return out
        c = out.shape[-1]
        coarse = torch.cat([level(k)[0].permute(1, 2, 0).reshape(-1, c)
                            for k in range(1, len(self.levels))])
        return self._upsample(coarse).view(*self.size, c) + out

    @torch.no_grad()
    def shift(self, delta: torch.Tensor) -> None:
        """Add ``delta [H, W, C]`` (in parameter space) to the image: the base takes it,
        the levels (and their optimiser state) are left as they are."""
        self.base.add_(delta.permute(2, 0, 1)[None].to(self.base.dtype))


class MaterialParams(torch.nn.Module):
    """One pyramid per parameter of a material model, mapped into its range
    ``[lo, hi]`` by a sigmoid, and a height (raw, in units of ``height_scale``); the
    normal map is derived from the height with each texel's own surface metric
    (:func:`~invrender.mapping.height.normal_from_height`), so it is integrable by
    construction.

    Args:
        spec: the model; resolution: ``(H, W)``; levels: pyramid levels.
        height_scale: world units of height 1; metric: the uv layout's metric at
            ``resolution``.
        init: initial values per parameter name (others: ``ParamSpec.default``).
        masks: per-level detail masks shared by every map (see :class:`PyramidImage`).

    ``forward()`` returns ``{param name: [H, W, C], "height": [H, W, 1],
    "normal": [H, W, 3]}``.
    """

    def __init__(self, spec: ModelSpec, resolution: tuple[int, int], levels: int,
                 height_scale: float, metric: SurfaceMetric,
                 init: Mapping[str, float] | None = None,
                 masks: Sequence[torch.Tensor] | None = None, device=None):
        super().__init__()
        h, w = resolution
        if metric.size != (h, w):
            raise ValueError(f"metric is {metric.size}, the maps {resolution}")
        self.spec = spec
        self.height_scale = height_scale
        self.metric = metric.to(device)
        init = dict(init or {})
        unknown = sorted(set(init) - {p.name for p in spec.params})
        if unknown:
            raise ValueError(f"initial values for {unknown}, which model {spec.name!r} does "
                             f"not have; its parameters: {[p.name for p in spec.params]}")
        shapes = pyramid_shapes(h, w, levels)  # every map's: one upsampling operator
        up = upsample_operator(shapes[1:], (h, w)) if len(shapes) > 1 else None
        self.maps = torch.nn.ModuleDict()
        for p in spec.params:
            v = min(max(init.get(p.name, p.default), p.lo), p.hi)
            lo, hi, v = _scaled(p, p.lo), _scaled(p, p.hi), _scaled(p, v)
            t = (v - lo) / (hi - lo) if hi > lo else 0.5
            t = min(max(t, MOVABLE[0]), MOVABLE[1])
            self.maps[p.name] = PyramidImage(h, w, p.channels, levels, _logit(t), masks,
                                             device, up)
        self.height = PyramidImage(h, w, 1, levels, 0.5, masks, device, up)
        self.frozen: set[str] = set()
        self._held_height: tuple[torch.Tensor, torch.Tensor] | None = None

    def set_masks(self, names: Iterable[str], masks: Sequence[torch.Tensor]) -> None:
        """Give the named maps (parameter names, or ``"height"``) their own per-level
        detail masks (:meth:`PyramidImage.set_masks`)."""
        for name in names:
            (self.height if name == "height" else self.maps[name]).set_masks(masks)

    def freeze(self, names: Iterable[str]) -> None:
        """Hold the named maps (parameter names, or ``"height"``, which holds the normal
        map with it) at their current values: no gradient, and the optimiser leaves
        them out (:meth:`trainable`)."""
        for name in names:
            module = self.height if name == "height" else self.maps[name]
            for t in module.parameters():
                t.requires_grad_(False)
            self.frozen.add(name)
        self._held_height = None

    def trainable(self, name: str) -> list[torch.nn.Parameter]:
        """The parameters the optimiser moves for map ``name`` (none when frozen)."""
        module = self.height if name == "height" else self.maps[name]
        return [t for t in module.parameters() if t.requires_grad]

    def _logit_of(self, p: ParamSpec, value: torch.Tensor, bound: float = 1e-4
                  ) -> torch.Tensor:
        lo, hi = _scaled(p, p.lo), _scaled(p, p.hi)
        v = value.clamp(p.lo, p.hi)
        v = torch.log(v) if p.log else v
        t = ((v - lo) / (hi - lo) if hi > lo else torch.full_like(v, 0.5)).clamp(bound, 1 - bound)
        return torch.log(t / (1 - t))

    @torch.no_grad()
    def move_to(self, values: Mapping[str, torch.Tensor], where: torch.Tensor) -> None:
        """Set the named parameter maps to ``values`` (``{name: [H, W, C]}``, in the
        parameters' own units, brought within :data:`MOVABLE` of each range so the fit
        can still move them) at the texels ``where [H, W]`` (bool), leaving every other
        texel, the pyramid levels and the optimiser state as they are."""
        current = self()
        for p in self.spec.params:
            if p.name not in values:
                continue
            target = self._logit_of(p, values[p.name], MOVABLE[0])
            delta = target - self._logit_of(p, current[p.name])
            self.maps[p.name].shift(torch.where(where[..., None], delta,
                                                torch.zeros_like(delta)))

    def unlock(self, progress: float, span: float) -> None:
        """Apply the coarse-to-fine schedule (:meth:`PyramidImage.unlock`) to every map."""
        for img in [*self.maps.values(), self.height]:
            img.unlock(progress, span)

    def forward(self) -> dict[str, torch.Tensor]:
        out = {}
        for p in self.spec.params:
            lo, hi = _scaled(p, p.lo), _scaled(p, p.hi)
            x = lo + (hi - lo) * torch.sigmoid(self.maps[p.name]())
            out[p.name] = torch.exp(x) if p.log else x
        if "height" not in self.frozen:
            out["height"] = self.height()
            out["normal"] = normal_from_height(out["height"], self.height_scale, self.metric)
            return out
        if self._held_height is None:
            with torch.no_grad():
                held = self.height()
                self._held_height = (held, normal_from_height(held, self.height_scale,
                                                              self.metric))
        out["height"], out["normal"] = self._held_height
        return out
