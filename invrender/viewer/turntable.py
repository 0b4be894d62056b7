"""A turntable video of a package: the camera orbits the mesh's centre about the world's
up axis (``+y``) through one full turn, each frame drawn offscreen by the viewer and
written as an H.264 MP4 (imageio with its ffmpeg plugin), atomically."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from invrender.errors import InvrenderError
from invrender.export.package import Package, as_package
from invrender.io import atomic_path, linear_to_srgb
from invrender.mapping.techniques import get_technique
from invrender.scene.camera import Camera, look_at, orbit_angles, orbit_point
from invrender.scene.lights import Light
from invrender.shading.settings import RenderSettings
from invrender.viewer.renderer import DEFAULT_MAX_LIGHTS, Viewer, fit_camera

__all__ = ["orbit_cameras_about", "write_turntable"]


def orbit_cameras_about(camera: Camera, center: np.ndarray, frames: int) -> list[Camera]:
    """``frames`` cameras at ``camera``'s distance and height from ``center``, evenly
    spaced in azimuth about ``+y`` from ``camera``'s position, aimed at ``center``."""
    radius, start, elevation = orbit_angles(camera.position - center)
    return [Camera(look_at(orbit_point(center, radius, start + 2.0 * math.pi * k / frames,
                                       elevation), center),
                   camera.width, camera.height, camera.fl_x, camera.fl_y, camera.cx, camera.cy)
            for k in range(frames)]


def _writer(path: Path, fps: int) -> Any:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the plugin that writes MP4)
    except ImportError:
        raise InvrenderError("the turntable video needs imageio and imageio-ffmpeg: `pip "
                             "install imageio imageio-ffmpeg`") from None
    return imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                              quality=8, macro_block_size=1, pixelformat="yuv420p")


def write_turntable(package_dir: str | os.PathLike | Package, camera: Camera,
                    lights: Sequence[Light], path: str | os.PathLike,
                    technique: str = "relief_shadow", settings: RenderSettings | None = None,
                    *, frames: int = 72, fps: int = 24) -> dict:
    """Write a turntable video of the package to ``path`` (``.mp4``).

    Args:
        package_dir: a package directory or its loaded ``Package`` (as
            :func:`~invrender.viewer.app.view_package`).
        camera: the first frame's camera (its size, rounded up to even for H.264, and
            its distance and height from the mesh's centre); lights: fixed in the world.
        technique: a key of :data:`~invrender.mapping.techniques.TECHNIQUES` (drawn as
            normal mapping where the package has no relief).
        settings: the viewer's sampling (default :class:`RenderSettings`).
        frames: views in one full turn; fps: frames per second of the video.
    Returns:
        ``{"path", "frames", "fps", "width", "height", "technique", "drawn",
        "ms_per_frame"}``.
    """
    get_technique(technique)
    if isinstance(frames, bool) or int(frames) < 2 or isinstance(fps, bool) or int(fps) < 1:
        raise InvrenderError(f"a turntable needs frames >= 2 and fps >= 1, got {frames}, {fps}")
    width, height = camera.width + camera.width % 2, camera.height + camera.height % 2
    package = as_package(package_dir)
    path = Path(path)
    with Viewer(package, width, height, settings,
                max_lights=max(DEFAULT_MAX_LIGHTS, len(lights))) as viewer:
        cams = orbit_cameras_about(fit_camera(camera, width, height), viewer.center, int(frames))
        t0 = time.perf_counter()
        with atomic_path(path) as tmp:
            writer = _writer(tmp, int(fps))
            try:
                for cam in cams:
                    img = viewer.render(cam, lights, technique)
                    writer.append_data(np.round(255.0 * np.clip(linear_to_srgb(img), 0, 1))
                                       .astype(np.uint8))
            finally:
                writer.close()
        drawn = viewer.last_info.get("drawn", technique)
        ms = 1e3 * (time.perf_counter() - t0) / len(cams)
    return {"path": str(path), "frames": len(cams), "fps": int(fps), "width": width,
            "height": height, "technique": technique, "drawn": drawn,
            "ms_per_frame": round(ms, 2)}
