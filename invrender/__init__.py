"""invrender: differentiable inverse rendering of material maps.

The public building blocks, functions first (see DESIGN.md for conventions):

- :mod:`invrender.ops` — ``rasterize``, ``interpolate``, ``sample`` (textures)
- :mod:`invrender.shading` — BRDF registry and ``shade``
- :mod:`invrender.scene` — Mesh, Camera, lights, MaterialMaps
- :mod:`invrender.fit` — the deferred fitting loop
"""

__version__ = "0.1.0"
