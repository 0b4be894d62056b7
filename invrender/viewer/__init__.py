"""The moderngl real-time runtime: offscreen (EGL) screenshots or a window.

Public API (see :mod:`invrender.viewer.runtime`):

- :class:`Viewer` ``(package, width, height, backend="egl", supersample=2, ...,
  alpha_mode=None, alpha_cutoff=None, lightmap=None, background=(0, 0, 0),
  ambient="environment", light_samples=64, ambient_samples=64)`` with
  ``render(camera, lights, technique) -> [H, W, 3]`` float32 linear radiance, under any
  mix of the lights of :mod:`invrender.scene.lights` (``shaders/lights.glsl``, the
  sample sets of :func:`invrender.shading.lights.incident`)
- :data:`AMBIENT_MODES`: ``"environment"`` (default; a uniform environment, as the
  datasets' renderer and the fit) or ``"classic"`` (``L_a · ρ_d``)
- :data:`TECHNIQUES` / :func:`register_technique`: ``"none"``, ``"normal"``, ``"parallax"``
- :data:`VIEWER_MODELS`: every registered shading model; :data:`SHADER_MODELS` /
  :func:`register_shader_model` hold their GLSL functions, :func:`model_glsl` the glue
  generated from each ``ModelSpec``
- :func:`view_package` ``(package_dir, cameras, lights, out_dir, ...)``: screenshots
- :func:`run_window`: interactive window (needs a display and ``glfw``)
- :func:`screenshot` ``(path, image)``: ``.png`` (sRGB) or ``.exr`` (linear)
"""

from invrender.viewer.runtime import (
    AMBIENT_MODES,
    SHADER_MODELS,
    TECHNIQUES,
    VIEWER_MODELS,
    ShaderModel,
    Technique,
    Viewer,
    create_gl_context,
    get_technique,
    has_display,
    model_glsl,
    register_shader_model,
    register_technique,
    run_window,
    screenshot,
    view_package,
)

__all__ = ["AMBIENT_MODES", "SHADER_MODELS", "TECHNIQUES", "VIEWER_MODELS", "ShaderModel",
           "Technique", "Viewer", "create_gl_context", "get_technique", "has_display",
           "model_glsl", "register_shader_model", "register_technique", "run_window",
           "screenshot", "view_package"]
