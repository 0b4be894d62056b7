"""The stages of a run, each reading the previous stage's files only.

``render``: scene config → ``dataset/``; ``fit``: ``dataset/`` → ``fit/``;
``export``: ``fit/maps`` → ``export/``; ``view``: ``export/`` → ``viewer/``;
``report``: everything → ``report.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from invrender.config import Config, SceneConfig
from invrender.errors import InvrenderError
from invrender.io import atomic_directory, directory_lock, read_json, write_exr, write_json
from invrender.scene.camera import orbit_cameras
from invrender.scene.lights import PointLight
from invrender.scene.maps import encode_normal
from invrender.scene.mesh import Mesh, load_mesh, make_quad, save_obj

DONE = ".done"

DEFAULT_LIGHTS = [
    PointLight([1.7, 1.6, 1.1], [7.0, 7.0, 7.0]),
    PointLight([-1.5, 1.9, 0.6], [7.0, 7.0, 7.0]),
    PointLight([0.3, 1.5, -1.8], [7.0, 7.0, 7.0]),
]


def stage_done(stage_dir: Path) -> bool:
    return (stage_dir / DONE).is_file()


def partial_directory(stage_dir: Path) -> Path:
    """Where a stage works until it succeeds (``<stage>.partial``, beside it)."""
    return stage_dir.with_name(stage_dir.name + ".partial")


@contextlib.contextmanager
def stage_directory(stage_dir: Path, overwrite: bool, resume: bool) -> Iterator[Path]:
    """The folder a stage writes into, without ever losing earlier outputs
    (:func:`invrender.io.atomic_directory`).

    The stage holds ``<stage>.lock`` (:func:`invrender.io.directory_lock`: a second
    process on the same stage is refused, naming the first's pid) and works in
    ``<stage>.partial``; the result replaces ``stage_dir`` only when it succeeds; a
    failed or interrupted stage leaves ``stage_dir`` as it was and its partial outputs
    (checkpoints) for ``resume``. An existing, non-empty
    ``stage_dir`` is an error unless ``overwrite`` (a fresh start) or ``resume`` (the
    stage continues its partial outputs, or the finished ones).

    Yields:
        The directory to write into.
    """
    stage_dir = Path(stage_dir)
    partial = partial_directory(stage_dir)
    exists = stage_dir.exists() and any(stage_dir.iterdir())
    if exists and not (overwrite or resume):
        raise InvrenderError(f"{stage_dir} already exists; pass --overwrite to replace it "
                             "or --resume to continue it")
    with directory_lock(stage_dir, "a stage"):
        if not resume and partial.exists():
            shutil.rmtree(partial)
        if resume and exists and not partial.exists():
            shutil.copytree(stage_dir, partial)
        with atomic_directory(stage_dir, partial) as work:
            yield work


def mark_done(stage_dir: Path, info: dict) -> None:
    write_json(stage_dir / DONE, info)


def scene_lights(cfg: Config) -> list[PointLight]:
    if cfg.render.lights:
        return [PointLight(list(lt.position), list(lt.intensity)) for lt in cfg.render.lights]
    return list(DEFAULT_LIGHTS)


def render_surface(sc: SceneConfig, mesh: Mesh, maps: dict) -> tuple[Mesh, dict, dict]:
    """What Mitsuba renders for ``sc.surface``: ``(mesh, maps, transforms.json keys)``.

    ``"normal_map"``: the base mesh and the maps as they are (the normal map on the
    BSDF). ``"displaced"``: the base mesh subdivided (``displacement_texels_per_edge``,
    at most ``displacement_max_faces``) and displaced by the true height
    (:func:`invrender.mapping.displace.displaced_mesh`, bias 0), shaded with its own
    vertex normals: the maps without ``normal``. The keys record which (and the
    subdivision) for ``transforms.json``.
    """
    if sc.surface == "normal_map":
        return mesh, maps, {"surface": sc.surface}
    from invrender.mapping.displace import displaced_mesh, subdivision_levels

    height = maps["height"][..., :1]
    levels = subdivision_levels(mesh, (int(height.shape[0]), int(height.shape[1])),
                                sc.displacement_texels_per_edge, sc.displacement_max_faces)
    shown = displaced_mesh(mesh, height, sc.height_scale, 0.0, levels=levels)
    keys = {"surface": sc.surface,
            "displacement": {"levels": levels, "faces": shown.num_faces,
                             "height_scale": sc.height_scale, "bias": 0.0}}
    return shown, {k: v for k, v in maps.items() if k != "normal"}, keys


def render_stage(cfg: Config, out: Path, log=print) -> dict:
    """Build the scene from ``cfg`` and render the dataset into ``out`` with Mitsuba."""
    from invrender.data.dataset import write_transforms
    from invrender.data.mitsuba_scene import RenderJob, render_frames, render_masks
    from invrender.data.mitsuba_variant import choose_variant
    from invrender.data.procedural import procedural_param_maps
    from invrender.mapping.height import normal_from_height
    from invrender.mapping.metric import texel_metric

    t0 = time.perf_counter()
    sc, rc = cfg.scene, cfg.render
    mesh = make_quad(sc.quad_size) if sc.mesh == "quad" else load_mesh(sc.mesh)
    material = cfg.material.as_material()
    # the true normal map in the frame Mitsuba's normalmap applies it in (each face's
    # dp/du), so the images show the displaced surface's normals
    metric = texel_metric(mesh, (sc.map_resolution, sc.map_resolution), "face")
    maps = procedural_param_maps(material.spec.params, sc.map_resolution,
                                 lambda h: normal_from_height(h, sc.height_scale, metric),
                                 sc.seed, tuple(sc.roughness_range))
    cameras = orbit_cameras(rc.views, rc.radius, list(rc.elevations_deg), rc.width, rc.height,
                            rc.fov_deg, rc.azimuth_offset_deg)
    lights = scene_lights(cfg)
    jobs, frames_json, train, test = [], [], [], []
    n_train_cams = rc.views - rc.test_views
    for c, cam in enumerate(cameras):
        for k, light in enumerate(lights):
            idx = len(jobs)
            jobs.append(RenderJob(c, [light]))
            frames_json.append({"file_path": f"images/cam{c:03d}_light{k}.exr",
                                "transform_matrix": cam.camera_to_world.tolist(),
                                "lights": [light.to_json()],
                                "mask_path": f"masks/cam{c:03d}.exr"})
            (train if c < n_train_cams else test).append(idx)
    from tqdm import tqdm

    # The images and masks are of the surface as rendered; the dataset keeps the base mesh.
    shown, shown_maps, surface_keys = render_surface(sc, mesh, maps)
    bar = tqdm(total=len(jobs), desc="render", unit="frame", dynamic_ncols=True)
    images = render_frames(shown, shown_maps, material, cameras, jobs, rc.spp, rc.seed,
                           progress=lambda: bar.update(1))
    bar.close()
    for fr, img in zip(frames_json, images, strict=True):
        write_exr(out / fr["file_path"], img)
    for c, mask in enumerate(render_masks(shown, cameras, rc.spp, rc.seed)):
        write_exr(out / f"masks/cam{c:03d}.exr", mask)
    # Noise: the first held-out frame rendered again with another seed.
    probe = test[0] if test else 0
    again = render_frames(shown, shown_maps, material, cameras, [jobs[probe]], rc.spp,
                          rc.seed + 1)[0]
    covered = images[probe].sum(-1) > 0
    noise_rms = float(np.sqrt(((again - images[probe]) ** 2)[covered].mean() / 2))
    save_obj(mesh, out / "mesh.obj")
    gt = {**{k: v for k, v in maps.items() if k != "normal"},
          "normal": encode_normal(maps["normal"])}
    for k, v in gt.items():
        write_exr(out / "gt" / f"{k}.exr", v.numpy())
    cam0 = cameras[0]
    write_transforms(out, frames_json, "mesh.obj", material, sc.height_scale,
                     {"train": train, "test": test},
                     {k: f"gt/{k}.exr" for k in gt},
                     extra={"camera_angle_x": float(np.radians(cam0.fov_x_deg)),
                            "w": cam0.width, "h": cam0.height,
                            "pixel_filter": cam0.pixel_filter.to_json(), **surface_keys})
    info = {"frames": len(jobs), "cameras": len(cameras), "lights": len(lights),
            "spp": rc.spp, "mitsuba_variant": choose_variant(), **surface_keys,
            "noise_rms": noise_rms, "noise_psnr_db": float(-10 * np.log10(max(
                noise_rms ** 2, 1e-30))),
            "seconds": round(time.perf_counter() - t0, 2)}
    write_json(out / "render_info.json", info)
    mark_done(out, info)
    log(f"[render] {len(jobs)} frames ({len(cameras)} cameras x {len(lights)} lights) at "
        f"{rc.spp} spp in {info['seconds']} s, surface {sc.surface} ({shown.num_faces} "
        f"faces); noise RMS {noise_rms:.2e} -> {out}")
    return info


def fit_stage(cfg: Config, dataset_dir: Path, out: Path, resume: bool, log=print) -> dict:
    from invrender.data.dataset import read_dataset
    from invrender.fit.loop import Fitter

    ds = read_dataset(dataset_dir, allow_outside=cfg.allow_outside_paths)
    fitter = Fitter(ds, cfg.fit, out)
    obs = fitter.observation.summary()
    log(f"[fit] {len(ds.split['train'])} train / {len(ds.split['test'])} test frames, "
        f"{fitter.train.cameras} cameras rasterized once in {fitter.setup_seconds:.1f} s; "
        f"maps {fitter.resolution[0]}x{fitter.resolution[1]}, "
        f"{obs['texels_unobserved']} of {obs['texels']} texels unobserved; shadows: "
        f"{'traced' if fitter.occlusion is not None else 'none (the mesh cannot shadow itself)'}"
        f"; parallax-aware model: {fitter.relief} ({fitter.relief_reason})")
    metrics = fitter.run(resume=resume)
    mark_done(out, {"steps": metrics["steps"]})
    keys = ["albedo_rmse", "roughness_rmse_constrained", "roughness_rmse",
            "normal_mae_deg", "height_rmse", "psnr_train", "psnr_test", "fit_seconds",
            "steps"]
    log("[fit] " + ", ".join(f"{k} {metrics[k]:.4g}" for k in keys if k in metrics)
        + f" ({metrics['stop_reason']}) -> {out}")
    return metrics


def normalize_height(height: torch.Tensor, height_scale: float
                     ) -> tuple[torch.Tensor, float, float]:
    """``(h, scale, bias)``: the same surface, ``scale · h − bias = height_scale · height``,
    with ``h`` in [0, 1] and 1 at the top: shifted to ``max = 1``, and where its range
    exceeds 1 rescaled with ``scale = height_scale · range`` (slopes are unchanged). The
    bias keeps the fitted relief where the fit put it relative to the mesh (a
    parallax-aware fit places it; a normal-only fit leaves its level arbitrary)."""
    lo, hi = float(height.min()), float(height.max())
    span = hi - lo
    if span > 1.0:
        return (height - lo) / span, height_scale * span, -height_scale * lo
    return height - hi + 1.0, height_scale, height_scale * (1.0 - hi)


def export_stage(cfg: Config, dataset_dir: Path, fit_dir: Path, out: Path, log=print) -> dict:
    from invrender.data.dataset import read_dataset
    from invrender.export.package import ExportOptions, export_package
    from invrender.io import read_exr
    from invrender.scene.maps import decode_normal
    ds = read_dataset(dataset_dir, allow_outside=cfg.allow_outside_paths)
    fm = read_json(fit_dir / "metrics.json")
    maps_dir = fit_dir / "maps"
    spec = ds.material.spec
    m = {k: torch.from_numpy(read_exr(maps_dir / f"{k}.exr"))
         for k in [p.name for p in spec.params] + ["height", "normal"]}
    height, height_scale, height_bias = normalize_height(
        m["height"][..., :1], float(fm.get("height_scale", ds.height_scale)))
    maps = {p.name: m[p.name][..., :p.channels] for p in spec.params}
    maps.update(height=height, normal=decode_normal(m["normal"][..., :3]))
    refined = fit_dir / "mesh.obj"  # written by fit.refine_vertices
    mesh = load_mesh(refined) if refined.is_file() else ds.load_mesh()
    manifest = export_package(out, mesh, maps, ds.material, height_scale,
                              height_bias=height_bias,
                              options=ExportOptions(cfg.export.compress,
                                                    str(fm.get("tangent_frame", "vertex"))))
    mark_done(out, {"files": len(manifest.get("files", {}))})
    log(f"[export] package -> {out}")
    return manifest


def view_camera_index(cfg: Config, ds) -> int:
    if cfg.view.camera >= 0:
        if cfg.view.camera >= len(ds.frames):
            raise InvrenderError(f"config key 'view.camera' must be < {len(ds.frames)} "
                                 f"(frames in the dataset), got {cfg.view.camera}")
        return cfg.view.camera
    return ds.split["test"][0] if ds.split["test"] else 0


def view_stage(cfg: Config, dataset_dir: Path, package_dir: Path, out: Path,
               turntable: bool = False, log=print, fit_dir: Path | None = None) -> dict:
    """Screenshots of the package from a dataset frame's camera under its lights (and,
    with ``turntable``, ``turntable.mp4``: one turn about the mesh with the last of
    ``view.techniques``); where ``fit_dir`` holds refined poses (``cameras.json``,
    ``fit.refine_cameras``) the frame's refined pose is used."""
    from invrender.data.dataset import read_dataset
    from invrender.export.package import load_package
    from invrender.viewer import view_package

    ds = read_dataset(dataset_dir, allow_outside=cfg.allow_outside_paths)
    idx = view_camera_index(cfg, ds)
    frame = ds.frames[idx]
    camera = frame.camera
    refined = Path(fit_dir) / "cameras.json" if fit_dir is not None else None
    if refined is not None and refined.is_file():
        rows = {r["frame"]: r["transform_matrix"] for r in read_json(refined)["frames"]}
        if idx in rows:
            camera = dataclasses.replace(
                camera, camera_to_world=np.asarray(rows[idx], dtype=np.float64))
    vc = cfg.view
    package = load_package(package_dir, compressed=vc.compressed_textures)
    info = view_package(package, [camera], frame.lights, out,
                        techniques=tuple(vc.techniques), settings=vc.render)
    info = {"frame": idx, "refined_pose": camera is not frame.camera,
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in info.items()}}
    if turntable:
        from invrender.viewer.turntable import write_turntable

        info["turntable"] = write_turntable(package, camera, frame.lights,
                                            out / "turntable.mp4", vc.techniques[-1],
                                            vc.render, frames=vc.turntable_frames,
                                            fps=vc.turntable_fps)
        info["turntable"]["path"] = "turntable.mp4"
        view_json = out / "view.json"
        write_json(view_json, {**read_json(view_json), "turntable": info["turntable"]})
    mark_done(out, info)
    log(f"[view] screenshots of frame {idx} -> {out}")
    return info
