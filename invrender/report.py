"""``report.md`` of a run: the measured figures and pictures, from the run's own files."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from invrender.io import linear_to_srgb, read_exr, write_png, write_text

TARGETS = {  # metric: (comparison, bound) — the demo's targets
    "albedo_rmse": ("<=", 0.02),
    "normal_mae_deg": ("<=", 2.0),
    "roughness_rmse_constrained": ("<=", 0.05),
    "psnr_test": (">=", 38.0),
    "fit_seconds": ("<=", 300.0),
}


def _load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _tile(img: np.ndarray, srgb: bool) -> np.ndarray:
    img = img if img.ndim == 3 else img[..., None]
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, -1)
    img = np.clip(img[..., :3], 0, 1)
    return linear_to_srgb(img) if srgb else img


def _param_tile(x: np.ndarray, param) -> np.ndarray:
    """A parameter map scaled into [0, 1] by its declared range (log for log-scale
    parameters such as shininess); colour maps shown in sRGB."""
    if param.srgb:
        return _tile(x, True)
    lo, hi = float(param.lo), float(param.hi)
    if param.log and lo > 0:
        x, lo, hi = np.log(np.maximum(x, lo)), np.log(lo), np.log(hi)
    return _tile((x - lo) / (hi - lo) if hi > lo else x, False)


def maps_figure(run_dir: Path, out: Path) -> Path | None:
    """True maps (top row) over recovered maps (bottom row): every parameter map of the
    dataset's model, normal, height, plus the mask of texels whose lobe parameters some
    frame constrains."""
    from invrender.errors import InvrenderError
    from invrender.shading.models import Material

    gt, fit = run_dir / "dataset" / "gt", run_dir / "fit" / "maps"
    try:
        spec = Material.from_json(_load(run_dir / "dataset" / "transforms.json").get(
            "material", {})).spec
    except InvrenderError:
        return None
    params = [p for p in spec.params if (gt / f"{p.name}.exr").is_file()
              and (fit / f"{p.name}.exr").is_file()]
    if not params or not (gt / "normal.exr").is_file() or not (fit / "normal.exr").is_file():
        return None
    rows = []
    for src in (gt, fit):
        tiles = [_param_tile(read_exr(src / f"{p.name}.exr")[..., :p.channels], p)
                 for p in params]
        tiles.append(_tile(read_exr(src / "normal.exr"), False))
        h = read_exr(src / "height.exr")[..., 0]
        tiles.append(_tile((h - h.min()) / max(float(h.max() - h.min()), 1e-9), False))
        rows.append(tiles)
    size = rows[0][0].shape[0]
    mask_path = fit / "constrained.png"
    if mask_path.is_file():
        from invrender.io import read_png

        mask = read_png(mask_path)[..., :1]
        rows[0].append(np.ones((size, size, 3)))
        rows[1].append(_tile(mask, False))
    pad = np.ones((size, 4, 3))
    img = np.concatenate([np.concatenate(sum(([t, pad] for t in r), [])[:-1], 1)
                          for r in rows], 0)
    write_png(out, img, srgb=False)
    return out


def viewer_figure(run_dir: Path, out: Path) -> Path | None:
    """The dataset image of the viewed frame next to the viewer's screenshots."""
    view = _load(run_dir / "viewer" / "view.json")
    done = _load(run_dir / "viewer" / ".done")
    ds = _load(run_dir / "dataset" / "transforms.json")
    if not view or "frame" not in done or not ds:
        return None
    tiles = [_tile(read_exr(run_dir / "dataset" / ds["frames"][done["frame"]]["file_path"]),
                   True)]
    for files in view.get("files", {}).values():
        tiles.append(_tile(read_exr(run_dir / "viewer" / files["exr"]), True))
    pad = np.ones((tiles[0].shape[0], 4, 3))
    write_png(out, np.concatenate(sum(([t, pad] for t in tiles), [])[:-1], 1), srgb=False)
    return out


def curve_figure(run_dir: Path, out: Path) -> Path | None:
    path = run_dir / "fit" / "curve.csv"
    if not path.is_file():
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with path.open() as f:
        rows = list(csv.DictReader(f))
    step = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].semilogy(step, [float(r["loss"]) for r in rows])
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("loss")
    evals = [r for r in rows if r.get("albedo_rmse")]
    for key, label in (("albedo_rmse", "albedo RMSE"),
                       ("roughness_rmse_constrained", "roughness RMSE (constrained)"),
                       ("height_rmse", "height RMSE")):
        if evals and evals[0].get(key):
            ax[1].semilogy([int(r["step"]) for r in evals], [float(r[key]) for r in evals],
                           label=label)
    if evals and evals[0].get("normal_mae_deg"):
        ax[1].semilogy([int(r["step"]) for r in evals],
                       [float(r["normal_mae_deg"]) / 100 for r in evals],
                       label="normal error (deg / 100)")
    ax[1].set_xlabel("step")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def metrics_table(metrics: dict, render_info: dict, view: dict) -> str:
    lines = ["| metric | measured | target |", "|---|---|---|"]
    names = [
        ("albedo_rmse", "albedo RMSE"),
        ("albedo_rmse_well", "albedo RMSE, well-observed texels"),
        ("roughness_rmse_constrained", "roughness RMSE, constrained texels"),
        ("roughness_rmse", "roughness RMSE, all texels"),
        ("constrained_fraction", "fraction of texels constrained"),
        ("normal_mae_deg", "normal mean angular error (deg)"),
        ("normal_mae_deg_well", "normal mean angular error, well-observed texels (deg)"),
        ("well_observed_fraction", "fraction of texels well observed"),
        ("height_rmse", "height RMSE (map units, mean removed)"),
        ("psnr_train", "PSNR re-rendered train views (dB)"),
        ("psnr_test", "PSNR held-out views (dB)"),
        ("psnr_test_true_maps", "PSNR held-out views with the true maps (dB)"),
        ("fit_seconds", "fit time (s)"),
        ("seconds_per_step", "seconds per step"),
        ("steps", "steps"),
        ("stop_reason", "stopped by"),
    ]
    for key, label in names:
        if key in metrics:
            t = TARGETS.get(key)
            lines.append(f"| {label} | {_fmt(metrics[key])} | "
                         f"{t[0] + ' ' + _fmt(t[1]) if t else ''} |")
    if render_info:
        lines.append(f"| Mitsuba noise RMS at {render_info.get('spp')} spp | "
                     f"{_fmt(render_info.get('noise_rms'))} | below the fit's error |")
        lines.append(f"| render time (s, {render_info.get('frames')} frames) | "
                     f"{_fmt(render_info.get('seconds'))} | |")
    for tech, ms in view.get("ms_per_frame", {}).items():
        lines.append(f"| viewer '{tech}' ms per frame ({view.get('device', '?')}) | "
                     f"{_fmt(float(ms))} | |")
    return "\n".join(lines)


def write_report(run_dir: Path, total_seconds: float | None = None) -> Path:
    """Write ``run_dir/report.md`` and its figures under ``run_dir/report/``."""
    run_dir = Path(run_dir)
    figs = run_dir / "report"
    metrics = _load(run_dir / "fit" / "metrics.json")
    render_info = _load(run_dir / "dataset" / "render_info.json")
    view = _load(run_dir / "viewer" / "view.json")
    maps_png = maps_figure(run_dir, figs / "maps.png")
    viewer_png = viewer_figure(run_dir, figs / "viewer.png")
    curve_png = curve_figure(run_dir, figs / "curve.png")
    parts = [f"# Run `{run_dir.name}`", ""]
    if total_seconds is not None:
        parts += [f"Total wall time: {total_seconds:.0f} s.", ""]
    parts += ["## Figures", "", metrics_table(metrics, render_info, view), ""]
    if maps_png:
        parts += ["## Maps", "", "Top: true; bottom: recovered. Albedo, roughness, normal, "
                  "height, and (bottom right) the texels whose roughness some train frame "
                  "constrains.", "", "![maps](report/maps.png)", ""]
    if viewer_png:
        parts += ["## Viewer", "", "Left: the Mitsuba image of the viewed frame; then the "
                  "real-time viewer with the recovered maps: " + ", ".join(
                      view.get("files", {})) + ".", "", "![viewer](report/viewer.png)", ""]
    if curve_png:
        parts += ["## Convergence", "", "![curve](report/curve.png)", ""]
    path = run_dir / "report.md"
    write_text(path, "\n".join(parts))
    return path
