"""Sweeps: a grid of config overrides × datasets, each trial a normal fit run directory,
run as Ray tasks (a local Ray by default, a cluster given its address), the results in
one table.

A sweep file (YAML)::

    config: configs/demo.yaml          # the base experiment config
    datasets:                          # every trial runs on each of them
      - experiments/generalization/data/quad_flash
      - experiments/generalization/data/torus_lights
    grid:                              # dotted config keys -> values: every combination
      fit.stop.time_budget_s: [30, 60]
      fit.optim.lobe_search: [true, false]
    out: runs/sweep                    # trial folders, results.csv / results.md
    workers: 2                         # Ray tasks at once on a local Ray
    address: null                      # a Ray cluster's address (null: a local Ray)
    tensorboard: false                 # also TensorBoard scalars under <out>/tensorboard

Paths are relative to the sweep file's folder. Trial ``k`` runs ``invrender fit CONFIG
--dataset D --out <out>/<k>-<dataset>/fit <overrides> --resume`` in a Ray worker, so a
rerun of the sweep keeps the trials that finished and continues the others; its
folder also holds ``config.yaml`` (the resolved config) and ``trial.json`` (its
dataset, overrides and outcome). Ray schedules the tasks; nothing here queues them.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from invrender.errors import InvrenderError
from invrender.io import read_json, write_json, write_text

__all__ = ["SweepSpec", "load_sweep", "sweep_trials", "run_trial", "run_sweep", "METRICS"]

#: The columns of the results table (from each trial's ``metrics.json``).
METRICS = ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "height_rmse", "psnr_train",
           "psnr_test", "fit_seconds", "setup_seconds", "steps", "stop_reason")

_KEYS = {"config", "datasets", "grid", "out", "workers", "address", "tensorboard"}


@dataclass(frozen=True)
class SweepSpec:
    """A sweep file, its paths resolved.

    Attributes:
        config: the base experiment config; datasets: the dataset folders;
        grid: dotted config key -> the values to try (every combination);
        out: the sweep's folder; workers: Ray tasks at once on a local Ray;
        address: a Ray cluster's address (None: a local Ray);
        tensorboard: also write TensorBoard scalars.
    """

    config: Path
    datasets: list[Path]
    grid: dict[str, list] = field(default_factory=dict)
    out: Path = Path("runs/sweep")
    workers: int = 2
    address: str | None = None
    tensorboard: bool = False


def load_sweep(path: str | os.PathLike) -> SweepSpec:
    """Read and check a sweep file (one-line :class:`InvrenderError` on any fault; every
    combination of the grid is checked against the config's keys first)."""
    from invrender.config import load_config
    from invrender.io import read_yaml_mapping

    path = Path(path)
    d = read_yaml_mapping(path, "sweep", "must hold a mapping with 'config', 'datasets' and "
                          "'grid'")
    unknown = sorted(set(d) - _KEYS)
    if unknown:
        raise InvrenderError(f"{path}: unknown key(s) {unknown}; a sweep has {sorted(_KEYS)}")
    base = path.parent
    if not isinstance(d.get("config"), str):
        raise InvrenderError(f"{path}: 'config' must name the base config file")
    datasets = d.get("datasets")
    if not isinstance(datasets, list) or not datasets or \
            not all(isinstance(x, str) for x in datasets):
        raise InvrenderError(f"{path}: 'datasets' must be a non-empty list of folders")
    grid = d.get("grid") or {}
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise InvrenderError(f"{path}: 'grid' maps dotted config keys to non-empty lists of "
                             "values")
    workers = d.get("workers", 2)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvrenderError(f"{path}: 'workers' must be a whole number >= 1, got {workers!r}")
    address = d.get("address")
    if address is not None and not isinstance(address, str):
        raise InvrenderError(f"{path}: 'address' must be a Ray address string or null")
    spec = SweepSpec(config=_resolve(base, d["config"]),
                     datasets=[_resolve(base, x) for x in datasets],
                     grid={str(k): list(v) for k, v in grid.items()},
                     out=_resolve(base, d.get("out", "runs/sweep")), workers=workers,
                     address=address, tensorboard=bool(d.get("tensorboard", False)))
    if not spec.config.is_file():
        raise InvrenderError(f"{path}: config file not found: {spec.config}")
    for ds in spec.datasets:
        if not (ds / "transforms.json").is_file():
            raise InvrenderError(f"{path}: no dataset (transforms.json) in {ds}")
    for overrides in _combinations(spec.grid):
        load_config(spec.config, overrides)  # a bad key or value: its one-line error now
    return spec


def _resolve(base: Path, value: str) -> Path:
    p = Path(value)
    return Path(os.path.normpath(p if p.is_absolute() else base / p))


def _combinations(grid: dict[str, list]) -> list[list[str]]:
    keys = list(grid)
    return [[f"{k}={_yaml_value(v)}" for k, v in zip(keys, values, strict=True)]
            for values in itertools.product(*(grid[k] for k in keys))]


def _yaml_value(v: Any) -> str:
    return yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()


def sweep_trials(spec: SweepSpec) -> list[dict]:
    """Every trial: ``{"name", "dataset", "overrides", "config", "out"}`` (plain data, as
    a Ray task takes it), datasets outermost."""
    out = []
    for ds in spec.datasets:
        for overrides in _combinations(spec.grid):
            name = f"{len(out):03d}-{ds.name}"
            out.append({"name": name, "dataset": str(ds), "overrides": overrides,
                        "config": str(spec.config), "out": str(spec.out / name),
                        "threads": max(1, (os.cpu_count() or 1) // max(spec.workers, 1))})
    return out


def run_trial(trial: dict) -> dict:
    """One trial (a Ray task): ``invrender fit`` into the trial's folder, resuming what
    an earlier sweep left; the row of the results table."""
    from invrender.cli import main

    run = Path(trial["out"])
    fit_dir = run / "fit"
    args = ["fit", trial["config"], "--dataset", trial["dataset"], "--out", str(fit_dir),
            *trial["overrides"]]
    if not any(o.startswith("fit.threads=") for o in trial["overrides"]):
        args.append(f"fit.threads={trial['threads']}")
    row: dict[str, Any] = {"trial": trial["name"], "dataset": Path(trial["dataset"]).name,
                           **{o.split("=", 1)[0]: o.split("=", 1)[1] for o in trial["overrides"]}}
    done = fit_dir / "metrics.json"
    err = io.StringIO()
    if not done.is_file():
        resume = ["--resume"] if fit_dir.with_name("fit.partial").exists() else []
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(args + resume)
        if code != 0:
            lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("error: ")]
            row["error"] = lines[-1][7:] if lines else f"exit status {code}"
    if done.is_file():
        metrics = read_json(done)
        row.update({k: metrics.get(k) for k in METRICS})
    write_json(run / "trial.json", {"trial": trial, "row": row})
    return row


def _write_tables(spec: SweepSpec, rows: list[dict]) -> None:
    columns = ["trial", "dataset", *spec.grid, *METRICS, "error"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text(spec.out / "results.csv", buf.getvalue())

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    write_text(spec.out / "results.md", "\n".join(lines) + "\n")


def _write_tensorboard(spec: SweepSpec, rows: list[dict]) -> None:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise InvrenderError("tensorboard: true needs the tensorboard package "
                             "(pip install tensorboard)") from None
    for r in rows:
        writer = SummaryWriter(str(spec.out / "tensorboard" / r["trial"]))
        curve = spec.out / r["trial"] / "fit" / "curve.csv"
        if curve.is_file():
            with curve.open() as f:
                for row in csv.DictReader(f):
                    writer.add_scalar("loss", float(row["loss"]), int(row["step"]))
        for k in METRICS:
            if isinstance(r.get(k), int | float) and not isinstance(r.get(k), bool):
                writer.add_scalar(f"final/{k}", float(r[k]), 0)
        writer.close()


def run_sweep(spec: SweepSpec, log=print) -> list[dict]:
    """Run every trial as a Ray task and write ``results.csv`` / ``results.md`` (and the
    TensorBoard scalars when asked); returns the rows in trial order."""
    try:
        import ray
    except ImportError:
        raise InvrenderError("invrender sweep needs Ray (pip install ray)") from None
    trials = sweep_trials(spec)
    spec.out.mkdir(parents=True, exist_ok=True)
    log(f"[sweep] {len(trials)} trials ({len(spec.datasets)} datasets x "
        f"{len(trials) // len(spec.datasets)} configs) on "
        f"{spec.address or f'a local Ray with {spec.workers} workers'} -> {spec.out}")
    if spec.address is None:
        ray.init(num_cpus=spec.workers, include_dashboard=False, log_to_driver=False,
                 ignore_reinit_error=True)
    else:
        ray.init(address=spec.address, log_to_driver=False, ignore_reinit_error=True)
    try:
        task = ray.remote(num_cpus=1)(run_trial)
        futures = [task.remote(t) for t in trials]
        rows = []
        for t, fut in zip(trials, futures, strict=True):
            row = ray.get(fut)
            rows.append(row)
            log(f"[sweep] {t['name']}: " + (f"error: {row['error']}" if "error" in row else
                                           f"psnr_test {row.get('psnr_test')}, steps "
                                           f"{row.get('steps')}"))
    finally:
        ray.shutdown()
    _write_tables(spec, rows)
    if spec.tensorboard:
        _write_tensorboard(spec, rows)
    return rows
