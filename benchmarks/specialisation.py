"""What each of the fit's skips saves, with the errors beside it (one table).

For each specialisation, the same fit with it on (the default) and off, on a scene where
it applies, at an equal step count (so the two runs do the same optimisation), eager
shading on 2 threads: set-up seconds, seconds per step (the median of the steps after
the first 5) and the map errors. The lit-entry row is also timed on the compiled
shading kernel (the fit's default with a long enough budget), forward and backward of
one step's batch. The GLSL row times the viewer's POM frames of a ``k_s = 0`` package
with the constants compiled in and read as uniforms.

Scenes: the generalization suite's datasets (``experiments/generalization/data``,
made by its ``make_datasets.py``), and two variants rendered here: ``quad_flash`` with
``k_s = 0`` and ``height_scale = 0`` (a matte, flat quad), and ``quad_flash`` with a
dark light added to every frame (the same images).

    .venv/bin/python benchmarks/specialisation.py --out runs/specialisation
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "experiments" / "generalization"
sys.path.insert(0, str(SUITE))

from invrender.config import load_config  # noqa: E402
from invrender.data.dataset import read_dataset  # noqa: E402
from invrender.fit.loop import Fitter  # noqa: E402

ERRORS = ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "psnr_test")

#: (row, dataset, the override that turns the skip off, on top of the defaults)
ROWS = [
    ("lit entries only", "atlas_obj", "fit.skip.unlit=false"),
    ("lit entries only", "blob_area", "fit.skip.unlit=false"),
    ("lit entries only", "sphere_flash", "fit.skip.unlit=false"),
    ("dark light in every frame (vs the data without it)", "quad_flash_dark", "none"),
    ("constant lobe at k_s = 0", "quad_flash_matte_flat", "fit.skip.constant_lobe=false"),
    ("no height at height_scale 0", "quad_flash_matte_flat", "fit.skip.flat_height=false"),
    ("no shadow rays on a planar mesh", "quad_flash", "fit.render.shadows=on"),
]


def make_variants(data: Path) -> None:
    """Render the matte, flat quad and write the dark-light copy (links to the images)."""
    from make_datasets import make_dataset
    from scenes import SCENES

    from invrender.shading.models import Material

    matte = data / "quad_flash_matte_flat"
    if not (matte / "transforms.json").is_file():
        spec = replace(SCENES["quad_flash"], name=matte.name, height_scale=0.0,
                       material=Material.of("lambert_ggx", k_s=0.0))
        make_dataset(spec, matte)
    dark = data / "quad_flash_dark"
    if not (dark / "transforms.json").is_file():
        src = SUITE / "data" / "quad_flash"
        dark.mkdir(parents=True, exist_ok=True)
        for entry in src.iterdir():
            if entry.name != "transforms.json" and not (dark / entry.name).exists():
                os.symlink(entry.resolve(), dark / entry.name)
        d = json.loads((src / "transforms.json").read_text())
        off = {"type": "point", "position": [0.0, 3.0, 0.0], "intensity": [0.0, 0.0, 0.0]}
        for frame in d["frames"]:
            frame["lights"] = list(frame["lights"]) + [off]
        (dark / "transforms.json").write_text(json.dumps(d, indent=1))


def dataset_dir(name: str, variants: Path) -> Path:
    return variants / name if (variants / name).is_dir() else SUITE / "data" / name


def fit_once(root: Path, overrides: list[str], steps: int, out: Path) -> dict:
    cfg = load_config(ROOT / "configs" / "demo.yaml", [
        *overrides, f"fit.stop.max_steps={steps}", "fit.stop.time_budget_s=0",
        "fit.compile=false", f"fit.eval_every={steps}", "fit.threads=2"])
    torch.set_num_threads(2)
    f = Fitter(read_dataset(root), cfg.fit, out)
    m = f.run(progress=False)
    seconds = [r["seconds"] for r in f.curve_rows]
    steps_s = [b - a for a, b in zip(seconds[5:-1], seconds[6:], strict=True)]
    return {"setup_s": m["setup_seconds"], "step_s": statistics.median(steps_s),
            "shaded": m["shaded_samples_per_step"], "table": m["table_entries_per_step"],
            **{k: m.get(k) for k in ERRORS}}


def compiled_step(root: Path) -> dict:
    """Forward + backward of one batch on the compiled kernel, dense and lit entries."""
    from invrender.fit.forward import render_fixed, with_lit_entries
    from invrender.render.compile import compiled_kernel
    from invrender.render.core import texel_table

    cfg = load_config(ROOT / "configs" / "demo.yaml", ["fit.skip.unlit=false"])
    f = Fitter(read_dataset(root), cfg.fit, Path(os.devnull))
    dense = f._batch_now().fixed
    lit = with_lit_entries(dense)
    table = texel_table({k: v.detach() for k, v in f.params().items()}, f.spec)
    table.requires_grad_(True)
    cot = torch.randn(render_fixed(table, dense, f.material).shape)
    kernel = compiled_kernel()
    out = {}
    for name, fx in (("dense", dense), ("lit", lit)):
        times = []
        for _ in range(6):
            t = time.perf_counter()
            (render_fixed(table, fx, f.material, kernel) * cot).sum().backward()
            times.append(time.perf_counter() - t)
        out[name] = min(times[2:])
    return out


def glsl_frames(tmp: Path) -> dict:
    """ms per 512² POM frame of a k_s = 0 package: constants compiled in vs uniforms."""
    from invrender.export.package import export_package, load_package
    from invrender.scene.camera import Camera, look_at
    from invrender.scene.lights import PointLight
    from invrender.scene.mesh import make_quad
    from invrender.shading.models import Material
    from invrender.viewer import Viewer

    g = torch.Generator().manual_seed(0)
    r = 128
    maps = {"albedo": torch.rand(r, r, 3, generator=g), "roughness": torch.full((r, r, 1), 0.4),
            "height": torch.rand(r, r, 1, generator=g),
            "normal": torch.tensor([0.0, 0.0, 1.0]).expand(r, r, 3).clone()}
    export_package(tmp, make_quad(2.0), maps, Material("lambert_ggx", {"k_s": 0.0}), 0.05)
    pkg = load_package(tmp)
    cam = Camera.from_fov(look_at([0.8, 2.0, 1.6]), 512, 512, 50.0)
    lights = [PointLight([1.0, 2.0, 0.5], [5.0] * 3)]
    out = {}
    for baked in (True, False):
        with Viewer(pkg, 512, 512) as viewer:
            viewer.bake_constants = baked
            out["baked" if baked else "uniform"] = viewer.time_frames(
                cam, lights, "pom", frames=8)["draw_ms"]
    return out


def table(rows: list[dict], compiled: dict, glsl: dict | None) -> str:
    lines = ["| skip | scene | set-up s (on / off) | s/step (on / off) | step saved | "
             "albedo (on / off) | roughness | normals ° | held-out dB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r["on"], r["off"]

        def pair(k, fmt, a=a, b=b):
            if a.get(k) is None:
                return "–"
            return f"{a[k]:{fmt}} / {b[k]:{fmt}}"

        saved = 1.0 - a["step_s"] / b["step_s"]
        lines.append(f"| {r['row']} | {r['scene']} | {pair('setup_s', '.1f')} | "
                     f"{pair('step_s', '.3f')} | {100 * saved:+.0f} % | "
                     f"{pair('albedo_rmse', '.4f')} | {pair('roughness_rmse', '.4f')} | "
                     f"{pair('normal_mae_deg', '.2f')} | {pair('psnr_test', '.2f')} |")
    lines += ["", "Compiled kernel, one batch forward + backward (ms, dense / lit entries):", ""]
    lines += [f"- {k}: {1e3 * v['dense']:.0f} / {1e3 * v['lit']:.0f}" for k, v in compiled.items()]
    if glsl:
        lines += ["", f"Viewer, POM at 512², k_s = 0: {glsl['baked']:.1f} ms with the "
                      f"constants compiled in, {glsl['uniform']:.1f} ms with uniforms."]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "specialisation")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rows", help="comma-separated row indices (default: all)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    variants = args.out / "data"
    make_variants(variants)
    picked = [int(i) for i in args.rows.split(",")] if args.rows else range(len(ROWS))
    rows = []
    for i in picked:
        name, scene, off = ROWS[i]
        root = dataset_dir(scene, variants)
        result = {"row": name, "scene": scene, "off_override": off}
        for label, overrides in (("on", []), ("off", [] if off == "none" else [off])):
            if scene == "quad_flash_dark" and label == "off":
                root = SUITE / "data" / "quad_flash"  # no dark light to leave out
            result[label] = fit_once(root, overrides, args.steps, args.out / f"{i}_{label}")
            print(name, scene, label, result[label], flush=True)
        rows.append(result)
    compiled = {s: compiled_step(SUITE / "data" / s)
                for s in ("atlas_obj", "blob_area", "sphere_flash")}
    try:
        glsl = glsl_frames(args.out / "glsl_package")
    except Exception as e:  # no EGL here
        print(f"viewer row skipped: {e}")
        glsl = None
    text = table(rows, compiled, glsl)
    (args.out / "table.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(
        {"rows": rows, "compiled": compiled, "glsl": glsl, "steps": args.steps}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
