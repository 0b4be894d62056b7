"""Render the generalization suite's datasets with Mitsuba 3 (deterministic).

    .venv/bin/python experiments/generalization/make_datasets.py [--scenes a,b] [--out DIR]

Each scene of ``scenes.py`` becomes ``data/<scene>/`` in the documented dataset format
(``transforms.json`` with per-frame lights and masks, ``images/*.exr``, ``masks/*.exr``,
``gt/*.exr`` with the ``"maps"`` key, ``mesh.obj``, ``render_info.json``), exactly as
``invrender.pipeline.render_stage`` writes the demo: the true maps are
``procedural_param_maps`` of the model's parameters with the normal map derived from the
height through the mesh's per-texel metric (the displaced surface's normal). A scene is
written into a staging folder and moved into place when complete.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from scenes import CHECKS, SCENES, SceneSpec, check_handedness  # noqa: E402

from invrender.data.dataset import write_transforms  # noqa: E402
from invrender.data.mitsuba_scene import render_frames, render_masks  # noqa: E402
from invrender.data.mitsuba_variant import choose_variant  # noqa: E402
from invrender.data.procedural import procedural_param_maps  # noqa: E402
from invrender.io import write_exr, write_json  # noqa: E402
from invrender.mapping.height import normal_from_height  # noqa: E402
from invrender.mapping.metric import texel_metric  # noqa: E402
from invrender.scene.maps import encode_normal  # noqa: E402
from invrender.scene.mesh import save_obj  # noqa: E402

DATA = HERE / "data"


def make_dataset(spec: SceneSpec, out: Path, log=print) -> dict:
    """Render ``spec`` into ``out`` (replaced when it exists); returns render_info."""
    t0 = time.perf_counter()
    stage = out.with_name(f".{out.name}.partial")
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    built = spec.build(stage)
    mesh = built.mesh
    if not check_handedness(mesh):
        raise RuntimeError(f"{spec.name}: the mesh has faces of handedness -1; Mitsuba's "
                           "normalmap would read them mirrored")
    R = spec.map_resolution
    material = spec.material
    metric = texel_metric(mesh, (R, R), "face")  # Mitsuba's normalmap frame
    maps = procedural_param_maps(material.spec.params, R,
                                 lambda h: normal_from_height(h, spec.height_scale, metric),
                                 spec.seed, tuple(spec.roughness_range))
    frames_json, train, test = [], [], []
    per_camera: dict[int, int] = {}
    for idx, job in enumerate(built.jobs):
        c = job.camera_index
        k = per_camera.get(c, 0)
        per_camera[c] = k + 1
        cam = built.cameras[c]
        frames_json.append({"file_path": f"images/cam{c:03d}_frame{k}.exr",
                            "transform_matrix": cam.camera_to_world.tolist(),
                            "lights": [lt.to_json() for lt in job.lights],
                            "mask_path": f"masks/cam{c:03d}.exr"})
        (test if c in built.test_cameras else train).append(idx)
    film = spec.pixel_filter
    cameras = [replace(c, pixel_filter=film) for c in built.cameras]
    images = render_frames(mesh, maps, material, cameras, built.jobs, spec.spp, spec.seed)
    for fr, img in zip(frames_json, images, strict=True):
        write_exr(stage / fr["file_path"], img)
    for c, mask in enumerate(render_masks(mesh, cameras, spec.spp, spec.seed)):
        write_exr(stage / f"masks/cam{c:03d}.exr", mask)
    probe = test[0] if test else 0
    again = render_frames(mesh, maps, material, cameras, [built.jobs[probe]], spec.spp,
                          spec.seed + 1)[0]
    covered = images[probe].sum(-1) > 0
    noise_rms = float(np.sqrt(((again - images[probe]) ** 2)[covered].mean() / 2))
    save_obj(mesh, stage / "mesh.obj")
    gt = {**{k: v for k, v in maps.items() if k != "normal"},
          "normal": encode_normal(maps["normal"])}
    for k, v in gt.items():
        write_exr(stage / "gt" / f"{k}.exr", v.numpy())
    cam0 = built.cameras[0]
    write_transforms(stage, frames_json, "mesh.obj", material, spec.height_scale,
                     {"train": train, "test": test}, {k: f"gt/{k}.exr" for k in gt},
                     extra={"camera_angle_x": float(np.radians(cam0.fov_x_deg)),
                            "w": cam0.width, "h": cam0.height,
                            "generator": f"experiments/generalization: {spec.name}",
                            "pixel_filter": film.to_json()})
    info = {"scene": spec.name, "frames": len(built.jobs), "cameras": len(built.cameras),
            "train_frames": len(train), "test_frames": len(test),
            "vertices": int(mesh.positions.shape[0]), "faces": mesh.num_faces,
            "map_resolution": R, "image_size": [cam0.width, cam0.height], "spp": spec.spp,
            "mitsuba_variant": choose_variant(), "noise_rms": noise_rms,
            "noise_psnr_db": float(-10 * np.log10(max(noise_rms ** 2, 1e-30))),
            "seconds": round(time.perf_counter() - t0, 2)}
    write_json(stage / "render_info.json", info)
    shutil.rmtree(out, ignore_errors=True)
    stage.rename(out)
    log(f"[{spec.name}] {info['frames']} frames ({info['cameras']} cameras), "
        f"{R}x{R} maps, {cam0.width}x{cam0.height} images at {spec.spp} spp in "
        f"{info['seconds']} s; noise PSNR {info['noise_psnr_db']:.1f} dB -> {out}")
    return info


def parse_scenes(text: str | None) -> list[str]:
    """Scene names from ``"a,b"`` (None or empty: all); unknown names are an error."""
    names = [s.strip() for s in (text or "").split(",") if s.strip()] or list(SCENES)
    bad = [n for n in names if n not in SCENES and n not in CHECKS]
    if bad:
        raise SystemExit(f"unknown scene(s) {bad}; known: {', '.join([*SCENES, *CHECKS])}")
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", help=f"comma-separated subset of {', '.join(SCENES)}, or "
                    f"the datasets outside the table: {', '.join(CHECKS)}")
    ap.add_argument("--out", type=Path, default=DATA, help="folder of the datasets")
    args = ap.parse_args(argv)
    for name in parse_scenes(args.scenes):
        make_dataset({**SCENES, **CHECKS}[name], args.out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
