"""The moderngl real-time viewer: offscreen (EGL) screenshots or a window.

- :mod:`invrender.viewer.glsl`: shader assembly and the GLSL generated from each
  model's ``ModelSpec`` (imports without moderngl): :func:`model_glsl`,
  :func:`assemble_shader`, :func:`viewer_models` / :data:`VIEWER_MODELS` (the models
  whose ``ModelSpec`` has a GLSL function), :func:`pack_lights`.
- :mod:`invrender.viewer.renderer`: :class:`Viewer` ``(package, width, height,
  settings=None, alpha=None, lightmap=None, *, ctx=None, max_lights=8,
  compressed_textures=True)`` with ``render(camera, lights, technique) -> [H, W, 3]``
  float32 linear radiance under any mix of the lights of :mod:`invrender.scene.lights`;
  :func:`create_gl_context`, :func:`fit_camera`.
- :mod:`invrender.viewer.displacement`: the vertex buffers and the ``displacement``
  technique's geometry (tessellation shaders, or the CPU subdivision under GL 3.3),
  :func:`has_relief` (where the height techniques are drawn as normal mapping).
- :mod:`invrender.viewer.shadows`: the shadow maps (``RenderSettings.shadows``: cube
  maps for point, area and volume lights, an orthographic map for directional ones).
- :mod:`invrender.viewer.textures`: the maps' upload (float, or the package's BC1 /
  BC5 mip chains) and GL sampler state.
- :mod:`invrender.viewer.app`: :func:`view_package` ``(package_dir, cameras, lights,
  out_dir, techniques, settings, alpha, *, timing_frames)`` (screenshots),
  :func:`run_window` (needs a display and ``glfw``), :func:`screenshot`,
  :func:`has_display`.

Settings are the PyTorch side's objects
(:class:`~invrender.shading.settings.RenderSettings`,
:class:`~invrender.shading.settings.AlphaSettings`) with its defaults; models come
from :data:`invrender.shading.models.MODELS`, techniques from
:data:`invrender.mapping.techniques.TECHNIQUES`.
"""

from typing import Any

from invrender.viewer.app import (
    DEFAULT_TECHNIQUES,
    has_display,
    has_relief,
    run_window,
    screenshot,
    view_package,
)
from invrender.viewer.glsl import (
    assemble_shader,
    model_glsl,
    pack_lights,
    viewer_models,
    viewer_spec,
)
from invrender.viewer.renderer import DEFAULT_MAX_LIGHTS, Viewer, create_gl_context, fit_camera

__all__ = ["DEFAULT_MAX_LIGHTS", "DEFAULT_TECHNIQUES", "VIEWER_MODELS", "Viewer",
           "assemble_shader", "create_gl_context", "fit_camera", "has_display", "has_relief",
           "model_glsl", "pack_lights", "run_window", "screenshot", "view_package",
           "viewer_models", "viewer_spec"]


def __getattr__(name: str) -> Any:
    # VIEWER_MODELS follows the model registry (computed on access)
    if name == "VIEWER_MODELS":
        return viewer_models()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
