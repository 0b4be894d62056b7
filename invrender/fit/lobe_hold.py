"""The hold of the lobe parameters at the start of a fit, and when its search is made.

The lobe (roughness, shininess, …) is held at its initial values while the normals and
the diffuse colour settle, so misplaced highlights do not push it into a saturated local
minimum; at the end of the hold the per-texel search
(:func:`~invrender.fit.lobe_search.lobe_search`) sets it and it is released. The hold
ends at the first of:

- ``fit.optim.lobe_delay`` of the planned steps;
- ``fit.optim.lobe_delay_steps`` steps, where set;
- the held fit's plateau: the mean loss of the last window (whole epochs of the pixel
  batches, at least 10 steps) less than ``fit.optim.lobe_plateau`` below the window
  before. Waiting past it buys nothing.

The longer the hold, the better the normals the search reads, as long as the held lobe
is close enough for the normals to improve. Where it is far off (a flash beside the
camera, a lobe much narrower than the initial one) the normals bend to absorb its
highlights instead, and the searched fit gets worse as the hold goes on (``atlas_obj``:
the best searched cost rises from step 8 on, the normals go from 3.5° to 7.9°). So the
search is also made once early, after the first window (where the hold is planned to
last at least three), and that state is kept; at the end of the hold, where the early
search fitted the same pixels clearly better than the one made now, the fit returns to
the early state and takes the early search. With ``fit.optim.lobe_early_hold`` the rest
of the hold holds the lobe at what the early search found, so the normals settle under
lobes near their own rather than under the initial one: better where the initial lobe
is far off (``quad_flash``, 200 fixed steps: normals 2.77° → 2.36°, held-out 25.7 →
28.1 dB), worse where it is close and the early normals are not yet settled (the demo:
44.3 → 41.7 dB), so it is off by default. No search is made where no texel is trusted
to move (well observed, the lobe included, at the search's scale: where the maps are
minified, blocks of texels a pixel sees, :func:`search_level`).

The first search reads normals that are still settling, so some texels take a wrong
basin: a broad lobe whose diffuse-like glow, with a darker diffuse colour, absorbs the
misplaced highlights of a narrow one (``quad_flash``: 3–6 % of the texels at roughness
≈ 1 where the truth is ≈ 0.14, growing to 6–10 % as their neighbours follow). The fit
cannot leave it by gradient. So the search is made again (``fit.optim.lobe_researches``
times, at the released fit's plateaus or, where it keeps improving, at equal parts of
the rest of the plan), once the normals have settled, and moves every trusted texel
whose best candidate fits its own pixels better than the current maps
(:data:`RESEARCH_MARGIN`); not where the budget left is short (:data:`RESEARCH_ROOM`).
Before each, the lobe outliers (a texel's lobe far from its neighbourhood's) take their
neighbourhood's lobe and diffuse colour (:mod:`invrender.fit.lobe_outliers`,
``fit.optim.lobe_outliers``), and the re-search decides where they stay. The early
search makes no test against the diffuse term alone (``MoveTest.bare`` None): it is
made while the held lobe is far off, and a texel whose pixels
show no highlight is better at a narrow lobe than under the held one's glow, which
bends the normals (``atlas_obj``, fixed 1000 steps: normals 2.75° with the test, 2.28°
without; the later searches keep it: ``blob_area``'s roughness 0.132 without it, 0.107
with it).
A re-search reads enough of the pixel batches for the median observed texel to be seen
:data:`RESEARCH_PIXELS` times (:meth:`LobeHold.research_batches`; the first search reads
one batch). With margin 0 a texel moves wherever its best candidate, its diffuse colour
solved on the pixels read, fits them better than the current maps, which were fitted to
all of them; on few pixels per texel it moves on their noise (``blob_area``: nine
batches of 1.2 pixels per texel, Monte Carlo noise in the images; 60 s, seeds 0/1/2,
well-observed roughness 0.146/0.151/0.146 from one batch, 0.142/0.137 from four, as the
rule reads, 0.139/0.129/0.133 from all nine). Where one batch shows each texel often
enough, reading more moves fewer texels out of wrong basins (``quad_flash``, 5.8 pixels
per texel in one of three batches: 0.141/0.114/0.129 from one batch, 0.133/0.141/0.141
from all three). Each re-search is kept. Judging one by the train loss two windows
later, against the window before it, undid useful ones: on ``sphere_flash`` at 60 s all
three were undone, for roughness 0.206 and 34.9 dB held-out, against 0.152 and 39.3 dB
with them kept. Their loss is back at its level before them after two windows and
below it after three, while the fit without them improves too, so no short window tells
them apart.
"""

from __future__ import annotations

import copy
import math
import time
from typing import TYPE_CHECKING

import torch

from invrender.fit.forward import PixelBatch, pixel_union
from invrender.fit.lobe_outliers import lobe_outliers
from invrender.fit.lobe_search import FIRST_MOVES, LobeFound, MoveTest, lobe_search
from invrender.fit.observation import block_confidences, search_level

if TYPE_CHECKING:
    from invrender.fit.loop import Fitter

__all__ = ["LobeHold", "EARLY_BETTER", "RESEARCH_MARGIN", "RESEARCH_PIXELS", "RESEARCH_ROOM",
           "SEARCH_BLUR", "search_level"]

#: The early search is taken where its cost is below this fraction of the late one's.
EARLY_BETTER = 0.97

#: The margin of the searches made again after the first (``lobe_search``'s ``margin``):
#: with the normals settled, a texel moves wherever a candidate fits it better (where
#: the lobe is informative: the spread test stays).
RESEARCH_MARGIN = 0.0

#: A re-search reads enough of the pixel batches for the median observed texel to be
#: seen this many times (pixels counted as :class:`Observation` counts them).
RESEARCH_PIXELS = 4.0

#: A search is made again only where the plan has this many times a re-search's duration
#: left (a short budget spends its time on steps).
RESEARCH_ROOM = 5.0

#: The search's cost blur, in texels, where the median observed texel is seen by a pixel
#: or more; ``2^k`` times it at :func:`search_level` ``k``.
SEARCH_BLUR = 1.5


def _snapshot(f: Fitter) -> dict:
    """``{params, opt}``: copies of the fit's maps and optimiser state to return to."""
    return {"params": copy.deepcopy(f.params.state_dict()),
            "opt": copy.deepcopy(f.opt.state_dict())}


def _restore(f: Fitter, snapshot: dict) -> None:
    """Return the fit to a :func:`_snapshot` (its maps and optimiser state)."""
    f.params.load_state_dict(snapshot["params"])
    f.opt.load_state_dict(snapshot["opt"])


class LobeHold:
    """The hold's state: when it ended, the search made, the early snapshot."""

    def __init__(self) -> None:
        self.release_step: int | None = None  # the step the hold ended
        self.search_step: int | None = None
        self.search_changed = 0
        self.searched = False
        self.returned_to: int | None = None  # the step of the early state taken instead
        self.early: dict | None = None  # {step, found, params, opt}
        self.costs: list[float] = []  # the searches' costs, early then late
        self.researches: list[tuple[int, int]] = []  # (step, texels moved) of each re-search
        self.outliers: list[tuple[int, int]] = []  # (step, lobe outliers reset) before each
        self.search_seconds = 0.0  # the first search's duration (one batch of pixels)
        self.research_seconds = 0.0  # the last re-search's
        self._pixels: PixelBatch | None = None  # what the re-searches read

    # -- when -----------------------------------------------------------------------
    @staticmethod
    def window(f: Fitter) -> int:
        """Steps per loss window: whole epochs of the pixel batches, at least 10."""
        n = max(len(f.batches), 1)
        return n * math.ceil(10 / n)

    @staticmethod
    def _plateau(f: Fitter, since: int = 0) -> bool:
        """Whether the mean loss of the last window is less than ``lobe_plateau`` below
        the window before, both after step ``since``."""
        fraction, w = f.cfg.optim.lobe_plateau, LobeHold.window(f)
        if fraction <= 0 or len(f.losses) - since < 2 * w:
            return False
        recent, before = sum(f.losses[-w:]) / w, sum(f.losses[-2 * w:-w]) / w
        return recent > (1.0 - fraction) * before

    def released(self, f: Fitter) -> bool:
        """Whether the hold is over; records the step it ended: at ``lobe_delay`` of the
        planned steps, at ``lobe_delay_steps`` or at the held fit's plateau. It never
        resumes: a plan revised upwards (the compiled kernel taking over) does not hold
        a searched lobe again."""
        if self.release_step is None:
            cap = f.cfg.optim.lobe_delay_steps
            if (f._progress() >= f.cfg.optim.lobe_delay or (cap > 0 and f.step >= cap)
                    or self._plateau(f)):
                self.release_step = f.step
        return self.release_step is not None

    def _searchable(self, f: Fitter) -> bool:
        o = f.cfg.optim
        return not (not o.lobe_search or o.lobe_delay <= 0 or f.refine is not None
                    or f.lobe_reason)

    def _early_due(self, f: Fitter) -> bool:
        """The early search is made after the first window, where the hold is planned to
        last at least three (a shorter hold leaves the normals no time to bend)."""
        w, o = self.window(f), f.cfg.optim
        planned = f.planned_steps or f.cfg.stop.max_steps
        return (not self.costs and o.lobe_early_search
                and f.step >= w and o.lobe_delay * planned >= 3 * w)

    # -- the search -----------------------------------------------------------------
    @staticmethod
    def _trust(f: Fitter, k: int) -> torch.Tensor:
        """``[H, W]`` bool: the texels a search may move: well observed, lobe included,
        at the search's scale ``k`` (:func:`search_level`; the confidences of each
        texel's block of ``2^k × 2^k`` texels, :func:`block_confidences`)."""
        conf, lobe = block_confidences(f.observation, k, f.cfg.priors.confidence_pixels)
        trust = conf > 0.5
        if lobe is not None:
            trust &= lobe > 0.5
        return trust

    def _search(self, f: Fitter, pixels: PixelBatch | None = None,
                moves: MoveTest = FIRST_MOVES) -> LobeFound | None:
        """The search over ``pixels`` (default: the step's first batch), moving texels
        where ``moves`` says; None where it cannot move a texel (no texel trusted) or
        the model is not searchable."""
        k = search_level(f.observation)
        trust = self._trust(f, k)
        if not bool(trust.any()):
            return None
        if pixels is None:
            pixels = f.batches[0] if f.batches else f.train.pixels
        blur = SEARCH_BLUR * 2 ** k
        with torch.no_grad():
            return lobe_search(pixels, f.params(), f.material, f.resolution,
                               (f.cfg.loss.kind, f.loss_scale), trust=trust,
                               moves=moves, blur=blur)

    @staticmethod
    def research_batches(f: Fitter) -> int:
        """How many of the pixel batches a re-search reads: the fewest whose share of the
        pixels shows the median observed texel :data:`RESEARCH_PIXELS` times (all of them
        at most; 1 without batches)."""
        n, obs = max(len(f.batches), 1), f.observation
        if n == 1 or not bool(obs.observed.any()):
            return 1
        per_batch = obs.median_pixels / n
        return min(n, max(1, math.ceil(RESEARCH_PIXELS / max(per_batch, 1e-9))))

    def _reset_outliers(self, f: Fitter) -> int:
        """Move the trusted lobe outliers to their neighbourhood's lobe and diffuse colour
        (:func:`~invrender.fit.lobe_outliers.lobe_outliers`); returns how many moved."""
        trust = self._trust(f, search_level(f.observation))
        with torch.no_grad():
            values, where = lobe_outliers(f.params(), f.spec, trust)
            if bool(where.any()):
                f.params.move_to(values, where)
        return int(where.sum())

    def _research_pixels(self, f: Fitter) -> PixelBatch:
        """The pixels a re-search reads (:meth:`research_batches` of the batches, as one;
        made at the first re-search, then kept)."""
        if self._pixels is None:
            b = self.research_batches(f)
            if not f.batches or b >= len(f.batches):
                self._pixels = f.train.pixels
            elif b == 1:
                self._pixels = f.batches[0]
            else:
                self._pixels = pixel_union(f.train.batch, f.train.fixed, f.batches[:b])
        return self._pixels

    def _research_seconds(self, f: Fitter) -> float:
        """A re-search's expected duration: the last one's, else the first search's
        times the batches it reads."""
        return self.research_seconds or self.search_seconds * self.research_batches(f)

    def _research_due(self, f: Fitter) -> bool:
        """A search again, while re-searches remain and at least a window of the plan is
        left to use it: at a plateau after the last search, or where the ``k`` of them
        split the plan after the search into ``k + 1`` equal parts."""
        k, done = f.cfg.optim.lobe_researches, len(self.researches)
        if self.search_step is None or done >= k:
            return False
        planned = f.planned_steps or f.cfg.stop.max_steps
        if planned - f.step < self.window(f):
            return False
        last = self.researches[-1][0] if self.researches else self.search_step
        due = self.search_step + (done + 1) * (planned - self.search_step) / (k + 1)
        if not (f.step >= due or self._plateau(f, since=last)):
            return False
        # last: the expected duration reads the observation's median (not every step)
        budget = f.cfg.stop.time_budget_s
        return not (budget > 0
                    and budget - f.elapsed < RESEARCH_ROOM * self._research_seconds(f))

    def before_step(self, f: Fitter) -> None:
        """Make the early search after the first window; at the end of the hold, the
        search (the early one, returning to its state, where it fitted clearly better);
        then the re-searches (:meth:`_research_due`)."""
        if not self._searchable(f):
            return
        if self.searched:
            if self._research_due(f):
                t0 = time.perf_counter()
                reset = self._reset_outliers(f) if f.cfg.optim.lobe_outliers else 0
                found = self._search(f, self._research_pixels(f),
                                     MoveTest(margin=RESEARCH_MARGIN))
                self.research_seconds = time.perf_counter() - t0
                assert found is not None  # the first search found trusted texels
                f.params.move_to(found.values, found.moved)
                self.researches.append((f.step, int(found.moved.sum())))
                self.outliers.append((f.step, reset))
            return
        ended = self.released(f)
        if not ended and self._early_due(f):
            found = self._search(f, moves=MoveTest(bare=None))
            if found is None:  # nothing to search: neither now nor at the end
                self.searched = True
                return
            self.costs.append(found.cost)
            self.early = {"step": f.step, "found": found, **_snapshot(f)}
            if f.cfg.optim.lobe_early_hold:  # the rest of the hold holds its lobe
                f.params.move_to(found.values, found.moved)
            return
        if not ended:
            return
        self.searched = True
        t0 = time.perf_counter()
        found = self._search(f)
        self.search_seconds = time.perf_counter() - t0
        if found is None:
            return
        self.costs.append(found.cost)
        early = self.early
        if early is not None and early["found"].cost < EARLY_BETTER * found.cost:
            _restore(f, early)
            found, self.returned_to = early["found"], early["step"]
        self.early = None
        f.params.move_to(found.values, found.moved)
        self.search_step = f.step
        self.search_changed = int(found.moved.sum())

    # -- checkpoints ----------------------------------------------------------------
    def state_dict(self) -> dict:
        early = None
        if self.early is not None:
            e = self.early
            early = {**e, "found": {"values": e["found"].values, "moved": e["found"].moved,
                                    "cost": e["found"].cost}}
        return {"release_step": self.release_step, "search_step": self.search_step,
                "search_changed": self.search_changed, "searched": self.searched,
                "returned_to": self.returned_to, "early": early, "costs": self.costs,
                "researches": [list(r) for r in self.researches],
                "outliers": [list(r) for r in self.outliers],
                "search_seconds": self.search_seconds,
                "research_seconds": self.research_seconds}

    def load_state_dict(self, state: dict) -> None:
        self.release_step = state.get("release_step")
        self.search_step = state.get("search_step")
        self.search_changed = int(state.get("search_changed", 0))
        self.searched = bool(state.get("searched", False))
        self.returned_to = state.get("returned_to")
        self.costs = list(state.get("costs", []))
        self.researches = [(int(s), int(m)) for s, m in state.get("researches", [])]
        self.outliers = [(int(s), int(m)) for s, m in state.get("outliers", [])]
        self.search_seconds = float(state.get("search_seconds", 0.0))
        self.research_seconds = float(state.get("research_seconds", 0.0))
        early = state.get("early")
        if early is not None:
            early = {**early, "found": LobeFound(**early["found"])}
        self.early = early
