"""``invrender bench fit``: error against wall time for invrender's fit and the in-repo
Mitsuba 3 AD baseline (:mod:`invrender.bench.mitsuba_fit`) on the same datasets, each
from a cold start, and the time invrender needs to reach the baseline's final quality.

For each dataset both methods run with the same wall-time budget (``--budget``, 300 s
by default; each counts its set-up) in fresh processes, one at a time, into
``<out>/<dataset>/invrender`` and ``<out>/<dataset>/mitsuba_ad``; ``--reuse`` keeps
a folder that already has its ``metrics.json`` (e.g. a generalization-suite run,
``--from runs/generalization --budget 300``, whose folders are
``<scene>/invrender_300s`` and ``<scene>/mitsuba_ad_300s``).

invrender's ``curve.csv`` holds the map errors every ``fit.eval_every`` steps with the
wall seconds from the start. The **time to the baseline's quality** is the first of
those rows where the albedo RMSE, the roughness RMSE and the mean normal error are all
at most the baseline's final values; the time each one alone needs is reported too
("–" where it is not reached within the budget). Writes ``<out>/results.json``,
``<out>/table.md`` and ``<out>/curves.png`` (each map error against wall seconds, both
methods; the baseline as its final value).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["time_to_quality", "baseline_mask_flags", "BASELINE_MASKS", "main"]

#: The baseline's flags for an invrender fit's masks, and their files in its ``maps/``:
#: the well-observed texels, and the lobe's own (roughness is scored on those, as
#: invrender scores its own).
BASELINE_MASKS = (("--well-mask", "confidence.png"), ("--lobe-mask", "lobe_confidence.png"))

ERRORS = ("albedo_rmse", "roughness_rmse", "normal_mae_deg")


def _curve(path: Path) -> list[dict]:
    """The rows of an invrender ``curve.csv`` that carry map errors."""
    if not path.is_file():
        return []
    with path.open() as f:
        rows = []
        for r in csv.DictReader(f):
            if all(r.get(k) not in (None, "") for k in ERRORS):
                rows.append({"seconds": float(r["seconds"]),
                             **{k: float(r[k]) for k in ERRORS}})
    return rows


def time_to_quality(curve: list[dict], target: dict, final: dict | None = None,
                    final_seconds: float | None = None) -> dict:
    """Seconds until each error of ``curve`` (rows with ``seconds`` and :data:`ERRORS`),
    and all of them together, first reach ``target``'s values (None: never). ``final``
    (the fit's last metrics, at ``final_seconds``) counts as a last row."""
    rows = list(curve)
    if final is not None and final_seconds is not None and all(k in final for k in ERRORS):
        rows.append({"seconds": float(final_seconds), **{k: float(final[k]) for k in ERRORS}})
    out: dict = {}
    for k in (*ERRORS, "all"):
        keys = ERRORS if k == "all" else (k,)
        hit = next((r["seconds"] for r in rows
                    if all(r[q] <= float(target[q]) for q in keys)), None)
        out[k] = hit
    return out


def _run(cmd: list[str], log: Path, timeout: float) -> int:
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        try:
            return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT,
                                  timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            return 124


def _fit_invrender(dataset: Path, out: Path, budget: float) -> None:
    cmd = [str(Path(sys.executable).parent / "invrender"), "fit", "configs/demo.yaml",
           "--dataset", str(dataset), "--out", str(out), "--overwrite",
           f"fit.stop.time_budget_s={budget:g}"]
    _run(cmd, out.with_suffix(".log"), 3 * budget + 600)


def baseline_mask_flags(maps: Path, path: Callable[[Path], str] = str) -> list[str]:
    """``mitsuba_fit``'s mask flags for the masks an invrender fit wrote in ``maps``
    (each path written by ``path``)."""
    return [a for flag, name in BASELINE_MASKS if (maps / name).is_file()
            for a in (flag, path(maps / name))]


def _fit_baseline(dataset: Path, out: Path, budget: float, maps: Path) -> None:
    """The baseline, its ``_well`` scores on invrender's masks in ``maps``."""
    cmd = [sys.executable, "-m", "invrender.bench.mitsuba_fit", str(dataset), "--out", str(out),
           "--seconds", f"{budget:g}", *baseline_mask_flags(maps)]
    _run(cmd, out.with_suffix(".log"), 3 * budget + 600)


def _folders(args, name: str) -> tuple[Path, Path]:
    if args.from_runs is not None:
        key = f"{args.budget:g}s"
        return (args.from_runs / name / f"invrender_{key}",
                args.from_runs / name / f"mitsuba_ad_{key}")
    return args.out / name / "invrender", args.out / name / "mitsuba_ad"


def _fmt(x) -> str:
    return "–" if x is None else f"{x:.0f} s"


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["datasets"])
    fig, axes = plt.subplots(len(names), len(ERRORS), figsize=(4 * len(ERRORS),
                                                               2.6 * len(names)),
                             squeeze=False)
    for i, name in enumerate(names):
        r = results["datasets"][name]
        for j, k in enumerate(ERRORS):
            ax = axes[i][j]
            curve = r["curve"]
            ax.plot([c["seconds"] for c in curve], [c[k] for c in curve], label="invrender")
            ax.axhline(r["baseline"][k], color="tab:orange", ls="--",
                       label=f"Mitsuba AD at {r['baseline_seconds']:.0f} s")
            ax.set_title(f"{name}: {k}", fontsize=9)
            ax.set_xlabel("wall s from the start")
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from invrender.io import write_json, write_text

    ap = argparse.ArgumentParser(prog="invrender bench fit",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+", type=Path, help="dataset folders")
    ap.add_argument("--budget", type=float, default=300.0, help="seconds for each method")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_fit"))
    ap.add_argument("--reuse", action="store_true",
                    help="keep a method's folder that already has a metrics.json")
    ap.add_argument("--from", dest="from_runs", type=Path,
                    help="read the generalization suite's folders under this directory "
                         "(<scene>/invrender_<budget>s, <scene>/mitsuba_ad_<budget>s)")
    args = ap.parse_args(argv)
    results: dict = {"budget_s": args.budget, "datasets": {}}
    for ds in args.datasets:
        if not (ds / "transforms.json").is_file():
            print(f"error: no dataset (transforms.json) in {ds}", file=sys.stderr)
            return 2
        ir, mf = _folders(args, ds.name)
        reuse = args.reuse or args.from_runs is not None
        if not (reuse and (ir / "metrics.json").is_file()):
            print(f"[bench fit] {ds.name}: invrender, {args.budget:g} s", flush=True)
            _fit_invrender(ds, ir, args.budget)
        if not (reuse and (mf / "metrics.json").is_file()):
            print(f"[bench fit] {ds.name}: Mitsuba AD baseline, {args.budget:g} s", flush=True)
            _fit_baseline(ds, mf, args.budget, ir / "maps")
        if not (ir / "metrics.json").is_file() or not (mf / "metrics.json").is_file():
            print(f"error: a fit of {ds.name} failed; see the logs beside {ir} and {mf}",
                  file=sys.stderr)
            return 1
        im = json.loads((ir / "metrics.json").read_text())
        bm = json.loads((mf / "metrics.json").read_text())
        curve = _curve(ir / "curve.csv")
        reach = time_to_quality(curve, bm, im, im.get("fit_seconds"))
        results["datasets"][ds.name] = {
            "invrender": {k: im.get(k) for k in (*ERRORS, "psnr_test", "fit_seconds", "steps")},
            "baseline": {k: bm.get(k) for k in (*ERRORS, "psnr_test", "fit_seconds")},
            "baseline_seconds": float(bm.get("fit_seconds", args.budget)),
            "time_to_baseline": reach, "curve": curve}
    lines = [f"| dataset | invrender at {args.budget:g} s (albedo / roughness / normals) | "
             f"Mitsuba AD at {args.budget:g} s | invrender reaches the baseline's albedo | "
             "roughness | normals | all three |", "|---|---|---|---|---|---|---|"]
    for name, r in results["datasets"].items():
        i, b, t = r["invrender"], r["baseline"], r["time_to_baseline"]
        lines.append(f"| {name} | {i['albedo_rmse']:.3f} / {i['roughness_rmse']:.3f} / "
                     f"{i['normal_mae_deg']:.2f}° | {b['albedo_rmse']:.3f} / "
                     f"{b['roughness_rmse']:.3f} / {b['normal_mae_deg']:.2f}° | "
                     f"{_fmt(t['albedo_rmse'])} | {_fmt(t['roughness_rmse'])} | "
                     f"{_fmt(t['normal_mae_deg'])} | {_fmt(t['all'])} |")
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "results.json", results)
    write_text(args.out / "table.md", table)
    _plot(results, args.out / "curves.png")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
