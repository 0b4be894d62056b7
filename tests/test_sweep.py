"""``invrender sweep``: a sweep file's checks (one-line errors), its trials (grid ×
datasets), and a 2-trial sweep on a local Ray with 2 workers that writes each trial's
run directory, the results table and TensorBoard scalars, and keeps finished trials on
a rerun."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from invrender.cli import main
from invrender.errors import InvrenderError
from invrender.sweep import load_sweep, sweep_trials

ROOT = Path(__file__).resolve().parents[1]


def write_sweep(path: Path, dataset: Path, **extra) -> Path:
    doc = {"config": str(ROOT / "configs" / "demo.yaml"), "datasets": [str(dataset)],
           "grid": {"fit.optim.lobe_search": [True, False]},
           "out": str(path.parent / "sweep_out"), "workers": 2, **extra}
    path.write_text(json.dumps(doc))  # JSON is YAML
    return path


def test_a_sweep_file_is_checked_before_anything_runs(tmp_path, synthetic_dataset):
    good = write_sweep(tmp_path / "s.yaml", synthetic_dataset)
    spec = load_sweep(good)
    trials = sweep_trials(spec)
    assert [t["name"] for t in trials] == ["000-ds", "001-ds"]
    assert trials[0]["overrides"] == ["fit.optim.lobe_search=true"]
    assert trials[1]["overrides"] == ["fit.optim.lobe_search=false"]
    cases = [
        ({"grid": {"fit.no_such_key": [1]}}, "fit.no_such_key"),
        ({"grid": {"fit.stop.max_steps": []}}, "'grid'"),
        ({"workers": 0}, "'workers'"),
        ({"datasets": [str(tmp_path / "none")]}, "no dataset"),
        ({"colour": "red"}, "unknown key"),
    ]
    for extra, named in cases:
        bad = write_sweep(tmp_path / "bad.yaml", synthetic_dataset, **extra)
        with pytest.raises(InvrenderError, match=named.replace("(", r"\(")) as e:
            load_sweep(bad)
        assert "\n" not in str(e.value)


@pytest.mark.slow
def test_a_two_trial_sweep_on_a_local_ray(tmp_path, synthetic_dataset, capsys):
    pytest.importorskip("ray", reason="invrender sweep needs Ray (scripts/setup.sh installs it)")
    sweep = write_sweep(tmp_path / "s.yaml", synthetic_dataset, tensorboard=True,
                        grid={"fit.optim.lobe_search": [True, False],
                              "fit.stop.max_steps": [2], "fit.stop.time_budget_s": [0],
                              "fit.compile": [False]})
    assert main(["sweep", str(sweep)]) == 0
    out = tmp_path / "sweep_out"
    assert "2 of 2 trials finished" in capsys.readouterr().out
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["trial"] for r in rows] == ["000-ds", "001-ds"]
    assert [r["fit.optim.lobe_search"] for r in rows] == ["true", "false"]
    assert all(r["steps"] == "2" and float(r["psnr_train"]) > 0 and not r["error"]
               for r in rows)
    for r in rows:  # each trial is a normal run directory
        run = out / r["trial"]
        assert (run / "fit" / "metrics.json").is_file() and (run / "trial.json").is_file()
        assert list((out / "tensorboard" / r["trial"]).glob("events.out.tfevents.*"))
    assert "| 000-ds | ds | true |" in (out / "results.md").read_text()
    before = (out / "000-ds" / "fit" / "metrics.json").read_bytes()
    assert main(["sweep", str(sweep)]) == 0  # a rerun keeps the finished trials
    assert (out / "000-ds" / "fit" / "metrics.json").read_bytes() == before
