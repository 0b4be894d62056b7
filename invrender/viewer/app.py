"""What the viewer is used for: offscreen screenshots of a package
(:func:`view_package`) and an interactive window (:func:`run_window`)."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from invrender.errors import InvrenderError
from invrender.export.package import Package, as_package
from invrender.io import write_exr, write_json, write_png
from invrender.mapping.techniques import DEFAULT_TECHNIQUES, TECHNIQUES, get_technique
from invrender.scene.camera import Camera, look_at, orbit_angles, orbit_point
from invrender.scene.lights import Light
from invrender.shading.settings import AlphaSettings, RenderSettings
from invrender.viewer.displacement import has_relief
from invrender.viewer.glsl import GL_REQUIRE, assemble_shader
from invrender.viewer.overlay import Overlay
from invrender.viewer.renderer import DEFAULT_MAX_LIGHTS, Viewer, fit_camera

__all__ = ["DEFAULT_TECHNIQUES", "has_display", "has_relief", "screenshot", "view_package",
           "run_window"]

_USE_SCREENSHOTS = "use offscreen screenshots (`invrender view`)"


def has_display() -> bool:
    """True when a window could be opened (``DISPLAY`` or ``WAYLAND_DISPLAY`` is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def screenshot(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Save a rendered ``[H, W, 3|4]`` linear image: ``.png`` as 8-bit sRGB (via
    :func:`invrender.io.write_png`), ``.exr`` as linear float32."""
    path = Path(path)
    rgb = np.asarray(image, dtype=np.float32)[..., :3]
    if path.suffix.lower() == ".png":
        write_png(path, rgb, srgb=True)
    elif path.suffix.lower() == ".exr":
        write_exr(path, rgb)
    else:
        raise InvrenderError(f"screenshot {path}: use a .png or .exr file name")
    return path


def _view_info(package_dir: str | os.PathLike | None, viewer: Viewer, lights: Sequence[Light],
               cameras: int) -> dict[str, Any]:
    s = viewer.settings
    return {"package": str(package_dir), "width": viewer.width, "height": viewer.height,
            "supersample": s.supersample, "lights": len(lights),
            "light_types": [getattr(lt, "type", "?") for lt in lights],
            "ambient": s.ambient, "light_samples": s.light_samples,
            "ambient_samples": s.ambient_samples, "background": list(s.background),
            "texture": asdict(s.texture), "shadows": viewer.shadow_description,
            "shadow_mode": s.shadows, "cameras": cameras,
            "device": viewer.device, "model": viewer.spec.name,
            "alpha_mode": viewer.alpha.mode, "alpha_cutoff": viewer.alpha.cutoff,
            "lightmap": viewer.use_lightmap, "textures": dict(viewer.texture_formats),
            "compressed_fallback": viewer.compressed_note, "techniques": {}, "files": {}}


def view_package(package_dir: str | os.PathLike | Package, cameras: Camera | Sequence[Camera],
                 lights: Sequence[Light], out_dir: str | os.PathLike,
                 techniques: Sequence[str] = DEFAULT_TECHNIQUES,
                 settings: RenderSettings | None = None, alpha: AlphaSettings | None = None,
                 *, timing_frames: int = 3) -> dict[str, Path]:
    """Offscreen screenshots of a package, one per technique (and camera).

    Writes ``out_dir/<technique>.png`` (sRGB) and ``.exr`` (linear) — with several
    cameras ``<technique>_<k:03d>.*`` — and ``out_dir/view.json`` with the device, the
    size, the model, the alpha mode and light-map use, the light types, the render
    settings, ``"shadows"`` (``"shadow maps (N px)"`` or ``"off"``, by
    ``settings.shadows`` and the mesh) and the median ms per frame of each technique
    (the shadow pass included; its own GL time under ``"shadow_ms"``). A technique that
    displaces by the height map is drawn as normal mapping on a package without relief
    (:meth:`Viewer.drawn_technique`: the same image; ``view.json`` says so under
    ``"skipped"``); ``"displacement"`` records how displacement was drawn
    (``"tessellation"`` or ``"cpu subdivision"``).

    Args:
        package_dir: a directory written by :func:`invrender.export.export_package`, or
            the :class:`~invrender.export.package.Package` loaded from one
            (``load_package(dir, compressed=False)``: the float maps only). Its BC1 / BC5
            maps are used where the driver decodes them (``view.json``: ``"textures"``,
            each map's format, and ``"compressed_fallback"``, the note where one was not).
        cameras: one camera or several; the images have the first one's size (the
            others' intrinsics are rescaled to it: pass ``fit_camera(camera, w, h)``
            for another size).
        lights: any lights of :mod:`invrender.scene.lights` (a dataset frame's).
        techniques: keys of :data:`invrender.mapping.techniques.TECHNIQUES`.
        settings: as :class:`~invrender.viewer.renderer.Viewer` (default
            :class:`RenderSettings`: the dataset renderer's and the fit's conventions).
        alpha: how the alpha map applies; None: the package's.
        timing_frames: frames timed per technique (after a warm-up).
    Returns:
        ``{name: png path}`` for each image (name = the file stem), plus ``"info"`` →
        the ``view.json`` path.
    """
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if not cams:
        raise InvrenderError("view needs at least one camera: give the dataset or a camera")
    techs = [get_technique(t) for t in techniques]
    if not techs:
        raise InvrenderError(f"no technique to view; choose from {', '.join(TECHNIQUES)}")
    package = as_package(package_dir)
    out = Path(out_dir)
    written: dict[str, Path] = {}
    with Viewer(package, cams[0].width, cams[0].height, settings, alpha,
                max_lights=max(DEFAULT_MAX_LIGHTS, len(lights))) as viewer:
        info = _view_info(package.path, viewer, lights, len(cams))
        for tech in techs:
            drawn = viewer.drawn_technique(tech.name).name
            if drawn != tech.name:
                # nothing to displace: the same image as normal mapping, without the
                # height-field work
                info.setdefault("skipped", {})[tech.name] = (
                    f"no relief (height_scale * height - bias is 0 everywhere): drawn "
                    f"with {drawn} mapping")
            for k, cam in enumerate(cams):
                name = tech.name if len(cams) == 1 else f"{tech.name}_{k:03d}"
                image = viewer.render(cam, lights, drawn)
                written[name] = screenshot(out / f"{name}.png", image)
                screenshot(out / f"{name}.exr", image)
                info["files"][name] = {"png": f"{name}.png", "exr": f"{name}.exr"}
            info["techniques"][tech.name] = viewer.time_frames(cams[0], lights, drawn,
                                                               timing_frames)
            if viewer.last_info.get("displacement"):
                info["displacement"] = viewer.last_info["displacement"]
    info["ms_per_frame"] = {t: v["frame_ms"] for t, v in info["techniques"].items()}
    write_json(out / "view.json", info)
    written["info"] = out / "view.json"
    return written


# --------------------------------------------------------------------------- window


class _Orbit:
    """The window's camera: an orbit around the mesh's centre, starting from a camera's
    position (re-aimed at the centre)."""

    def __init__(self, camera: Camera, target: np.ndarray) -> None:
        self.camera, self.target = camera, target
        self.radius, self.azimuth, self.elevation = orbit_angles(camera.position - target)

    def step(self, right: float, up: float, zoom_out: float) -> None:
        self.azimuth += 0.03 * right
        self.elevation = float(np.clip(self.elevation + 0.03 * up, -1.5, 1.5))
        self.radius *= 1.0 + 0.02 * zoom_out

    def view(self) -> Camera:
        eye = orbit_point(self.target, self.radius, self.azimuth, self.elevation)
        c = self.camera
        return Camera(look_at(eye, self.target), c.width, c.height, c.fl_x, c.fl_y, c.cx, c.cy)


def _import_glfw() -> Any:
    if not has_display():
        raise InvrenderError("no display (DISPLAY and WAYLAND_DISPLAY are unset): "
                             f"{_USE_SCREENSHOTS} instead")
    try:
        import glfw
    except ImportError:
        raise InvrenderError("the interactive viewer needs GLFW: `pip install glfw` (or "
                             f"{_USE_SCREENSHOTS})") from None
    return glfw


def _open_window(glfw: Any, width: int, height: int) -> Any:
    """An OpenGL 3.3 core window (not resizable), its context current."""
    glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
    glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
    glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
    glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
    glfw.window_hint(glfw.RESIZABLE, False)
    window = glfw.create_window(width, height, "invrender", None, None)
    if not window:
        raise InvrenderError(f"could not open an OpenGL 3.3 window; {_USE_SCREENSHOTS}")
    glfw.make_context_current(window)
    glfw.swap_interval(1)
    return window


class _Presenter:
    """Draws the viewer's supersampled float image to the window (box filter + sRGB,
    ``shaders/present.*.glsl``)."""

    def __init__(self, ctx: Any, viewer: Viewer, size: tuple[int, int]) -> None:
        vs, _ = assemble_shader("present.vert.glsl")
        fs, _ = assemble_shader("present.frag.glsl")
        self.ctx, self.viewer, self.size = ctx, viewer, size
        self.prog = ctx.program(vertex_shader=vs, fragment_shader=fs)
        self.prog["u_image"].value = 0
        self.quad = ctx.vertex_array(self.prog, [])

    def show(self) -> None:
        import moderngl

        if "u_supersample" in self.prog:
            self.prog["u_supersample"].value = self.viewer.supersample
        self.ctx.screen.use()
        self.ctx.viewport = (0, 0, *self.size)
        self.ctx.disable(moderngl.DEPTH_TEST)
        self.viewer.color_texture.use(location=0)
        self.quad.render(moderngl.TRIANGLES, vertices=3)

    def save(self, path: str | os.PathLike) -> None:
        """The screen as shown (sRGB) to an 8-bit PNG."""
        w, h = self.size
        shown = np.frombuffer(self.ctx.screen.read(viewport=(0, 0, w, h), components=3),
                              dtype=np.uint8).reshape(h, w, 3)[::-1]  # bottom row first
        write_png(path, shown / 255.0, srgb=False)

    def release(self) -> None:
        self.quad.release()
        self.prog.release()


def _keys(glfw: Any, window: Any) -> dict[str, float]:
    def down(key: int) -> float:
        return float(glfw.get_key(window, key) == glfw.PRESS)

    x, y = glfw.get_cursor_pos(window)
    return {"right": down(glfw.KEY_RIGHT) - down(glfw.KEY_LEFT),
            "up": down(glfw.KEY_UP) - down(glfw.KEY_DOWN),
            "zoom_out": down(glfw.KEY_MINUS) - down(glfw.KEY_EQUAL),
            "relief": down(glfw.KEY_RIGHT_BRACKET) - down(glfw.KEY_LEFT_BRACKET),
            "layers": down(glfw.KEY_PERIOD) - down(glfw.KEY_COMMA),
            "drag": float(glfw.get_mouse_button(window, glfw.MOUSE_BUTTON_LEFT) == glfw.PRESS),
            "cursor": (float(x), float(y)),
            "save": down(glfw.KEY_S), "quit": down(glfw.KEY_ESCAPE),
            **{f"tech{i}": down(glfw.KEY_1 + i) for i in range(9)}}


class _Controls:
    """What the window's keys and mouse change besides the camera: the height scale
    (``[`` / ``]``, 3 % per frame held), the march's layer counts (``,`` / ``.``, one
    step of 4 per press) and, dragging with the left button, the first light with a
    position (orbited about the mesh's centre)."""

    def __init__(self, viewer: Viewer, lights: Sequence[Light]) -> None:
        self.viewer, self.lights = viewer, list(lights)
        self.cursor: tuple[float, float] | None = None
        self.layers_held = 0.0

    def apply(self, keys: dict[str, Any]) -> None:
        v = self.viewer
        if keys["relief"]:
            v.height_scale = v.height_scale * (1.03 if keys["relief"] > 0 else 1 / 1.03)
        if keys["layers"] and keys["layers"] != self.layers_held:
            r = v.settings.relief
            top = int(np.clip(r.max_layers + 4 * keys["layers"], r.min_layers, 256))
            v.settings = replace(v.settings, relief=replace(r, max_layers=top))
        self.layers_held = keys["layers"]
        cursor = keys["cursor"] if keys["drag"] else None
        if cursor is not None and self.cursor is not None:
            self._drag_light(cursor[0] - self.cursor[0], cursor[1] - self.cursor[1])
        self.cursor = cursor

    def _drag_light(self, dx: float, dy: float) -> None:
        k = next((i for i, lt in enumerate(self.lights) if hasattr(lt, "position")), None)
        if k is None:
            return
        centre = self.viewer.center
        r, az, el = orbit_angles(np.asarray(self.lights[k].position, dtype=float) - centre)
        pos = orbit_point(centre, r, az + 0.01 * dx, float(np.clip(el - 0.01 * dy, -1.5, 1.5)))
        self.lights[k] = replace(self.lights[k], position=[float(x) for x in pos])

    def title(self, technique: str, ms: float) -> str:
        return "invrender — " + " — ".join(self.status(technique, ms))

    def status(self, technique: str, ms: float) -> list[str]:
        """The overlay's lines: the technique and frame time, then the relief controls."""
        r = self.viewer.settings.relief
        return [f"{technique}  {ms:.1f} ms ({1e3 / max(ms, 1e-6):.0f} fps)",
                f"height scale {self.viewer.height_scale:.4g}  layers "
                f"{r.min_layers}-{r.max_layers}"]


def _window_loop(glfw: Any, window: Any, viewer: Viewer, presenter: _Presenter,
                 orbit: _Orbit, lights: Sequence[Light], technique: str,
                 limits: tuple[int | None, str | os.PathLike | None],
                 overlay: Overlay) -> dict[str, Any]:
    max_frames, screenshot_path = limits
    names = list(TECHNIQUES)[:9]
    frames, total_ms = 0, 0.0
    controls = _Controls(viewer, lights)
    while not glfw.window_should_close(window):
        glfw.poll_events()
        keys = _keys(glfw, window)
        if keys["quit"]:
            break
        orbit.step(keys["right"], keys["up"], keys["zoom_out"])
        controls.apply(keys)
        technique = next((n for i, n in enumerate(names) if keys[f"tech{i}"]), technique)
        t0 = time.perf_counter()
        viewer.draw(orbit.view(), controls.lights, technique)
        presenter.show()
        viewer.ctx.finish()
        ms = 1e3 * (time.perf_counter() - t0)
        frames, total_ms = frames + 1, total_ms + ms
        glfw.set_window_title(window, controls.title(technique, ms))
        last = max_frames is not None and frames >= max_frames
        if screenshot_path is not None and (last or keys["save"]):
            presenter.save(screenshot_path)  # the frame, without the overlay
        overlay.draw(controls.status(technique, ms), presenter.size)
        glfw.swap_buffers(window)
        if last:
            break
    return {"frames": frames, "ms_per_frame": total_ms / max(frames, 1),
            "technique": technique, "overlay": overlay.lines}


def run_window(package_dir: str | os.PathLike | Package, camera: Camera, lights: Sequence[Light],
               technique: str = "normal", settings: RenderSettings | None = None,
               alpha: AlphaSettings | None = None, *, max_frames: int | None = None,
               screenshot_path: str | os.PathLike | None = None) -> dict[str, Any]:
    """An interactive window (GLFW) of ``camera``'s size: orbit the camera around the
    mesh's centre, starting from ``camera``'s position (the view is re-aimed at the
    centre).

    Keys: arrows orbit, ``+``/``-`` zoom, ``1``… switch technique (in
    :data:`~invrender.mapping.techniques.TECHNIQUES` order), ``[``/``]`` the height
    scale, ``,``/``.`` the march's layer count, the left mouse button drags the first
    positioned light around the mesh, ``S`` saves ``screenshot_path``, ``Esc`` quits.
    The title and an overlay in the top-left corner (:class:`~invrender.viewer.overlay.Overlay`)
    show the technique, ms per frame, the height scale and the layer counts.

    Args:
        package_dir: a package directory or its loaded ``Package`` (as
            :func:`view_package`).
        settings, alpha: as :class:`~invrender.viewer.renderer.Viewer`.
        max_frames: stop after this many frames (``None``: until closed).
        screenshot_path: where ``S`` (and the last frame) is saved as the sRGB PNG
            shown on screen, without the overlay.
    Returns:
        ``{"frames": n, "ms_per_frame": mean, "technique": last technique,
        "overlay": the last frame's overlay lines}``.
    Raises:
        InvrenderError: no display (``DISPLAY``/``WAYLAND_DISPLAY`` unset), no ``glfw``
            module, or no window could be opened.
    """
    glfw = _import_glfw()
    get_technique(technique)
    import moderngl

    package = as_package(package_dir)
    if not glfw.init():
        raise InvrenderError(f"GLFW could not initialise the display; {_USE_SCREENSHOTS}")
    try:
        window = _open_window(glfw, int(camera.width), int(camera.height))
        ctx = moderngl.create_context(require=GL_REQUIRE)
        size = glfw.get_framebuffer_size(window)
        viewer = Viewer(package, size[0], size[1], settings, alpha, ctx=ctx,
                        max_lights=max(DEFAULT_MAX_LIGHTS, len(lights)))
        presenter = _Presenter(ctx, viewer, size)
        try:
            orbit = _Orbit(fit_camera(camera, *size), viewer.center)
            return _window_loop(glfw, window, viewer, presenter, orbit, lights, technique,
                                (max_frames, screenshot_path), Overlay(ctx))
        finally:
            presenter.release()
            viewer.release()
            glfw.destroy_window(window)
    finally:
        glfw.terminate()
