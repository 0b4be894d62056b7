"""The generalization suite: invrender's fit (default settings) against the Mitsuba 3
AD baseline (``invrender.bench.mitsuba_fit``) at equal wall time, on every scene.

    .venv/bin/python experiments/generalization/run.py [--scenes a,b] [--budgets 30,60,300]
        [--methods invrender,mitsuba_ad] [--resume] [--table-only] [--rescore]

For every scene (``scenes.py``; datasets made by ``make_datasets.py`` when missing) and
every budget ``T``, one run at a time (never two fits in parallel):

(a) ``invrender fit configs/demo.yaml --dataset DIR --out OUT fit.stop.time_budget_s=T``
    (the default stopping otherwise: the budget, the fit's own convergence test or the
    default step limit, whichever comes first); in-process ``Fitter(...).run()`` when
    the command fails;
(b) ``python -m invrender.bench.mitsuba_fit DIR --out OUT --seconds T --well-mask
    <(a)>/maps/confidence.png`` (the baseline's ``_well`` scores use invrender's
    well-observed texels, so both are scored on the same texels);
(c) the same judge for both: invrender's fitted maps re-rendered by Mitsuba on the
    held-out frames exactly as the baseline's are (``psnr_test_mitsuba``; the
    baseline's ``psnr_test`` is already that).

Before a scene's first timed baseline fit, one untimed baseline fit of
:data:`WARMUP_SECONDS` (``<scene>/mitsuba_ad_warmup/``): Dr.Jit compiles its kernels on
first use and caches them on disk, so on a fresh machine the first timed fit of each
scene would spend part of its budget compiling (``blob_area``: 6 iterations in 30 s
cold, 133 warm).

``--methods invrender`` runs (a) and (c) only and keeps the baseline's rows as
``results.json`` has them (after a change to the fit: the baseline's well-observed masks
come from the observation statistics, which no fit setting changes).

Then writes ``results.json`` and the table between ``<!-- table:begin -->`` and
``<!-- table:end -->`` in ``README.md`` here. Outputs under
``runs/generalization/<scene>/<method>_<T>s/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))

from make_datasets import DATA, make_dataset, parse_scenes  # noqa: E402
from scenes import SCENES  # noqa: E402

BUDGETS = (30, 60, 300)
METHODS = ("invrender", "mitsuba_ad")
EVAL_SPP = 64
#: Seconds of the untimed baseline fit that warms Dr.Jit's kernel cache per scene: its
#: schedule passes through every map resolution and its evaluation renders the held-out
#: frames, so every kernel the timed fits use is compiled.
WARMUP_SECONDS = 10.0
EVAL_SEED = 7
BEGIN, END = "<!-- table:begin -->", "<!-- table:end -->"
KEPT = ("albedo_rmse", "albedo_rmse_well", "roughness_rmse", "roughness_rmse_well",
        "normal_mae_deg", "normal_mae_deg_well", "normal_median_deg", "psnr_train",
        "psnr_test", "psnr_test_mitsuba", "fit_seconds", "steps", "iterations",
        "stop_reason", "setup_seconds", "wall_seconds", "fallback", "load_start")


def _load() -> float:
    """The 1-minute load average (nan where the platform has none)."""
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else float("nan")


def _cli() -> list[str]:
    """The ``invrender`` command of this interpreter's environment."""
    script = Path(sys.executable).parent / "invrender"
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from invrender.cli import main; "
            "sys.exit(main(sys.argv[1:]))"]


def _run(cmd: list[str], log: Path, timeout: float) -> int:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        try:
            return subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                                  timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            f.write(f"\n[run.py] timed out after {timeout:.0f} s\n")
            return 124


def _relative(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def run_invrender(dataset: Path, out: Path, budget: float) -> dict:
    """Fit ``dataset`` with ``configs/demo.yaml`` and ``budget`` seconds; metrics.json."""
    overrides = [f"fit.stop.time_budget_s={budget:g}"]
    cmd = [*_cli(), "fit", "configs/demo.yaml", "--dataset", _relative(dataset), "--out",
           _relative(out), *overrides, "--overwrite"]
    t0 = time.perf_counter()
    code = _run(cmd, out.parent / f"{out.name}.log", 3 * budget + 600)
    fallback = False
    if code != 0 or not (out / "metrics.json").is_file():
        print(f"  invrender fit exited with {code} (log {out.parent / (out.name + '.log')});"
              " fitting in-process", flush=True)
        from invrender.config import load_config
        from invrender.data.dataset import read_dataset
        from invrender.fit.loop import Fitter

        t0 = time.perf_counter()
        cfg = load_config(ROOT / "configs" / "demo.yaml", overrides)
        Fitter(read_dataset(dataset), cfg.fit, out).run(progress=False)
        fallback = True
    m = json.loads((out / "metrics.json").read_text())
    m["wall_seconds"] = round(time.perf_counter() - t0, 1)
    m["fallback"] = fallback
    return m


def _baseline_command(dataset: Path, out: Path, seconds: float) -> list[str]:
    """The baseline's command line for a ``seconds`` fit of ``dataset`` into ``out``, its
    held-out frames rendered at :data:`EVAL_SPP` (the score masks are the caller's)."""
    return [sys.executable, "-m", "invrender.bench.mitsuba_fit", _relative(dataset), "--out",
            _relative(out), "--seconds", f"{seconds:g}", "--test-spp", str(EVAL_SPP)]


def run_baseline(dataset: Path, out: Path, budget: float, maps: Path) -> dict:
    """The Mitsuba AD baseline on ``dataset`` for ``budget`` seconds; its metrics.json,
    scored on the texels invrender's fit in ``maps`` calls well observed (the lobe's on
    its own mask, as invrender scores them)."""
    from invrender.bench.fit_speed import baseline_mask_flags

    cmd = [*_baseline_command(dataset, out, budget), *baseline_mask_flags(maps, _relative)]
    t0 = time.perf_counter()
    code = _run(cmd, out.parent / f"{out.name}.log", 3 * budget + 600)
    if code != 0 or not (out / "metrics.json").is_file():
        raise RuntimeError(f"the baseline failed with {code}; see "
                           f"{out.parent / (out.name + '.log')}")
    m = json.loads((out / "metrics.json").read_text())
    m["wall_seconds"] = round(time.perf_counter() - t0, 1)
    return m


def run_method(method: str, dataset: Path, out: Path, budget: float, maps: Path) -> dict:
    """One timed fit of ``method`` (``invrender`` or ``mitsuba_ad``) with its
    Mitsuba-judged held-out PSNR; ``maps``: invrender's fitted maps of the same budget
    (the baseline's score masks)."""
    print(f"[{dataset.name}] {budget:g} s: {method}", flush=True)
    load = _load()
    if method == "invrender":
        m = run_invrender(dataset, out, budget)
        m["psnr_test_mitsuba"] = mitsuba_judge(dataset, out / "maps")
    else:
        m = run_baseline(dataset, out, budget, maps)
        m["psnr_test_mitsuba"] = m.get("psnr_test")
    m["load_start"] = load
    return m


def warm_baseline(dataset: Path, out: Path) -> None:
    """One untimed baseline fit of :data:`WARMUP_SECONDS` on ``dataset`` (module
    docstring); a failure is reported and left to the timed fit to raise."""
    t0 = time.perf_counter()
    code = _run(_baseline_command(dataset, out, WARMUP_SECONDS),
                out.parent / f"{out.name}.log", 600)
    status = "done" if code == 0 else f"exited with {code}"
    print(f"  mitsuba_ad warm-up {status} in {time.perf_counter() - t0:.1f} s", flush=True)


def rescore_baseline(dataset: Path, out: Path, maps: Path) -> dict:
    """The baseline run in ``out`` scored again on the masks of invrender's fit in
    ``maps`` (as :func:`run_baseline` scores a new run); its metrics.json, rewritten."""
    from invrender.bench.fit_speed import BASELINE_MASKS
    from invrender.bench.mitsuba_fit import load_well_mask, read_maps, score_maps
    from invrender.data.dataset import read_dataset
    from invrender.io import write_json

    fitted = read_maps(out / "maps")
    size = int(fitted["albedo"].shape[0])
    masks = [load_well_mask(maps / n, size) if (maps / n).is_file() else None
             for _, n in BASELINE_MASKS]
    m = json.loads((out / "metrics.json").read_text())
    m = {k: v for k, v in m.items() if not k.endswith("_well")}
    m.update(score_maps(read_dataset(dataset), fitted, *masks))
    write_json(out / "metrics.json", m)
    return m


def rescore_all(results: dict, scenes: list[str], budgets: list[float], runs: Path) -> None:
    """:func:`rescore_baseline` for every baseline run under ``runs`` with a row in
    ``results`` (updated in place)."""
    for name in scenes:
        for budget in budgets:
            key = f"{budget:g}"
            row = results["scenes"].get(name, {}).get(key, {})
            out = runs / name / f"mitsuba_ad_{key}s"
            if "mitsuba_ad" in row and (out / "metrics.json").is_file():
                m = rescore_baseline(DATA / name, out, runs / name / f"invrender_{key}s" / "maps")
                row["mitsuba_ad"].update({k: m[k] for k in KEPT if k in m})


def mitsuba_judge(dataset: Path, maps_dir: Path) -> float:
    """Held-out PSNR of a fit's maps re-rendered by Mitsuba (the baseline's judge)."""
    from invrender.bench.mitsuba_fit import image_psnr, read_maps
    from invrender.data.dataset import read_dataset

    ds = read_dataset(dataset)
    return image_psnr(ds, read_maps(maps_dir), ds.split["test"], EVAL_SPP, EVAL_SEED)


def _fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and x != x):
        return "–"
    return f"{x:.{digits}f}"


def _pair(m: dict, key: str, digits: int = 3) -> str:
    a, b = m.get(key), m.get(f"{key}_well")
    if b is None or b == a:
        return _fmt(a, digits) if b is None else f"{_fmt(a, digits)} ({_fmt(b, digits)})"
    return f"{_fmt(a, digits)} ({_fmt(b, digits)})"


def table(results: dict) -> str:
    """The markdown table of ``results`` (scene → budget → method → metrics)."""
    lines = ["| scene | budget | method | albedo RMSE (well) | roughness RMSE (well) | "
             "normal ° (well) | held-out PSNR, own renderer | held-out PSNR, Mitsuba | "
             "fit s | wall s | steps |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for scene, budgets in results["scenes"].items():
        for budget in sorted(budgets, key=float):
            for method, m in budgets[budget].items():
                steps = m.get("steps", m.get("iterations"))
                lines.append(
                    f"| {scene} | {float(budget):g} s | {method} | {_pair(m, 'albedo_rmse')} | "
                    f"{_pair(m, 'roughness_rmse')} | {_pair(m, 'normal_mae_deg', 2)} | "
                    f"{_fmt(m.get('psnr_test'), 2)} | "
                    f"{_fmt(m.get('psnr_test_mitsuba', m.get('psnr_test')), 2)} | "
                    f"{_fmt(m.get('fit_seconds'), 1)} | {_fmt(m.get('wall_seconds'), 0)} | "
                    f"{steps if steps is not None else '–'} |")
    return "\n".join(lines)


def write_readme_table(results: dict) -> None:
    readme = HERE / "README.md"
    text = readme.read_text() if readme.is_file() else f"{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    info = results.get("machine", {})
    loads = [m["load_start"] for b in results["scenes"].values() for row in b.values()
             for m in row.values() if isinstance(m.get("load_start"), int | float)]
    spread = f"{min(loads):.1f}-{max(loads):.1f}" if loads else "not recorded"
    note = (f"\n_Generated by `run.py` (last run {info.get('date', '?')}, "
            f"{info.get('cpus', '?')} CPU cores; 1-minute load average at the start of the "
            f"runs: {spread})._\n\n")
    readme.write_text(f"{head}{BEGIN}{note}{table(results)}\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", help=f"comma-separated subset of {', '.join(SCENES)}")
    ap.add_argument("--budgets", default=",".join(str(b) for b in BUDGETS),
                    help="wall-time budgets in seconds (comma-separated)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "generalization")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help="comma-separated subset of invrender,mitsuba_ad to run; the "
                    "others' rows are kept from results.json")
    ap.add_argument("--resume", action="store_true",
                    help="keep runs that already have a metrics.json")
    ap.add_argument("--table-only", action="store_true",
                    help="rewrite the README table from results.json, run nothing")
    ap.add_argument("--rescore", action="store_true",
                    help="score the baseline runs there again on their invrender runs' "
                    "masks, fit nothing")
    args = ap.parse_args(argv)
    results_path = HERE / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results.setdefault("scenes", {})
    budgets = [float(b) for b in args.budgets.split(",") if b.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise SystemExit(f"--methods {args.methods}: give one or both of {', '.join(METHODS)}")
    if args.rescore:
        rescore_all(results, parse_scenes(args.scenes), budgets, args.out)
        results_path.write_text(json.dumps(results, indent=1) + "\n")
    if args.table_only or args.rescore:
        write_readme_table(results)
        print(table(results))
        return 0
    results["machine"] = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(),
                          "platform": platform.platform(), "python": platform.python_version(),
                          "load_start": _load()}
    outside = [n for n in parse_scenes(args.scenes) if n not in SCENES]
    if outside:
        raise SystemExit(f"{', '.join(outside)}: outside the suite's table (scenes.CHECKS); "
                         "make it with make_datasets.py and fit it with invrender fit")
    for name in parse_scenes(args.scenes):
        dataset = DATA / name
        if not (dataset / "transforms.json").is_file():
            make_dataset(SCENES[name], dataset)
        scene_results = results["scenes"].setdefault(name, {})
        warm = "mitsuba_ad" not in methods
        for budget in budgets:
            key = f"{budget:g}"
            row = scene_results.setdefault(key, {})
            ir_out = args.out / name / f"invrender_{key}s"
            for method in METHODS:
                kept = row.get(method)
                out = args.out / name / f"{method}_{key}s"
                if method not in methods:
                    if kept is None:
                        raise SystemExit(f"{name} {key} s: no {method} row in results.json "
                                         "to keep")
                elif not (args.resume and (out / "metrics.json").is_file() and kept):
                    if method == "mitsuba_ad" and not warm:
                        warm_baseline(dataset, args.out / name / "mitsuba_ad_warmup")
                        warm = True
                    kept = run_method(method, dataset, out, budget, ir_out / "maps")
                row[method] = {k: kept[k] for k in KEPT if k in kept}
                results_path.write_text(json.dumps(results, indent=1) + "\n")
            for method, m in row.items():
                print(f"  {method:10s} albedo {_fmt(m.get('albedo_rmse'))} roughness "
                      f"{_fmt(m.get('roughness_rmse'))} normal "
                      f"{_fmt(m.get('normal_mae_deg'), 2)} deg, PSNR test "
                      f"{_fmt(m.get('psnr_test'), 2)} (Mitsuba "
                      f"{_fmt(m.get('psnr_test_mitsuba'), 2)}) in "
                      f"{_fmt(m.get('fit_seconds'), 1)} s", flush=True)
    write_readme_table(results)
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
