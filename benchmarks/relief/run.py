"""Relief display against the truth: every mapping technique, drawn by the viewer from
the true maps and from the maps a fit recovered, against Mitsuba 3's image of the truly
displaced surface at the held-out grazing views (≥ 70° from the normal); each
technique's frame time; and the fit with its parallax-aware forward model (the default
on a displaced dataset, ``fit.relief=auto``: relief mapping with its self-shadow), with
parallax occlusion mapping (``fit.relief=pom``) and with the normal-only model
(``fit.relief=off``), each at the same time budget.

One command regenerates the dataset (if absent), the fit (if absent), the table and the
pictures::

    .venv/bin/python benchmarks/relief/run.py [--fit-budget 120] [--size 1024]

Writes ``docs/relief/results.json``, ``docs/relief/table.md`` and
``docs/relief/comparison.png`` (rows: true maps, recovered maps; columns: Mitsuba's
displaced image, then the techniques in the table's order). The run directory
(``runs/relief`` by default) keeps the dataset, the fit and the two packages.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from invrender.data.dataset import Frame, read_dataset  # noqa: E402
from invrender.export.package import export_package, load_package  # noqa: E402
from invrender.io import read_exr, write_json, write_png, write_text  # noqa: E402
from invrender.mapping.techniques import TECHNIQUES  # noqa: E402
from invrender.ops.metrics import psnr  # noqa: E402
from invrender.shading.settings import RenderSettings  # noqa: E402
from invrender.viewer import Viewer  # noqa: E402

CONFIG = ROOT / "benchmarks" / "relief" / "displaced.yaml"
DOCS = ROOT / "docs" / "relief"
GRAZING_DEG = 70.0


def _cli(*args: str) -> None:
    cmd = [str(Path(sys.executable).parent / "invrender"), *args]
    print("$", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


FIT_MODELS = {"fit": "auto", "fit_pom": "pom", "fit_normal_only": "off"}
FIT_KEYS = ("height_rmse", "normal_mae_deg", "albedo_rmse", "roughness_rmse", "psnr_train",
            "psnr_test", "psnr_test_true_maps", "seconds_per_step", "steps", "setup_seconds",
            "relief")


def prepare(run: Path, fit_budget: float) -> tuple[Path, Path, Path]:
    """The dataset, the two fits, the true-map package and the recovered-map package of
    the default fit (made where missing, through the CLI as a user would)."""
    data, fit, recovered = run / "data", run / "fit", run / "recovered"
    if not (data / "transforms.json").is_file():
        _cli("render", str(CONFIG), "--out", str(data), "--overwrite")
    for name, mode in FIT_MODELS.items():
        if not (run / name / "metrics.json").is_file():
            _cli("fit", str(CONFIG), "--dataset", str(data), "--out", str(run / name),
                 "--overwrite", f"fit.stop.time_budget_s={fit_budget}", f"fit.relief={mode}")
    if not (recovered / "manifest.json").is_file():
        _cli("export", str(CONFIG), "--dataset", str(data), "--fit", str(fit), "--out",
             str(recovered), "--overwrite")
    truth = run / "true"
    if not (truth / "manifest.json").is_file():
        ds = read_dataset(data)
        spec = ds.material.spec
        maps = ds.load_maps([p.name for p in spec.params] + ["height", "normal"])
        out = {p.name: maps[p.name][..., :p.channels] for p in spec.params}
        out.update(height=maps["height"][..., :1], normal=maps["normal"])
        export_package(truth, ds.load_mesh(), out, ds.material, ds.height_scale)
    return data, truth, recovered


def grazing_frames(ds) -> list[int]:
    """Held-out frames whose camera sees the (planar) base mesh ≥ 70° from its normal."""
    mesh = ds.load_mesh()
    normal = mesh.normals.double().mean(0).numpy()
    normal /= np.linalg.norm(normal)
    centre = mesh.positions.double().mean(0).numpy()
    out = []
    for i in ds.split["test"]:
        d = ds.frames[i].camera.position - centre
        angle = math.degrees(math.acos(float(np.clip(d @ normal / np.linalg.norm(d), -1, 1))))
        if angle >= GRAZING_DEG:
            out.append(i)
    return out


def score(package_dir: Path, frames: list[Frame], settings: RenderSettings
          ) -> tuple[dict, dict]:
    """Per technique: mean PSNR against the frames' images, and the first frame's image."""
    pkg = load_package(package_dir)
    cam0 = frames[0].camera
    results, images = {}, {}
    with Viewer(pkg, cam0.width, cam0.height, settings) as viewer:
        for name in TECHNIQUES:
            values = []
            for k, frame in enumerate(frames):
                target = torch.from_numpy(read_exr(frame.image_path)[..., :3])
                img = torch.from_numpy(viewer.render(frame.camera, frame.lights, name))
                values.append(psnr(img, target))
                if k == 0:
                    images[name] = img.numpy()
            results[name] = {"psnr": float(np.mean(values)), "path": viewer.last_info.get(
                "displacement", "")}
    return results, images


def frame_times(package_dir: Path, frame: Frame, size: int, settings: RenderSettings) -> dict:
    pkg = load_package(package_dir)
    out = {}
    with Viewer(pkg, size, size, settings) as viewer:
        for name in TECHNIQUES:
            t = viewer.time_frames(frame.camera, frame.lights, name, frames=5)
            out[name] = {"draw_ms": t["draw_ms"], "frame_ms": t["frame_ms"]}
        device = viewer.device
    return {"size": size, "device": device, "techniques": out}


def table(results: dict) -> str:
    t, r, times = results["true"], results["recovered"], results["times"]["techniques"]
    normal = times["normal"]["draw_ms"]
    lines = [f"| technique | PSNR, true maps | PSNR, recovered maps | draw ms at "
             f"{results['times']['size']}² | × normal |", "|---|---|---|---|---|"]
    for name in TECHNIQUES:
        ms = times[name]["draw_ms"]
        lines.append(f"| {name} | {t[name]['psnr']:.2f} dB | {r[name]['psnr']:.2f} dB | "
                     f"{ms:.1f} | {ms / normal:.2f} |")
    lines.append("")
    fits = results["fits"]
    lines += ["| fit model | relief | height RMSE | normal error | albedo RMSE | held-out PSNR "
              "(grazing) | PSNR of the true maps | s/step | steps |", "|---|---|---|---|---|---|"
              "---|---|---|"]
    for name, m in fits.items():
        lines.append(f"| {name} | {m['relief']} | {m['height_rmse']:.3f} | "
                     f"{m['normal_mae_deg']:.2f}° | {m['albedo_rmse']:.4f} | "
                     f"{m['psnr_test']:.2f} dB | {m['psnr_test_true_maps']:.2f} dB | "
                     f"{m['seconds_per_step']:.3f} | {m['steps']} |")
    lines.append("")
    lines.append(f"Mitsuba 3's images of the displaced quad at held-out frames "
                 f"{results['frames']} (≥ {GRAZING_DEG:.0f}° from the normal); viewer on "
                 f"{results['times']['device']}; relief depth {results['depth_texels']:.1f} "
                 f"texels.")
    return "\n".join(lines) + "\n"


def picture(truth: np.ndarray, rows: list[dict]) -> np.ndarray:
    cells = [[truth] + [row[name] for name in TECHNIQUES] for row in rows]
    return np.concatenate([np.concatenate(c, 1) for c in cells], 0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=ROOT / "runs" / "relief")
    ap.add_argument("--fit-budget", type=float, default=120.0)
    ap.add_argument("--size", type=int, default=1024, help="frame-time image size")
    args = ap.parse_args()
    data, truth_pkg, recovered_pkg = prepare(args.run, args.fit_budget)
    ds = read_dataset(data)
    frames_idx = grazing_frames(ds)
    if not frames_idx:
        raise SystemExit("the dataset has no held-out frame ≥ 70° from the normal")
    frames = [ds.frames[i] for i in frames_idx]
    settings = RenderSettings()
    true_scores, true_images = score(truth_pkg, frames, settings)
    rec_scores, rec_images = score(recovered_pkg, frames, settings)
    times = frame_times(truth_pkg, frames[0], args.size, settings)
    res = int(read_exr(ds.maps["height"]).shape[0])
    mesh = ds.load_mesh()
    world_per_texel = mesh.uv_scale()[0] / res
    results = {"frames": frames_idx, "true": true_scores, "recovered": rec_scores,
               "times": times, "height_scale": ds.height_scale,
               "depth_texels": ds.height_scale / world_per_texel,
               "fit_budget_s": args.fit_budget,
               "fits": {name: {k: json.loads((args.run / name / "metrics.json").read_text())
                               .get(k) for k in FIT_KEYS} for name in FIT_MODELS}}
    DOCS.mkdir(parents=True, exist_ok=True)
    write_json(DOCS / "results.json", results)
    write_text(DOCS / "table.md", table(results))
    target = read_exr(frames[0].image_path)[..., :3]
    write_png(DOCS / "comparison.png", np.clip(picture(target, [true_images, rec_images]), 0, 1))
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
