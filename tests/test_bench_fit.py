"""``invrender bench fit``'s time to the baseline's quality, on hand-made curves, and the
command on two finished fits (reused, nothing refitted)."""

from __future__ import annotations

import json
import shutil

from invrender.bench.fit_speed import main, time_to_quality


def test_time_to_quality_takes_the_first_row_that_meets_every_error():
    curve = [{"seconds": 10.0, "albedo_rmse": 0.2, "roughness_rmse": 0.3, "normal_mae_deg": 9.0},
             {"seconds": 20.0, "albedo_rmse": 0.09, "roughness_rmse": 0.3, "normal_mae_deg": 4.0},
             {"seconds": 30.0, "albedo_rmse": 0.11, "roughness_rmse": 0.1, "normal_mae_deg": 3.0},
             {"seconds": 40.0, "albedo_rmse": 0.08, "roughness_rmse": 0.1, "normal_mae_deg": 2.0}]
    target = {"albedo_rmse": 0.1, "roughness_rmse": 0.2, "normal_mae_deg": 5.0}
    t = time_to_quality(curve, target)
    assert t == {"albedo_rmse": 20.0, "roughness_rmse": 30.0, "normal_mae_deg": 20.0,
                 "all": 40.0}
    never = time_to_quality(curve[:2], target)
    assert never["roughness_rmse"] is None and never["all"] is None
    # the fit's final metrics count as its last row
    final = {"albedo_rmse": 0.05, "roughness_rmse": 0.1, "normal_mae_deg": 1.0}
    assert time_to_quality(curve[:2], target, final, 33.0)["all"] == 33.0


def test_bench_fit_reads_finished_fits(tmp_path, synthetic_dataset, capsys):
    out = tmp_path / "bench"
    ir, mf = out / "ds" / "invrender", out / "ds" / "mitsuba_ad"
    for folder, errors, seconds in ((ir, (0.05, 0.1, 2.0), 60.0), (mf, (0.07, 0.12, 3.0), 300.0)):
        folder.mkdir(parents=True)
        metrics = dict(zip(("albedo_rmse", "roughness_rmse", "normal_mae_deg"), errors,
                           strict=True))
        (folder / "metrics.json").write_text(json.dumps({**metrics, "fit_seconds": seconds,
                                                         "psnr_test": 30.0, "steps": 10}))
    (ir / "curve.csv").write_text(
        "step,seconds,loss,albedo_rmse,roughness_rmse,normal_mae_deg\n"
        "1,5.0,0.3,,,\n50,20.0,0.2,0.08,0.2,5.0\n100,40.0,0.1,0.06,0.11,2.5\n")
    assert main([str(synthetic_dataset), "--out", str(out), "--reuse"]) == 0
    table = capsys.readouterr().out
    assert "| ds | 0.050 / 0.100 / 2.00° | 0.070 / 0.120 / 3.00° | 40 s | 40 s | 40 s | 40 s |" \
        in table
    assert (out / "curves.png").is_file() and (out / "table.md").is_file()
    assert json.loads((out / "results.json").read_text())["datasets"]["ds"][
        "time_to_baseline"]["all"] == 40.0
    shutil.rmtree(out)


def test_the_baseline_scores_the_lobe_on_the_lobe_mask_as_invrender_does(
        synthetic_dataset, tmp_path):
    """``score_maps`` scores the lobe (roughness) of ``_well`` on the lobe's own mask
    where one is given, every other map on the well-observed one; a mask written as a
    confidence PNG reads back as the same texels."""
    import numpy as np
    import torch

    from invrender.bench.mitsuba_fit import load_well_mask, score_maps
    from invrender.data.dataset import read_dataset
    from invrender.io import write_png

    ds = read_dataset(synthetic_dataset)
    maps = ds.load_maps(["albedo", "roughness", "normal"])
    size = int(maps["albedo"].shape[0])
    wrong = dict(maps, roughness=maps["roughness"].clone())
    wrong["roughness"][: size // 2] = (wrong["roughness"][: size // 2] + 0.3).clamp(0, 1)
    well = torch.ones(size, size, dtype=torch.bool)
    lobe = torch.zeros(size, size, dtype=torch.bool)
    lobe[size // 2:] = True  # the rows left as they are
    both = score_maps(ds, wrong, well, lobe)
    assert both["roughness_rmse"] > 0.1 and both["roughness_rmse_well"] < 1e-6
    assert both["albedo_rmse_well"] == both["albedo_rmse"] < 1e-6
    alone = score_maps(ds, wrong, well)
    assert alone["roughness_rmse_well"] == alone["roughness_rmse"] == both["roughness_rmse"]
    write_png(tmp_path / "lobe_confidence.png", lobe.numpy().astype(np.float32), srgb=False)
    assert torch.equal(load_well_mask(tmp_path / "lobe_confidence.png", size), lobe)
