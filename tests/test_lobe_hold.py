"""When the lobe's hold ends and which search the fit takes (``invrender.fit.lobe_hold``):
the held fit's plateau ends it early; the early search's state is returned to only where
it fitted clearly better; a resumed fit repeats an uninterrupted one across it."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

import invrender.fit.lobe_hold as lobe_hold
from invrender.config import FitConfig, OptimConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.lobe_hold import LobeHold
from invrender.fit.lobe_search import FIRST_MOVES, LobeFound
from invrender.fit.loop import Fitter
from invrender.fit.observation import Observation
from tests.fit_utils import interrupted_fit
from tests.synthetic import write_torch_dataset


def fit_config(steps: int, **optim) -> FitConfig:
    return FitConfig(compile=False, checkpoint_every=5,
                     stop=StopConfig(max_steps=steps, time_budget_s=0.0, tolerance=0.0),
                     optim=OptimConfig(**optim))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return read_dataset(write_torch_dataset(tmp_path_factory.mktemp("hold") / "ds"))


def test_the_plateau_ends_the_hold_and_off_keeps_lobe_delay(dataset, tmp_path):
    """With a plateau fraction no window can beat, the hold ends at the first step where
    two windows exist (2 × 10 steps without pixel batches); at 0 it lasts lobe_delay."""
    cfg = fit_config(40, lobe_delay=0.9, lobe_plateau=0.99, lobe_early_search=False)
    m = Fitter(dataset, cfg, tmp_path / "plateau").run(progress=False)
    assert m["lobe_release_step"] == 20 and m["lobe_search_step"] == 20
    cfg = fit_config(40, lobe_delay=0.9, lobe_plateau=0.0, lobe_early_search=False)
    m = Fitter(dataset, cfg, tmp_path / "delay").run(progress=False)
    assert m["lobe_release_step"] == m["lobe_search_step"] == 36  # 36/39 >= 0.9
    assert len(m["lobe_search_costs"]) == 1


@pytest.mark.parametrize("early_hold", [False, True])
@pytest.mark.parametrize("costs, returns", [((1.0, 2.0), True), ((1.0, 1.01), False)])
def test_the_early_state_is_taken_only_where_its_search_fitted_clearly_better(
        dataset, tmp_path, monkeypatch, costs, returns, early_hold):
    """The early search (step 10) keeps the state before it; with ``lobe_early_hold``
    its lobe is also held for the rest of the hold (a second move, at step 10)."""
    f = Fitter(dataset, fit_config(40, lobe_delay=0.8, lobe_plateau=0.0,
                                   lobe_early_hold=early_hold), tmp_path / "fit")
    scripted, seen = list(costs), []

    def search(pixels, maps, material, size, loss, trust=None, **margins):
        seen.append({k: v.detach().clone() for k, v in maps.items()})
        return LobeFound({}, torch.zeros(size, dtype=torch.bool), scripted.pop(0))

    monkeypatch.setattr(lobe_hold, "lobe_search", search)
    at_move = []
    move = f.params.move_to
    monkeypatch.setattr(f.params, "move_to", lambda values, where: (
        at_move.append({k: v.detach().clone() for k, v in f.params().items()}),
        move(values, where)))
    m = f.run(progress=False)
    assert len(seen) == 2 and not scripted and len(at_move) == 1 + early_hold
    early, late = seen
    assert m["lobe_search_costs"] == list(costs)
    assert m["lobe_search_from_step"] == (10 if returns else None)
    for name in ("albedo", "height"):
        if early_hold:
            torch.testing.assert_close(at_move[0][name], early[name], rtol=0, atol=0)
        taken = early if returns else late
        torch.testing.assert_close(at_move[-1][name], taken[name], rtol=0, atol=0)
    assert not torch.equal(early["albedo"], late["albedo"])  # the fit moved in between


def test_the_hold_does_not_resume_when_the_plan_grows(dataset, tmp_path, monkeypatch):
    """A time-budget plan revised upwards after the search (the compiled kernel taking
    over) brings progress back under lobe_delay: the searched lobe keeps learning."""
    f = Fitter(dataset, fit_config(40, lobe_delay=0.5, lobe_plateau=0.0,
                                   lobe_early_search=False), tmp_path / "fit")
    f.planned_steps = 10
    while f.hold.search_step is None:
        f._one_step()
    assert f.hold.search_step == 5
    f.planned_steps = 100  # progress 6/99 < 0.5 again
    f._set_lr()
    lobe = [g for g in f.opt.param_groups if "delay" in g]
    assert lobe and all(g["lr"] > 0 for g in lobe)


def test_no_early_search_for_a_short_hold_and_no_search_without_trusted_texels(
        dataset, tmp_path):
    """A hold planned shorter than three windows (0.8 × 30 < 30 steps) gets the late
    search only; where no texel's lobe is well observed, no search at all."""
    m = Fitter(dataset, fit_config(30, lobe_delay=0.8, lobe_plateau=0.0),
               tmp_path / "short").run(progress=False)
    assert len(m["lobe_search_costs"]) == 1 and m["lobe_search_step"] == 24
    f = Fitter(dataset, fit_config(30, lobe_delay=0.8, lobe_plateau=0.0), tmp_path / "none")
    f.observation = replace(f.observation,
                            lobe_confidence=torch.zeros_like(f.observation.confidence))
    m = f.run(progress=False)
    assert m["lobe_search_step"] is None and m["lobe_search_costs"] == []


def test_resume_across_the_early_search_repeats_the_uninterrupted_fit(dataset, tmp_path,
                                                                     monkeypatch):
    """The early state is part of the checkpoint: interrupted between the early search
    (step 10) and the end of the hold, the resumed fit ends as the whole one."""
    cfg = fit_config(40, lobe_delay=0.8, lobe_plateau=0.0)
    whole = Fitter(dataset, cfg, tmp_path / "whole").run(progress=False)
    interrupted_fit(dataset, cfg, tmp_path / "r", 17, monkeypatch)  # after checkpoint 15
    again = Fitter(dataset, cfg, tmp_path / "r").run(resume=True, progress=False)
    for k in ("lobe_search_step", "lobe_search_from_step", "lobe_search_costs",
              "albedo_rmse", "roughness_rmse", "psnr_train"):
        assert again[k] == whole[k], k


def test_the_lobe_is_searched_again_after_the_release(dataset, tmp_path, monkeypatch):
    """``lobe_researches`` (2) more searches split the plan after the first (step 12 of
    60) into equal parts (steps 28 and 44), each moving wherever a candidate fits better
    (margin 0) and kept; none with ``lobe_researches=0``, none with less than a window
    left."""
    calls = []

    def search(pixels, maps, material, size, loss, trust=None, moves=FIRST_MOVES, **_):
        calls.append(moves.margin)
        return LobeFound({}, torch.ones(size, dtype=torch.bool), 1.0)

    monkeypatch.setattr(lobe_hold, "lobe_search", search)
    cfg = fit_config(60, lobe_delay=0.2, lobe_plateau=0.0, lobe_early_search=False,
                     lobe_researches=2)
    m = Fitter(dataset, cfg, tmp_path / "again").run(progress=False)
    assert m["lobe_search_step"] == 12
    assert m["lobe_researches"] == [[28, 256], [44, 256]]  # every texel of 16² moved
    assert calls == [0.25, lobe_hold.RESEARCH_MARGIN, lobe_hold.RESEARCH_MARGIN]
    calls.clear()
    cfg = replace(cfg, optim=replace(cfg.optim, lobe_researches=0))
    m = Fitter(dataset, cfg, tmp_path / "once").run(progress=False)
    assert m["lobe_researches"] == [] and calls == [0.25]
    calls.clear()
    cfg = fit_config(20, lobe_delay=0.2, lobe_plateau=0.0, lobe_early_search=False,
                     lobe_researches=2)
    m = Fitter(dataset, cfg, tmp_path / "short").run(progress=False)
    # searched at 4; the parts end at 9.3 and 14.7, with 10 and 5 steps left: one fits
    assert m["lobe_researches"] == [[10, 256]] and len(calls) == 2


def test_resume_across_a_research_repeats_the_uninterrupted_fit(dataset, tmp_path,
                                                              monkeypatch):
    """The re-searches made are part of the checkpoint: a fit interrupted after the
    first (step 28) makes only the second when resumed, and ends as the whole one."""
    cfg = fit_config(60, lobe_delay=0.2, lobe_plateau=0.0, lobe_early_search=False,
                     lobe_researches=2)
    whole = Fitter(dataset, cfg, tmp_path / "whole").run(progress=False)
    assert [s for s, _ in whole["lobe_researches"]] == [28, 44]
    interrupted_fit(dataset, cfg, tmp_path / "r", 32, monkeypatch)  # after checkpoint 30
    again = Fitter(dataset, cfg, tmp_path / "r").run(resume=True, progress=False)
    for k in ("lobe_search_step", "lobe_researches", "albedo_rmse", "roughness_rmse",
              "psnr_train"):
        assert again[k] == whole[k], k


@pytest.mark.parametrize("wanted", ["one", "two", "all"])
def test_a_research_reads_the_batches_that_show_each_texel_often_enough(
        dataset, tmp_path, monkeypatch, wanted):
    """Where the fit shades its pixels in batches, the first search ranks its candidates
    on the first batch; each re-search on the fewest batches whose share of the pixels
    shows the median observed texel ``RESEARCH_PIXELS`` times (as one batch: the first
    ones, every pixel of them once), all of them at most; the room the plan needs for a
    re-search is the first search's duration times the batches it reads."""
    seen = []

    def search(pixels, maps, material, size, loss, trust=None, moves=FIRST_MOVES, **_):
        seen.append((moves.margin, pixels))
        return LobeFound({}, torch.ones(size, dtype=torch.bool), 1.0)

    monkeypatch.setattr(lobe_hold, "lobe_search", search)
    cfg = fit_config(60, lobe_delay=0.2, lobe_plateau=0.0, lobe_early_search=False,
                     lobe_researches=2, samples_per_step=3_000)
    f = Fitter(dataset, cfg, tmp_path / "batches")
    n, obs = len(f.batches), f.observation
    assert n >= 3
    per_batch = float(obs.pixels[obs.observed].median()) / n
    read = {"one": 1, "two": 2, "all": n}[wanted]
    monkeypatch.setattr(lobe_hold, "RESEARCH_PIXELS", (read - 0.5) * per_batch
                        if wanted != "all" else 100 * n * per_batch)
    assert f.hold.research_batches(f) == read
    m = f.run(progress=False)
    assert m["lobe_research_batches"] == read and len(seen) == 3
    assert seen[0] == (0.25, f.batches[0])
    margins, batches = zip(*seen[1:], strict=True)
    assert margins == (lobe_hold.RESEARCH_MARGIN,) * 2 and batches[0] is batches[1]
    if wanted == "all":
        assert batches[0] is f.train.pixels
    elif wanted == "one":
        assert batches[0] is f.batches[0]
    else:
        want = torch.sort(torch.cat([b.pixels for b in f.batches[:2]])).values
        assert torch.equal(batches[0].pixels, want)
    f.hold.research_seconds, f.hold.search_seconds = 0.0, 0.5
    assert f.hold._research_seconds(f) == 0.5 * read


def _observation(pixels: torch.Tensor, frames: float = 3.0, informative: float = 0.5
                 ) -> Observation:
    """Observation statistics of texels each seen by ``pixels`` in ``frames`` lit
    frames, their lobe shown by ``informative`` of it (κ = 1)."""
    pf = pixels * frames
    conf = (1.0 - torch.exp(-pf)) * pixels.clamp(0.0, 1.0)
    zeros = torch.zeros_like(pixels)
    return Observation(pixels, pf, zeros, zeros, zeros, conf, informative * conf)


@pytest.mark.parametrize("per_texel, level", [(2.0, 0), (1.0, 0), (0.3, 1), (0.064, 2),
                                              (0.0, 0)])
def test_the_search_level_is_the_least_block_a_pixel_sees(per_texel, level):
    obs = _observation(torch.full((16, 16), per_texel))
    assert lobe_hold.search_level(obs) == level


def test_minified_texels_are_trusted_by_their_blocks(monkeypatch):
    """At 0.064 pixels per texel none is well observed alone; at level 2 each 4 × 4
    block is (1.02 pixels, 3 lit frames), the lobe too (1 − 0.5¹⁶ of it); a block no
    frame sees stays untrusted, and so does one whose lobe nothing shows."""
    pixels = torch.full((16, 16), 0.064)
    pixels[:4, :4] = 0.0
    obs = _observation(pixels)
    lobe = obs.lobe_confidence.clone()
    lobe[4:8, :4] = 0.0
    obs = replace(obs, lobe_confidence=lobe)
    fitter = SimpleNamespace(observation=obs, cfg=SimpleNamespace(
        priors=SimpleNamespace(confidence_pixels=1.0)))
    assert not bool((obs.confidence > 0.5).any())
    trust = LobeHold._trust(fitter, lobe_hold.search_level(obs))
    assert not trust[:8, :4].any() and trust[8:, :].all() and trust[:, 4:].all()
    seen = []
    monkeypatch.setattr(lobe_hold, "lobe_search",
                        lambda *a, blur, **k: seen.append(blur))
    fitter.batches, fitter.params = [SimpleNamespace()], dict
    fitter.material, fitter.resolution = None, (16, 16)
    fitter.cfg.loss, fitter.loss_scale = SimpleNamespace(kind="log_l1", relative_scale=1.25), 0.1
    LobeHold()._search(fitter)
    assert seen == [lobe_hold.SEARCH_BLUR * 4]
