"""The demo fit before and after a change, in one run on the same dataset.

Checks out the baseline commit into a temporary git worktree, then fits the demo
dataset (rendered once, by the current code) with both trees one after the other, the
same number of steps each, compiled shading on, and prints their figures and seconds
per step side by side. Run it on an idle machine:

    .venv/bin/python benchmarks/redesign/compare.py --baseline 77d73bb [--steps 300]

The baseline reads the flat config keys of its time (``fit.steps``); the current tree
the nested ones (``fit.stop.max_steps`` with the time budget off).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
KEYS = ["albedo_rmse", "roughness_rmse_constrained", "normal_mae_deg", "height_rmse",
        "psnr_train", "psnr_test", "seconds_per_step", "median_step_seconds", "fit_seconds",
        "setup_seconds"]


def _fit(tree: Path, dataset: Path, out: Path, overrides: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "invrender.cli", "fit", str(tree / "configs" / "demo.yaml"),
           "--dataset", str(dataset), "--out", str(out), "--overwrite", *overrides]
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["median_step_seconds"] = _median_step(out / "curve.csv")
    return metrics


def _median_step(curve: Path) -> float:
    """The median seconds between consecutive steps in ``curve.csv`` (the steady state:
    neither the compilation nor a one-off search), nan without a ``seconds`` column."""
    rows = list(csv.DictReader(curve.open())) if curve.is_file() else []
    if not rows or "seconds" not in rows[0]:
        return float("nan")
    t = [float(r["seconds"]) for r in rows]
    return statistics.median(b - a for a, b in zip(t[:-1], t[1:], strict=True))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git commit of the baseline tree")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--dataset", help="a demo dataset to reuse (default: render one)")
    ap.add_argument("--after", nargs="*", default=[],
                    help="extra config overrides for the current tree (e.g. "
                         "fit.optim.samples_per_step=0 for the same work per step)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="invrender-compare-") as tmp:
        tmp_path = Path(tmp)
        base = tmp_path / "baseline"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(base), a.baseline],
                       cwd=ROOT, check=True)
        try:
            dataset = Path(a.dataset).resolve() if a.dataset else tmp_path / "dataset"
            if not a.dataset:
                subprocess.run([sys.executable, "-m", "invrender.cli", "render",
                                "configs/demo.yaml", "--out", str(dataset)], cwd=ROOT,
                               check=True, stdout=subprocess.DEVNULL)
            before = _fit(base, dataset, tmp_path / "fit_before", [f"fit.steps={a.steps}"])
            after = _fit(ROOT, dataset, tmp_path / "fit_after",
                         [f"fit.stop.max_steps={a.steps}", "fit.stop.time_budget_s=0",
                          *a.after])
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT,
                           check=False)
    print(f"| metric ({a.steps} steps, {after.get('threads')} threads) | baseline "
          f"{a.baseline} | now |")
    print("|---|---|---|")
    for k in KEYS:
        print(f"| {k} | {before.get(k, '-'):.4g} | {after.get(k, '-'):.4g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
