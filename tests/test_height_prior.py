"""The height's odd-even penalty (:func:`invrender.fit.priors.odd_even_penalty`): what it
sees, what it leaves alone, where it applies, and its gradients."""

from __future__ import annotations

from dataclasses import replace

import torch

from invrender.fit.priors import OddEvenRuns, odd_even_penalty, odd_even_runs
from invrender.mapping.metric import affine_metric


def _grid(n: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.meshgrid(torch.arange(n, dtype=dtype), torch.arange(n, dtype=dtype),
                          indexing="ij")


def _reference(h: torch.Tensor, runs: OddEvenRuns | None) -> torch.Tensor:
    """The forward slope less the mean of the two central slopes, run by run."""
    rows, cols = h.shape
    total = h.new_zeros(())
    for i in range(rows):
        for j in range(1, cols - 2):
            if runs is None or runs.along_u[i, j - 1]:
                fwd = h[i, j + 1] - h[i, j]
                mean_central = 0.5 * (0.5 * (h[i, j + 1] - h[i, j - 1])
                                      + 0.5 * (h[i, j + 2] - h[i, j]))
                total = total + (fwd - mean_central) ** 2
    for i in range(1, rows - 2):
        for j in range(cols):
            if runs is None or runs.along_v[i - 1, j]:
                fwd = h[i + 1, j] - h[i, j]
                mean_central = 0.5 * (0.5 * (h[i + 1, j] - h[i - 1, j])
                                      + 0.5 * (h[i + 2, j] - h[i, j]))
                total = total + (fwd - mean_central) ** 2
    return total / (rows * cols if runs is None else runs.texels)


def test_checkerboard_and_stripes():
    i, j = _grid(16)
    checker = ((-1.0) ** (i + j))[..., None]
    stripes = ((-1.0) ** j)[..., None]
    # 2 per run along each axis: 2 · 16 · 13 runs of 2² over 256 texels
    torch.testing.assert_close(odd_even_penalty(checker), torch.tensor(2 * 16 * 13 * 4 / 256,
                                                                       dtype=torch.float64))
    torch.testing.assert_close(odd_even_penalty(stripes), torch.tensor(16 * 13 * 4 / 256,
                                                                       dtype=torch.float64))


def test_zero_on_every_quadratic():
    i, j = _grid(12)
    quad = (0.3 + 0.2 * i - 0.7 * j + 0.05 * i * i - 0.02 * i * j + 0.11 * j * j)[..., None]
    assert float(odd_even_penalty(quad)) < 1e-20
    cubic = quad + (0.01 * j ** 3)[..., None]
    assert float(odd_even_penalty(cubic)) > 1e-6  # a third difference is seen


def test_matches_the_reference_with_and_without_runs():
    torch.manual_seed(0)
    h = torch.rand(9, 11, dtype=torch.float64)
    metric = affine_metric((1.0, 1.0), (9, 11), torch.float64)
    chart = torch.zeros(9, 11, dtype=torch.long)
    chart[:, 6:] = 1
    covered = torch.ones(9, 11, dtype=torch.bool)
    covered[0, 0] = covered[8, 3] = False
    runs = odd_even_runs(replace(metric, chart=chart, covered=covered))
    assert runs.along_u.shape == (9, 8) and runs.along_v.shape == (6, 11)
    assert runs.texels == 97
    for r in (None, runs):
        torch.testing.assert_close(odd_even_penalty(h[..., None], r), _reference(h, r))


def test_runs_stop_at_chart_borders_and_uncovered_texels():
    metric = affine_metric((1.0, 1.0), (8, 8), torch.float64)
    chart = torch.zeros(8, 8, dtype=torch.long)
    chart[:, 4:] = 1
    runs = odd_even_runs(replace(metric, chart=chart))
    # along u only the runs inside one chart: columns 0 and 4 start them
    assert runs.along_u[:, [0, 4]].all() and not runs.along_u[:, 1:4].any()
    assert runs.along_v.all()
    # a height step between two charts costs nothing
    step = (chart.to(torch.float64) * 5.0)[..., None]
    assert float(odd_even_penalty(step, runs)) == 0.0
    assert float(odd_even_penalty(step)) > 0.0
    covered = torch.ones(8, 8, dtype=torch.bool)
    covered[3, 3] = False
    runs = odd_even_runs(replace(metric, covered=covered))
    assert not runs.along_u[3, 0:4].any() and runs.along_u[3, 4] and runs.texels == 63


def test_gradcheck_float64():
    torch.manual_seed(1)
    h = torch.rand(7, 6, 1, dtype=torch.float64, requires_grad=True)
    runs = odd_even_runs(affine_metric((1.0, 2.0), (7, 6), torch.float64))
    assert torch.autograd.gradcheck(lambda x: odd_even_penalty(x, runs), (h,))
    assert torch.autograd.gradcheck(lambda x: odd_even_penalty(x), (h,))


def test_float32_and_shapes_too_small_for_a_run():
    h = torch.rand(3, 3, 1)
    out = odd_even_penalty(h)
    assert out.dtype == torch.float32 and out.shape == () and float(out) == 0.0
