"""Export recovered material maps: glTF 2.0 (.glb) + EXR/PNG maps + manifest.

- :mod:`invrender.export.package`: :class:`Package`, :func:`export_package` ``(out_dir,
  mesh, maps, material, height_scale, *, height_bias=0, alpha=None, options=None)``,
  :func:`load_package` ``(path, *, compressed=True)``;
- :mod:`invrender.export.manifest`: what ``manifest.json`` says, and
  :class:`ExportOptions` (BC1 / BC5 copies, the normal map's tangent frame);
- :mod:`invrender.export.dds`: the BC1 / BC5 DDS files of a package (:func:`read_dds`,
  :func:`write_dds`, :func:`compress_map`);
- :mod:`invrender.export.gltf`: :func:`glb_bytes`, the glb writer and its helpers.
"""

from invrender.export.gltf import glb_bytes, gltf_roughness
from invrender.export.package import (
    FILES,
    FORMAT_VERSION,
    ExportOptions,
    Package,
    expected_channels,
    export_package,
    load_package,
    map_file,
)

__all__ = ["FILES", "FORMAT_VERSION", "ExportOptions", "Package", "expected_channels",
           "export_package", "glb_bytes", "gltf_roughness", "load_package", "map_file"]
