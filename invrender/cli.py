"""The ``invrender`` command line: render, fit, export, view, run, config, bench, sweep.

Every command takes a YAML config and dotted overrides::

    invrender fit configs/demo.yaml fit.stop.time_budget_s=60 render.views=12

User errors print one line (``error: ...``) and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from invrender.config import Config, describe, load_config, to_yaml
from invrender.errors import InvrenderError
from invrender.io import write_text


def _config(args: argparse.Namespace) -> Config:
    cfg = load_config(args.config, args.overrides)
    if cfg.fit.threads > 0:  # the process's thread pool: set here, once
        import torch

        torch.set_num_threads(cfg.fit.threads)
    return cfg


def _folder(given: str | None, cfg: Config, stage: str) -> Path:
    """A folder given on the command line, else the run directory's ``stage`` folder."""
    return Path(given) if given else cfg.run_dir / stage


def _save_config(cfg: Config, run_dir: Path) -> None:
    write_text(run_dir / "config.yaml", to_yaml(cfg))


def _check_run_dir(run_dir: Path, args: argparse.Namespace) -> None:
    if run_dir.exists() and any(run_dir.iterdir()) and not (args.overwrite or args.resume):
        raise InvrenderError(f"run directory {run_dir} already exists; pass --overwrite to "
                             "replace it or --resume to continue it")


def cmd_render(args: argparse.Namespace) -> int:
    from invrender.pipeline import render_stage, stage_directory

    cfg = _config(args)
    out = _folder(args.out, cfg, "dataset")
    with stage_directory(out, args.overwrite, args.resume) as work:
        render_stage(cfg, work)
    _save_config(cfg, cfg.run_dir)
    print(f"dataset written to {out}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from invrender.pipeline import fit_stage, stage_directory

    cfg = _config(args)
    dataset = _folder(args.dataset, cfg, "dataset")
    out = _folder(args.out, cfg, "fit")
    if not (dataset / "transforms.json").is_file():
        raise InvrenderError(f"no dataset at {dataset}; run `invrender render` first or pass "
                             "--dataset DIR")
    with stage_directory(out, args.overwrite, args.resume) as work:
        fit_stage(cfg, dataset, work, resume=args.resume)
    # A fit into a folder of its own keeps its config there, not over the run's.
    _save_config(cfg, out if args.out else cfg.run_dir)
    print(f"maps written to {out / 'maps'}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from invrender.pipeline import export_stage, stage_directory

    cfg = _config(args)
    dataset = _folder(args.dataset, cfg, "dataset")
    fit_dir = _folder(args.fit, cfg, "fit")
    out = _folder(args.out, cfg, "export")
    if not (fit_dir / "metrics.json").is_file():
        raise InvrenderError(f"no finished fit in {fit_dir}; run `invrender fit` first")
    with stage_directory(out, args.overwrite, args.resume) as work:
        export_stage(cfg, dataset, fit_dir, work)
    print(f"package written to {out}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from invrender.pipeline import stage_directory, view_camera_index, view_stage

    cfg = _config(args)
    dataset = _folder(args.dataset, cfg, "dataset")
    package = _folder(args.package, cfg, "export")
    out = _folder(args.out, cfg, "viewer")
    if not (package / "manifest.json").is_file():
        raise InvrenderError(f"no package in {package}; run `invrender export` first")
    if args.window:
        from invrender.data.dataset import read_dataset
        from invrender.export.package import load_package
        from invrender.viewer import run_window

        ds = read_dataset(dataset, allow_outside=cfg.allow_outside_paths)
        frame = ds.frames[view_camera_index(cfg, ds)]
        pkg = load_package(package, compressed=cfg.view.compressed_textures)
        run_window(pkg, frame.camera, frame.lights, technique=cfg.view.techniques[-1],
                   settings=cfg.view.render)
        return 0
    with stage_directory(out, args.overwrite, args.resume) as work:
        view_stage(cfg, dataset, package, work, turntable=args.turntable,
                   fit_dir=cfg.run_dir / "fit")
    print(f"screenshots written to {out}"
          + (f" (and {out / 'turntable.mp4'})" if args.turntable else ""))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from invrender.pipeline import (
        export_stage,
        fit_stage,
        render_stage,
        stage_directory,
        stage_done,
        view_stage,
    )
    from invrender.report import write_report

    cfg = _config(args)
    run_dir = cfg.run_dir
    _check_run_dir(run_dir, args)
    t0 = time.perf_counter()
    run_dir.mkdir(parents=True, exist_ok=True)
    _save_config(cfg, run_dir)
    stages = {"dataset": run_dir / "dataset", "fit": run_dir / "fit",
              "export": run_dir / "export", "viewer": run_dir / "viewer"}
    resume = args.resume
    actions = {  # each writes into the stage's work folder ``w``
        "dataset": lambda w: render_stage(cfg, w),
        "fit": lambda w: fit_stage(cfg, stages["dataset"], w, resume=resume),
        "export": lambda w: export_stage(cfg, stages["dataset"], stages["fit"], w),
        "viewer": lambda w: view_stage(cfg, stages["dataset"], stages["export"], w,
                                       fit_dir=stages["fit"]),
    }
    from invrender.viewer import VIEWER_MODELS

    for name, action in actions.items():
        if name in ("export", "viewer") and cfg.material.model not in VIEWER_MODELS:
            print(f"[run] {name}: skipped; the real-time runtime shades "
                  f"{', '.join(VIEWER_MODELS)}, not {cfg.material.model!r}")
            continue
        if resume and stage_done(stages[name]):
            print(f"[run] {name}: done earlier, kept")
            continue
        with stage_directory(stages[name], overwrite=not resume, resume=resume) as work:
            action(work)
        resume = False  # the stages after one that ran again take its new outputs
    report = write_report(run_dir, total_seconds=time.perf_counter() - t0)
    print(f"[run] finished in {time.perf_counter() - t0:.0f} s")
    print(f"results in {run_dir}: report {report}, maps {stages['fit'] / 'maps'}, "
          f"package {stages['export']}, screenshots {stages['viewer']}")
    return 0


BENCHES = {"stability": "invrender.bench.stability", "fit": "invrender.bench.fit_speed"}


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    module = importlib.import_module(BENCHES[args.name])
    return int(module.main(args.rest) or 0)


def cmd_sweep(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from invrender.sweep import load_sweep, run_sweep

    spec = load_sweep(args.sweep)
    if args.address is not None:
        spec = replace(spec, address=args.address)
    if args.workers is not None:
        if args.workers < 1:
            raise InvrenderError(f"--workers must be >= 1, got {args.workers}")
        spec = replace(spec, workers=args.workers)
    rows = run_sweep(spec)
    failed = [r["trial"] for r in rows if "error" in r]
    print(f"[sweep] {len(rows) - len(failed)} of {len(rows)} trials finished; table in "
          f"{spec.out / 'results.md'}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    if args.config:
        print(to_yaml(_config(args)), end="")
    else:
        print("\n".join(describe()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="invrender", description=(
        "Recover albedo, roughness, height and normal maps from multi-view renders, "
        "export them and view them in real time."))
    sub = p.add_subparsers(dest="command", required=True)

    def add(name: str, fn, help: str, config_required: bool = True) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help, description=help)
        sp.add_argument("config", nargs=None if config_required else "?",
                        help="experiment config (YAML)")
        sp.add_argument("overrides", nargs="*",
                        help="dotted overrides, e.g. fit.stop.time_budget_s=60")
        if name != "config":
            g = sp.add_mutually_exclusive_group()
            g.add_argument("--overwrite", action="store_true",
                           help="replace existing outputs")
            g.add_argument("--resume", action="store_true",
                           help="continue an interrupted run (keeps finished stages)")
        sp.set_defaults(fn=fn)
        return sp

    sp = add("render", cmd_render, "render the config's scene into a dataset with Mitsuba 3")
    sp.add_argument("--out", help="dataset folder (default <run>/dataset)")
    sp = add("fit", cmd_fit, "fit maps to a dataset")
    sp.add_argument("--dataset", help="any dataset folder with transforms.json "
                    "(default <run>/dataset)")
    sp.add_argument("--out", help="fit folder (default <run>/fit)")
    sp = add("export", cmd_export, "export fitted maps as a real-time package")
    sp.add_argument("--dataset", help="dataset folder (default <run>/dataset)")
    sp.add_argument("--fit", help="fit folder (default <run>/fit)")
    sp.add_argument("--out", help="package folder (default <run>/export)")
    sp = add("view", cmd_view, "screenshots of a package (offscreen), or a window")
    sp.add_argument("--dataset", help="dataset whose camera/lights to use")
    sp.add_argument("--package", help="package folder (default <run>/export)")
    sp.add_argument("--out", help="screenshot folder (default <run>/viewer)")
    sp.add_argument("--window", action="store_true", help="open a window (needs a display)")
    sp.add_argument("--turntable", action="store_true",
                    help="also write turntable.mp4: one turn about the mesh with the last of "
                         "view.techniques (view.turntable_frames, view.turntable_fps)")
    add("run", cmd_run, "render, fit, export and view, then write report.md")
    add("config", cmd_config, "print the resolved config, or every key with its doc",
        config_required=False)
    sp = sub.add_parser("bench", help="reports and benchmarks (stability: NaN/Inf stress "
                        "report of every shading model)")
    sp.add_argument("name", choices=sorted(BENCHES))
    sp.add_argument("rest", nargs=argparse.REMAINDER, help="options of the report")
    sp.set_defaults(fn=cmd_bench)
    sp = sub.add_parser("sweep", help="a grid of configs x datasets as Ray tasks, one table "
                        "of results (see invrender.sweep)")
    sp.add_argument("sweep", help="the sweep file (YAML)")
    sp.add_argument("--address", help="a Ray cluster's address (default: the file's, else "
                    "a local Ray)")
    sp.add_argument("--workers", type=int, help="tasks at once on a local Ray")
    sp.set_defaults(fn=cmd_sweep)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # overrides given after the options: `fit CONFIG --out DIR fit.stop.max_steps=3`
        if hasattr(args, "overrides") and all("=" in e and not e.startswith("-")
                                              for e in extra):
            args.overrides = list(args.overrides or []) + extra
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.fn(args) or 0)
    except InvrenderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a read-only or vanished folder: the outputs so far stay
        where = f" on {e.filename}" if e.filename else ""
        print(f"error: file system error{where}: {e.strerror or e}; free space or fix the "
              "folder's permissions, then rerun (with --resume to continue; earlier outputs "
              "are kept)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; outputs written so far are kept (continue with --resume)",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
