"""Export recovered material maps: glTF 2.0 (.glb) + EXR/PNG maps + manifest."""

from invrender.export.package import (
    FILES,
    FORMAT_VERSION,
    Package,
    export_package,
    glb_bytes,
    load_package,
)

__all__ = ["FILES", "FORMAT_VERSION", "Package", "export_package", "glb_bytes", "load_package"]
