"""Plain scene data: meshes, cameras, lights, material maps. No rendering here."""

from invrender.scene.camera import Camera, look_at, orbit_cameras
from invrender.scene.lights import PointLight
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import Mesh, load_mesh, make_quad

__all__ = [
    "Camera",
    "look_at",
    "orbit_cameras",
    "PointLight",
    "MaterialMaps",
    "Mesh",
    "load_mesh",
    "make_quad",
]
