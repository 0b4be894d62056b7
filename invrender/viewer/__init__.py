"""The moderngl real-time runtime: offscreen (EGL) screenshots or a window.

Public API (see :mod:`invrender.viewer.runtime`):

- :class:`Viewer` ``(package, width, height, backend="egl", supersample=2, ...)`` with
  ``render(camera, lights, technique) -> [H, W, 3]`` float32 linear radiance
- :data:`TECHNIQUES` / :func:`register_technique`: ``"none"``, ``"normal"``, ``"parallax"``
- :func:`view_package` ``(package_dir, cameras, lights, out_dir, ...)``: screenshots
- :func:`run_window`: interactive window (needs a display and ``glfw``)
- :func:`screenshot` ``(path, image)``: ``.png`` (sRGB) or ``.exr`` (linear)
"""

from invrender.viewer.runtime import (
    TECHNIQUES,
    Technique,
    Viewer,
    create_gl_context,
    get_technique,
    has_display,
    register_technique,
    run_window,
    screenshot,
    view_package,
)

__all__ = ["TECHNIQUES", "Technique", "Viewer", "create_gl_context", "get_technique",
           "has_display", "register_technique", "run_window", "screenshot", "view_package"]
