"""The learning rate over a fit: a cosine from ``lr`` to ``lr · lr_final_factor`` over
the planned steps, and the anneal a plateau starts.

A long budget plans a long, slow cosine, so the fit reaches its plateau while the rate
is still high: Adam then jitters at a noise floor set by the rate, not by the data.
Stopping there (``fit.stop.tolerance``) leaves the maps that floor's error: on
``quad_flash`` a 300-s budget's loss was flat from step ~390 on, with the rate at 97 %
of ``lr``, and the convergence test stopped it at step 606 (rate 93 %) with the normals
at 3.3°, where a 60-s budget, whose cosine had ended, was at 2.3°. So a plateau found
while the rate is well above its final value starts an anneal instead: the rate falls
from where it is to the final one along a half cosine over :data:`ANNEAL_WINDOWS`
convergence windows (``fit.stop.patience`` steps each), and the fit stops "converged"
at its end. A plateau at a rate already near the final one stops the fit at once, as
before.

The anneal does not undo the steps taken at the high rate, so the plan is also never
longer than ``fit.stop.max_steps`` (1000 by default) whatever the budget: on the
generalization suite's 300-s budget, ~4000 planned steps (the limit lifted) stopped
``quad_flash`` at ~700 steps with its normals at 2.6–2.8°, and a 1000-step plan reached
1.6°; of the other five scenes three were better and two within 4 % (README, "The
step limit").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["cosine", "Anneal", "ANNEAL_WINDOWS", "ANNEAL_ABOVE", "batch_rate_scale"]

#: The anneal lasts this many convergence windows.
ANNEAL_WINDOWS = 2

#: A plateau anneals where the rate is above this multiple of its final value.
ANNEAL_ABOVE = 1.5


def batch_rate_scale(pixels: float, batches: int, reference: float) -> float:
    """The factor on ``fit.optim.lr`` for steps that each shade one of ``batches`` pixel
    batches: ``min(1, sqrt(pixels / reference))``, with ``pixels`` those a batch shows
    the median observed texel in (or, where the maps are minified, its resolvable
    block; :meth:`~invrender.fit.observation.Observation.batch_pixels`). This is Adam's
    square-root scaling of the rate with the batch size (Malladi et al., "On the SDEs
    and Scaling Rules for Adaptive Gradient Algorithms", NeurIPS 2022): Adam steps
    every texel by about the rate whatever the size of its gradient, so a texel that a
    batch shows in one or two pixels takes full steps on their noise, and at the rate
    the demo was tuned for (4.3 pixels per batch) the maps wander (README, "The rate
    and the batches"). One batch (every pixel in every step: no sampling noise), no
    observed texel or ``reference`` 0 keep ``lr``."""
    if batches <= 1 or reference <= 0 or pixels <= 0 or pixels >= reference:
        return 1.0
    return math.sqrt(pixels / reference)


def cosine(progress: float, lr: float, final: float) -> float:
    """The rate at ``progress`` in ``[0, 1]`` of the plan: ``lr`` to ``lr · final``."""
    return lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


@dataclass
class Anneal:
    """An anneal from step ``start``, over ``steps`` steps, from rate ``lr`` to
    ``final``."""

    start: int
    steps: int
    lr: float
    final: float

    @property
    def end(self) -> int:
        """The step it ends at (the fit stops there)."""
        return self.start + self.steps

    def rate(self, step: int) -> float:
        """The rate at ``step``."""
        p = min(max(step - self.start, 0) / max(self.steps, 1), 1.0)
        return self.final + (self.lr - self.final) * 0.5 * (1 + math.cos(math.pi * p))

    def state_dict(self) -> dict:
        return {"start": self.start, "steps": self.steps, "lr": self.lr, "final": self.final}

    @classmethod
    def from_state(cls, state: dict | None) -> Anneal | None:
        return None if not state else cls(int(state["start"]), int(state["steps"]),
                                           float(state["lr"]), float(state["final"]))
