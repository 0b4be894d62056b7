"""The lobe outliers moved back to their neighbourhood before each re-search, and the
search's test against no lobe at all."""

from __future__ import annotations

import json

import pytest
import torch

import invrender.fit.lobe_outliers as outliers_module
from invrender.config import FitConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.forward import PixelBatch
from invrender.fit.lobe_outliers import (
    OUTLIER_RADIUS,
    OUTLIER_SPREAD,
    lobe_outliers,
    median_filter,
)
from invrender.fit.lobe_search import MoveTest, candidate_position, candidate_value, lobe_search
from invrender.fit.loop import Fitter
from invrender.shading.models import Material, ParamSpec


def _reference_median(x: torch.Tensor, r: int) -> torch.Tensor:
    h, w = x.shape
    out = torch.empty_like(x)
    for i in range(h):
        for j in range(w):
            rows = [min(max(i + di, 0), h - 1) for di in range(-r, r + 1)]
            cols = [min(max(j + dj, 0), w - 1) for dj in range(-r, r + 1)]
            out[i, j] = x[rows][:, cols].flatten().median()
    return out


@pytest.mark.parametrize("rows", [3, 64])
def test_the_median_filter_matches_a_texel_by_texel_reference(monkeypatch, rows):
    """Against a loop over every texel's window (edges replicated), with the map
    filtered a few rows at a time or at once; radius 0 is the map itself."""
    monkeypatch.setattr(outliers_module, "_ROWS", rows)
    x = torch.rand(13, 9, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    torch.testing.assert_close(median_filter(x, 2), _reference_median(x, 2), rtol=0, atol=0)
    assert torch.equal(median_filter(x, 0), x)


def test_candidate_positions_invert_the_candidate_values():
    """``candidate_position`` is ``candidate_value``'s inverse for square-root, log and
    linear ranges, clamped outside the range."""
    ts = torch.linspace(0, 1, 7, dtype=torch.float64)
    for p in (ParamSpec("roughness", 1, 0.02, 1.0, 0.5, lobe=True),
              ParamSpec("shininess", 1, 1.0, 1000.0, 30.0, lobe=True, log=True),
              ParamSpec("anisotropy", 1, -1.0, 1.0, 0.0, lobe=True)):
        v = candidate_value(p, ts)[:, None, None]
        torch.testing.assert_close(candidate_position(p, v)[:, 0], ts)
        outside = torch.tensor([[[p.lo - 1.0]], [[p.hi + 1.0]]], dtype=torch.float64)
        assert candidate_position(p, outside).flatten().tolist() == [0.0, 1.0]


def _maps(n: int = 32) -> dict[str, torch.Tensor]:
    """A narrow lobe (roughness 0.1) on the left, a broad one (0.8) on the right half,
    a uniform albedo 0.4."""
    rough = torch.full((n, n, 1), 0.1)
    rough[:, n // 2:] = 0.8
    return {"roughness": rough, "albedo": torch.full((n, n, 3), 0.4),
            "height": torch.zeros(n, n, 1), "normal": torch.zeros(n, n, 3)}


def test_a_small_patch_far_from_its_neighbourhood_is_an_outlier():
    """A 3×3 patch of broad lobe and dark albedo in the narrow half is moved to its
    neighbourhood's lobe and albedo; the broad half, larger than a neighbourhood, is
    not, nor are the texels along its straight edge."""
    spec = Material.of("lambert_ggx").spec
    maps = _maps()
    maps["roughness"][10:13, 4:7] = 0.97
    maps["albedo"][10:13, 4:7] = 0.1
    trust = torch.ones(32, 32, dtype=torch.bool)
    values, where = lobe_outliers(maps, spec, trust)
    expected = torch.zeros(32, 32, dtype=torch.bool)
    expected[10:13, 4:7] = True
    assert torch.equal(where, expected)
    torch.testing.assert_close(values["roughness"][where], torch.full((9, 1), 0.1))
    torch.testing.assert_close(values["albedo"][where], torch.full((9, 3), 0.4))
    assert set(values) == {"roughness", "albedo"}  # the height is left as it is


def test_a_patch_two_candidate_spacings_off_is_an_outlier_and_one_spacing_is_not():
    """In the broad half (roughness 0.8) a patch at 0.4 (0.30 of the range off in the
    search's spacing: ``sphere_flash``'s wrong basins) is an outlier; one at 0.65 (0.10
    off, about one candidate spacing of 1/11: the search's rounding) is not."""
    spec = Material.of("lambert_ggx").spec
    p = spec.param("roughness")
    for value, outlier in ((0.4, True), (0.65, False)):
        gap = float(candidate_position(p, torch.tensor([[[0.8]]]))
                    - candidate_position(p, torch.tensor([[[value]]])))
        assert (gap > OUTLIER_SPREAD) == outlier
        maps = _maps()
        maps["roughness"][10:13, 22:25] = value
        _, where = lobe_outliers(maps, spec, torch.ones(32, 32, dtype=torch.bool))
        assert int(where.sum()) == (9 if outlier else 0)
        assert not outlier or bool(where[10:13, 22:25].all())


def test_only_trusted_texels_are_outliers_and_a_lobe_free_model_has_none():
    spec = Material.of("lambert_ggx").spec
    maps = _maps()
    maps["roughness"][10:13, 4:7] = 0.97
    trust = torch.ones(32, 32, dtype=torch.bool)
    trust[11, 5] = False
    _, where = lobe_outliers(maps, spec, trust)
    assert int(where.sum()) == 8 and not bool(where[11, 5])
    _, where = lobe_outliers(maps, spec, trust, spread=1.0)  # nothing lies that far
    assert not bool(where.any())
    lambert = Material.of("lambert").spec
    values, where = lobe_outliers({"albedo": maps["albedo"]}, lambert, trust)
    assert values == {} and not bool(where.any())


def test_a_patch_as_wide_as_the_neighbourhood_is_not_an_outlier():
    """A square of broad lobe wider than half a neighbourhood holds the median of its
    own texels: none of it is moved."""
    spec = Material.of("lambert_ggx").spec
    maps = _maps(48)
    k = OUTLIER_RADIUS + 2
    maps["roughness"][20:20 + 2 * k, 2:2 + 2 * k] = 0.9
    _, where = lobe_outliers(maps, spec, torch.ones(48, 48, dtype=torch.bool))
    assert not bool(where[20 + k - 2:20 + k + 2, 2 + k - 2:2 + k + 2].any())


def test_outliers_are_reset_before_each_research_and_reported(_synthetic_datasets,
                                                               tmp_path, monkeypatch):
    """A fit with re-searches looks for outliers before each and reports what it reset
    (``lobe_outliers_reset``, one entry per re-search); with ``lobe_outliers`` off it
    does not look, and resets none."""
    from dataclasses import replace

    import invrender.fit.lobe_hold as lobe_hold
    from invrender.config import OptimConfig

    calls = []

    def counted(*args, **kw):
        calls.append(1)
        return lobe_outliers(*args, **kw)

    monkeypatch.setattr(lobe_hold, "lobe_outliers", counted)
    ds = read_dataset(_synthetic_datasets(16))
    cfg = FitConfig(compile=False, stop=StopConfig(max_steps=60, time_budget_s=0.0),
                    optim=OptimConfig(lobe_delay=0.2, lobe_plateau=0.0,
                                      lobe_early_search=False, lobe_researches=2))
    m = Fitter(ds, cfg, tmp_path / "on").run(progress=False)
    assert [s for s, _ in m["lobe_outliers_reset"]] == [s for s, _ in m["lobe_researches"]]
    assert len(m["lobe_researches"]) == 2 and len(calls) == 2
    calls.clear()
    off = replace(cfg, optim=replace(cfg.optim, lobe_outliers=False))
    m = Fitter(ds, off, tmp_path / "off").run(progress=False)
    assert all(n == 0 for _, n in m["lobe_outliers_reset"]) and calls == []


def test_the_search_does_not_move_a_lobe_the_pixels_do_not_show(synthetic_dataset,
                                                                 tmp_path):
    """Images without a specular term, fitted with a lobe, from roughness 0.6: no
    candidate fits better than no lobe (the narrowest shows its highlight in almost no
    pixel; the broadest glows like the diffuse term, a darker colour making up for it).
    Without the test against the diffuse term alone, most texels move anyway, to a lobe
    the data does not show (both ends of the range); with it (the default) hardly any
    (a few texels at one corner of the map: 12 of 256 against 255)."""
    cfg = FitConfig(compile=False, stop=StopConfig(max_steps=0, time_budget_s=0.0))
    f = Fitter(read_dataset(synthetic_dataset), cfg, tmp_path / "glossy")
    meta_path = synthetic_dataset / "transforms.json"
    meta = json.loads(meta_path.read_text())
    meta["material"]["k_s"] = 0.0
    meta_path.write_text(json.dumps(meta))
    matte = Fitter(read_dataset(synthetic_dataset), cfg, tmp_path / "matte")
    with torch.no_grad():
        images = matte.render(matte.train, matte.true)
    pixels = PixelBatch(f.train.pixels.fixed, images, f.train.pixels.frame_valid)
    start = {**f.true, "roughness": torch.full_like(f.true["roughness"], 0.6)}
    args = (pixels, start, f.material, f.resolution, ("log_l1", 0.1))
    loose = lobe_search(*args, moves=MoveTest(bare=None))
    assert int(loose.moved.sum()) > 0.3 * loose.moved.numel()
    strict = lobe_search(*args)
    assert int(strict.moved.sum()) < 0.1 * int(loose.moved.sum())
