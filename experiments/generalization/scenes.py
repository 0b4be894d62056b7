"""The scenes of the generalization suite: meshes, light rigs and cameras that the fit's
defaults were not tuned on (the defaults were tuned on the demo: a 2x2 quad, 8 + 2
orbit cameras at 30-85 degrees elevation, three fixed point lights, k_s = 0.2).

Each :class:`SceneSpec` is plain data plus a deterministic builder: the same name gives
the same mesh, true maps, cameras and lights on every machine. ``make_datasets.py``
renders them with Mitsuba 3. Every mesh here has tangent handedness ``+1`` on every
vertex (checked by :func:`check_handedness`): Mitsuba's ``normalmap`` builds its frame
as ``(s = dp/du, t = n x s)`` and ignores a per-vertex sign, so a mirrored uv layout
would render the normal map's ``Y`` flipped against invrender's convention.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from invrender.data.mitsuba_scene import RenderJob
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import DirectionalLight, Light, PointLight, RectangleLight
from invrender.scene.mesh import Mesh, load_mesh, make_quad, save_obj
from invrender.scene.pixel_filter import BOX, PixelFilter
from invrender.shading.models import DEFAULT_MODEL, Material

__all__ = ["SceneSpec", "SCENES", "CHECKS", "BuiltScene", "grid_mesh", "uv_sphere", "torus",
           "displaced_blob", "atlas_mesh", "uv_charts", "uv_signed_area", "check_handedness",
           "ring_cameras", "flash"]

Surface = Callable[[np.ndarray, np.ndarray], np.ndarray]


# -- meshes -------------------------------------------------------------------------------
def grid_mesh(point: Surface, nu: int, nv: int) -> Mesh:
    """A ``nu x nv``-quad grid mesh over ``(u, v) in [0, 1]^2`` with ``point(u, v) ->
    [..., 3]`` (seam vertices duplicated), normals from the faces.

    Every face is wound so that its normal is ``dp/dv x dp/du``: then ``N x T`` is along
    ``-dp/dv`` (toward decreasing ``v``) and the tangent handedness is ``+1``. The
    parameterisation must make ``dp/dv x dp/du`` the outward normal.
    """
    u = np.linspace(0.0, 1.0, nu + 1)
    v = np.linspace(0.0, 1.0, nv + 1)
    uu, vv = np.meshgrid(u, v, indexing="xy")  # [nv+1, nu+1]
    pos = point(uu, vv).reshape(-1, 3)
    faces = []
    for i in range(nv):
        for j in range(nu):
            a, b = i * (nu + 1) + j, i * (nu + 1) + j + 1
            c, d = (i + 1) * (nu + 1) + j + 1, (i + 1) * (nu + 1) + j
            # (c - a) x (b - a) = dv du (dp/dv x dp/du).
            faces += [[a, c, b], [a, d, c]]
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    return Mesh.from_arrays(pos, np.array(faces), uv)


def _sphere_dir(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit directions: ``u`` the longitude (``2 pi u``, from ``+x`` toward ``-z``), ``v``
    the colatitude (``pi v`` from ``+y``): ``dp/dv x dp/du`` points outward, so the
    handedness is ``+1`` everywhere."""
    phi, theta = 2 * math.pi * u, math.pi * v
    return np.stack([np.sin(theta) * np.cos(phi), np.cos(theta),
                     -np.sin(theta) * np.sin(phi)], -1)


def uv_sphere(radius: float = 1.0, nu: int = 96, nv: int = 48) -> Mesh:
    """A UV sphere: ``u`` = longitude, ``v`` = colatitude (``v = 0`` the north pole),
    seam vertices duplicated; the pole rows are fans of degenerate-width quads."""
    return grid_mesh(lambda u, v: radius * _sphere_dir(u, v), nu, nv)


def torus(major: float = 0.75, minor: float = 0.32, nu: int = 96, nv: int = 48) -> Mesh:
    """A torus around the ``y`` axis: ``u`` around the ring (``2 pi u``, from ``+x`` toward
    ``-z``), ``v`` around the tube (``v = 0`` the outer equator, then down under the
    bottom, through the hole and back over the top, so ``dp/dv x dp/du`` points
    outward). It shadows itself."""

    def point(u, v):
        phi, psi = 2 * math.pi * u, 2 * math.pi * v
        ring = major + minor * np.cos(psi)
        return np.stack([ring * np.cos(phi), -minor * np.sin(psi), -ring * np.sin(phi)], -1)

    return grid_mesh(point, nu, nv)


def displaced_blob(nu: int = 128, nv: int = 64) -> Mesh:
    """A sphere with large low-frequency radial bumps (radius 0.62-1.25): five lobes
    around the equator and a dimpled top, so valleys between the lobes are concave and
    shadow each other. uv as :func:`uv_sphere`."""

    def point(u, v):
        phi, theta = 2 * math.pi * u, math.pi * v
        s = np.sin(theta)
        r = (1.0 + 0.28 * np.cos(5 * phi) * s ** 2
             + 0.12 * np.cos(2 * phi + 1.0) * np.sin(2 * theta)
             - 0.18 * np.exp(-((theta / 0.55) ** 2)))
        return 0.85 * r[..., None] * _sphere_dir(u, v)

    return grid_mesh(point, nu, nv)


def vase(nu: int = 96, nv: int = 64) -> Mesh:
    """A closed surface of revolution around ``y`` with a waist (radius
    ``sin θ · (0.75 + 0.22 cos 3θ)`` at height ``1.1 cos θ``, ``θ = π v``): the waist is
    concave and the flanks above and below it shadow it. uv as :func:`uv_sphere`."""

    def point(u, v):
        theta, phi = math.pi * v, 2 * math.pi * u
        r = np.sin(theta) * (0.75 + 0.22 * np.cos(3 * theta))
        return np.stack([r * np.cos(phi), 1.1 * np.cos(theta), -r * np.sin(phi)], -1)

    return grid_mesh(point, nu, nv)


def rounded_cube_mesh(subdivisions: int = 4, power: float = 4.0, size: float = 0.8):
    """``(positions [V, 3], faces [F, 3], normals [V, 3])`` of a rounded cube (the
    superellipsoid ``|x|^p + |y|^p + |z|^p = size^p``) from an icosphere, with a
    bump pressed into one side so the atlas has charts of varied shape."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    d = np.asarray(ico.vertices, dtype=np.float64)
    norm = (np.abs(d) ** power).sum(-1) ** (1.0 / power)
    p = size * d / norm[:, None]
    dent = np.exp(-((d - np.array([0.0, 0.3, 0.95])) ** 2).sum(-1) / 0.12)
    p = p * (1.0 - 0.18 * dent)[:, None]
    mesh = trimesh.Trimesh(p, np.asarray(ico.faces), process=False)
    return p, np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)


def uv_charts(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """``[F]`` chart id of every face: faces connected through shared vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces)
    rows = np.repeat(np.arange(len(f)), 3)
    adj = coo_matrix((np.ones(rows.size), (rows, f.reshape(-1))),
                     shape=(len(f), num_vertices)).tocsr()
    _, labels = connected_components(adj @ adj.T, directed=False)
    return labels


def uv_signed_area(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[F]`` signed uv area of each face (``v`` down): negative for a face whose
    tangent frame has handedness ``+1`` (faces counter-clockwise seen from the front)."""
    t0, t1, t2 = (uv[faces[:, k]] for k in range(3))
    d1, d2 = t1 - t0, t2 - t0
    return 0.5 * (d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1])


def atlas_mesh(path: Path, warp: float = 1.0, resolution: int = 128) -> Mesh:
    """A rounded cube unwrapped by xatlas into an atlas, written to ``path`` as OBJ and
    read back (the dataset's mesh is that file).

    The atlas is non-uniform twice over: xatlas packs it into a non-square rectangle that
    the square map stretches (texels are anisotropic), and ``u`` is then warped,
    ``u' = (u + warp u^2) / (1 + warp)``, so charts on the right get ``1 + 2 warp``
    times the texels per world unit of those on the left. Charts that xatlas mirrored are
    mirrored back in place (``u -> u_min + u_max - u`` within the chart's box), so every
    vertex has handedness ``+1``.

    Raises:
        RuntimeError: a chart folds over itself (faces of both orientations).
    """
    import xatlas

    pos, faces, normals = rounded_cube_mesh()
    atlas = xatlas.Atlas()
    atlas.add_mesh(pos.astype(np.float32), faces.astype(np.uint32),
                   normals.astype(np.float32))
    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = 2
    atlas.generate(pack_options=pack)
    vmap, new_faces, uvs = atlas[0]
    new_faces = np.asarray(new_faces, dtype=np.int64)
    uv = np.asarray(uvs, dtype=np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # xatlas's v is up (OpenGL); ours is down
    charts = uv_charts(new_faces, len(uv))
    area = uv_signed_area(uv, new_faces)
    for c in np.unique(charts):
        sel = charts == c
        if (area[sel] > 0).all():
            verts = np.unique(new_faces[sel])
            lo, hi = uv[verts, 0].min(), uv[verts, 0].max()
            uv[verts, 0] = lo + hi - uv[verts, 0]
        elif (area[sel] > 0).any():
            raise RuntimeError(f"xatlas chart {c} folds over itself")
    uv[:, 0] = (uv[:, 0] + warp * uv[:, 0] ** 2) / (1.0 + warp)
    mesh = Mesh.from_arrays(pos[vmap], new_faces, uv, normals[vmap])
    save_obj(mesh, path)
    return load_mesh(path)


def check_handedness(mesh: Mesh) -> bool:
    """True when every face with a non-degenerate uv triangle and world area has
    handedness ``+1`` (negative signed uv area, :func:`uv_signed_area`)."""
    p, f = mesh.positions.double().numpy(), mesh.faces.numpy()
    area = uv_signed_area(mesh.uvs.double().numpy(), f)
    world = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]),
                                 axis=-1)
    ok = (np.abs(area) > 1e-12) & (world > 1e-12)
    return bool((area[ok] < 0).all())


# -- cameras and lights -------------------------------------------------------------------
def ring_cameras(views: Sequence[tuple[float, float]], radius: float, size: int,
                 fov_deg: float, target=(0.0, 0.0, 0.0), height: int | None = None
                 ) -> list[Camera]:
    """Cameras at ``(azimuth_deg, elevation_deg)`` on a sphere of ``radius`` around
    ``target`` (``+y`` up, azimuth 0 on ``+z``), looking at it, ``size x size`` pixels
    (``size x height`` where given; ``fov_deg`` is horizontal)."""
    cams = []
    for az_deg, el_deg in views:
        az, el = math.radians(az_deg), math.radians(el_deg)
        eye = np.asarray(target, dtype=np.float64) + radius * np.array(
            [math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        cams.append(Camera.from_fov(look_at(eye, target), size, height or size, fov_deg))
    return cams


def flash(camera: Camera, offset: float, intensity: float) -> PointLight:
    """A point light at the camera's position moved ``offset`` units along its right
    axis (a flash beside the lens)."""
    c2w = camera.camera_to_world
    pos = c2w[:3, 3] + offset * c2w[:3, 0]
    return PointLight([float(x) for x in pos], [intensity] * 3)


def _golden_views(count: int, elevations: Sequence[float], offset: float = 10.0
                  ) -> list[tuple[float, float]]:
    """``count`` ``(azimuth, elevation)`` pairs: azimuths spread by the golden angle
    from ``offset``, elevations cycled (as ``orbit_cameras`` does)."""
    golden = 180.0 * (3.0 - math.sqrt(5.0))
    return [(offset + i * golden, elevations[i % len(elevations)]) for i in range(count)]


# -- scene specs --------------------------------------------------------------------------
@dataclass
class BuiltScene:
    """Everything the renderer needs: the mesh, cameras and frames (camera + lights)."""

    mesh: Mesh
    cameras: list[Camera]
    jobs: list[RenderJob]
    test_cameras: list[int]


@dataclass
class SceneSpec:
    """One dataset of the suite.

    Attributes:
        name: folder name under ``data/``.
        summary: one line for the README (mesh, lights, cameras).
        hard: what makes it hard for the fit.
        material: the model and its constants.
        map_resolution: ``R`` of the true maps (``R x R``).
        height_scale: world units of height 1.
        roughness_range: ``(lo, hi)`` of the true roughness.
        seed: seed of the procedural maps.
        spp: Mitsuba samples per pixel of the images (masks use the same).
        build: ``build(folder) -> BuiltScene`` (may write files such as an OBJ there).
        pixel_filter: the film's filter of the images (``transforms.json``
            ``"pixel_filter"`` where it is not the box).
    """

    name: str
    summary: str
    hard: str
    material: Material
    map_resolution: int
    height_scale: float
    roughness_range: tuple[float, float]
    seed: int
    spp: int
    build: Callable[[Path], BuiltScene] = field(repr=False)
    pixel_filter: PixelFilter = BOX


def _flash_rig(mesh: Mesh, cameras: list[Camera], fixed: PointLight, flash_intensity: float,
               test: int) -> BuiltScene:
    """Two frames per camera: its flash alone, then the ``fixed`` light alone; the last
    ``test`` cameras held out."""
    jobs = []
    for c, cam in enumerate(cameras):
        jobs.append(RenderJob(c, [flash(cam, 0.1, flash_intensity)]))
        jobs.append(RenderJob(c, [fixed]))
    return BuiltScene(mesh, cameras, jobs, list(range(len(cameras) - test, len(cameras))))


def _one_light_per_frame(mesh: Mesh, cameras: list[Camera], lights: Sequence[Light],
                         test: int) -> BuiltScene:
    """One frame per camera and light (that light alone); the last ``test`` cameras
    held out."""
    jobs = [RenderJob(c, [lt]) for c in range(len(cameras)) for lt in lights]
    return BuiltScene(mesh, cameras, jobs, list(range(len(cameras) - test, len(cameras))))


def _quad_flash(folder: Path) -> BuiltScene:
    """12 cameras at 12-80 deg, flash + fixed light."""
    views = _golden_views(12, [12.0, 35.0, 60.0, 80.0, 18.0, 48.0])
    cams = ring_cameras(views, 3.4, 256, 40.0)
    return _flash_rig(make_quad(2.0), cams, PointLight([1.2, 2.0, 0.8], [8.0] * 3), 10.0, 2)


def _sphere_flash(folder: Path) -> BuiltScene:
    """12 cameras mostly at low elevation, flash + fixed light."""
    # Mostly low elevations: the caps near the poles are seen only at grazing angles,
    # and their texels (short along u) are heavily minified.
    views = _golden_views(12, [-8.0, 10.0, 25.0, 2.0, 40.0, 15.0])
    cams = ring_cameras(views, 3.2, 256, 42.0)
    return _flash_rig(uv_sphere(1.0), cams, PointLight([1.8, 2.4, 1.2], [9.0] * 3), 10.0, 2)


def _torus_lights(folder: Path) -> BuiltScene:
    """10 cameras, 4 point lights one at a time."""
    views = _golden_views(10, [20.0, 45.0, 70.0, 30.0, 55.0], offset=25.0)
    cams = ring_cameras(views, 3.0, 256, 40.0)
    lights = [PointLight([1.8, 1.2, 1.0], [6.0] * 3), PointLight([-1.5, 2.0, 0.6], [6.0] * 3),
              PointLight([0.2, 0.9, -2.0], [6.0] * 3), PointLight([0.0, 2.6, 0.0], [6.0] * 3)]
    return _one_light_per_frame(torus(), cams, lights, 2)


def _blob_area(folder: Path) -> BuiltScene:
    """10 cameras; the area light alone, then area + low point light."""
    views = _golden_views(10, [10.0, 35.0, 60.0, 25.0, 50.0], offset=40.0)
    cams = ring_cameras(views, 3.6, 256, 42.0)
    area = RectangleLight([0.4, 2.6, 0.8], [0.6, 0.0, 0.0], [0.0, -0.25, 0.55],
                          [5.0, 5.0, 5.0])
    low = PointLight([-2.2, 0.6, 1.4], [6.0] * 3)
    jobs = []
    for c in range(len(cams)):
        jobs.append(RenderJob(c, [area]))
        jobs.append(RenderJob(c, [area, low]))
    return BuiltScene(displaced_blob(), cams, jobs, [len(cams) - 2, len(cams) - 1])


def _atlas_obj(folder: Path) -> BuiltScene:
    """The xatlas OBJ (written into ``folder``), 12 cameras, 3 lights."""
    folder.mkdir(parents=True, exist_ok=True)
    mesh = atlas_mesh(folder / "atlas_source.obj")
    views = _golden_views(12, [15.0, 40.0, 65.0, -10.0, 30.0, 55.0], offset=5.0)
    cams = ring_cameras(views, 3.0, 256, 40.0)
    lights = [PointLight([1.6, 1.8, 1.4], [6.0] * 3), PointLight([-1.8, 0.8, -1.2], [6.0] * 3),
              PointLight([0.8, -0.9, 2.0], [5.0] * 3)]
    return _one_light_per_frame(mesh, cams, lights, 2)


def _quad_minified(folder: Path) -> BuiltScene:
    """10 cameras of 96x96 at 8-40 deg, 3 point lights."""
    views = _golden_views(10, [8.0, 15.0, 25.0, 40.0, 12.0], offset=15.0)
    cams = ring_cameras(views, 3.4, 96, 40.0)
    lights = [PointLight([1.7, 1.6, 1.1], [7.0] * 3), PointLight([-1.5, 1.0, 0.6], [7.0] * 3),
              PointLight([0.3, 1.2, -1.8], [7.0] * 3)]
    return _one_light_per_frame(make_quad(2.0), cams, lights, 2)


def _quad_sun_cm(folder: Path) -> BuiltScene:
    """A 200-unit quad, 10 portrait cameras, a directional light and two point lights."""
    views = _golden_views(10, [22.0, 45.0, 65.0, 32.0, 55.0], offset=70.0)
    cams = ring_cameras(views, 340.0, 192, 36.0, height=288)
    lights = [DirectionalLight([0.3, -1.0, -0.4], [2.0] * 3),
              PointLight([-120.0, 150.0, 60.0], [60000.0] * 3),
              PointLight([100.0, 120.0, -90.0], [50000.0] * 3)]
    return _one_light_per_frame(make_quad(200.0), cams, lights, 2)


def _vase_flash(folder: Path) -> BuiltScene:
    """The vase, 12 cameras of 320 x 240; a flash with a fixed light, then a low light."""
    views = _golden_views(12, [5.0, 30.0, 50.0, -15.0, 20.0, 40.0], offset=33.0)
    cams = ring_cameras(views, 3.3, 320, 45.0, height=240)
    fixed, low = PointLight([-1.4, 2.2, 1.5], [8.0] * 3), PointLight([1.9, 0.3, -0.8], [7.0] * 3)
    jobs = []
    for c, cam in enumerate(cams):
        jobs.append(RenderJob(c, [flash(cam, 0.15, 9.0), fixed]))
        jobs.append(RenderJob(c, [low]))
    return BuiltScene(vase(), cams, jobs, [len(cams) - 2, len(cams) - 1])


def _lambert_ggx(k_s: float) -> Material:
    """The default model with specular weight ``k_s``."""
    return Material.of(DEFAULT_MODEL, k_s=k_s)


SCENES: dict[str, SceneSpec] = {s.name: s for s in [
    SceneSpec("quad_flash", "2x2 quad; 12 cameras 256x256 at 12-80 deg elevation; per camera "
              "a flash 0.1 beside the lens and one fixed point light",
              "flash frames put the highlight at the mirror direction of each view, so "
              "every texel's lobe is seen near retro-reflection only; 12 and 18 deg views are "
              "grazing; low roughness (0.05-0.4) makes narrow, aliased highlights",
              _lambert_ggx(0.3), 128, 0.02, (0.05, 0.4), 11, 64, _quad_flash),
    SceneSpec("sphere_flash", "UV sphere r=1 (96x48 grid, seam duplicated); 12 cameras "
              "256x256 at -8-40 deg elevation; flash + one fixed point light",
              "the caps above 50 deg latitude are seen only at grazing angles and their "
              "texels are short along u (heavily minified near the poles, where the true "
              "normals tilt steeply: the height map's slopes scale with 1/sin(colatitude)); "
              "the back of the sphere is lit by the flash only",
              _lambert_ggx(0.15), 128, 0.03, (0.3, 0.9), 12, 64, _sphere_flash),
    SceneSpec("torus_lights", "torus R=0.75 r=0.32 (96x48 grid); 10 cameras 256x256 at "
              "20-70 deg; 4 point lights, one per frame",
              "it shadows itself (the hole and the inner ring are in shadow under most "
              "lights); uv is stretched 2.3x along u on the outer ring vs the inner",
              _lambert_ggx(0.4), 128, 0.015, (0.1, 0.6), 13, 64, _torus_lights),
    SceneSpec("blob_area", "sphere with large radial bumps (five lobes, dimpled top; "
              "128x64 grid); 10 cameras 256x256 at 10-60 deg; a 1.2x1.2 rectangle area light "
              "alone, then with a low point light (two lights in one frame)",
              "non-convex: valleys between the lobes shadow each other; the soft area light "
              "makes broad highlights that say little about roughness; frames sum two "
              "lights", _lambert_ggx(0.1), 128, 0.02, (0.3, 0.9), 14, 64, _blob_area),
    SceneSpec("atlas_obj", "rounded cube with a dent, unwrapped by xatlas into an atlas of "
              "charts whose texel density varies 3x across the map, read from OBJ; 12 cameras "
              "256x256 at -10-65 deg; 3 point lights (one from below), one per frame",
              "charts and seams everywhere (finite differences must stop at chart borders; "
              "unused atlas space is never observed); the density warp makes the per-texel "
              "metric vary; glossy (k_s 0.5, roughness 0.05-0.4)",
              _lambert_ggx(0.5), 128, 0.01, (0.05, 0.4), 15, 64, _atlas_obj),
    SceneSpec("quad_minified", "2x2 quad with 512x512 true maps; 10 cameras 96x96 at 8-40 "
              "deg; 3 point lights, one per frame",
              "heavy minification: a pixel covers 10-50 texels (more at grazing views), so "
              "no texel is resolved and the maps are only constrained as averages",
              _lambert_ggx(0.25), 512, 0.005, (0.15, 0.8), 16, 256, _quad_minified),
]}

#: Datasets outside the suite's table, for checking a change on data it was not chosen
#: on (``make_datasets.py --scenes quad_sun_cm,vase_flash,quad_flash_gaussian``; README,
#: "The rate and the batches", "The pixel filter"): ``quad_sun_cm`` is where the batch
#: rate's problem was found, ``quad_flash_gaussian`` is ``quad_flash`` through Mitsuba's
#: default film filter.
CHECKS: dict[str, SceneSpec] = {s.name: s for s in [
    SceneSpec("quad_sun_cm", "200-unit quad (centimetres) with 256x256 true maps; 10 "
              "cameras 192x288 at 22-65 deg; a directional light and two point lights, one "
              "per frame", "texels about the size of a pixel (2.6 pixels each over all "
              "frames), so a pixel batch shows each texel in under a pixel",
              _lambert_ggx(0.2), 256, 1.5, (0.2, 0.7), 32, 64, _quad_sun_cm),
    SceneSpec("vase_flash", "vase (surface of revolution with a waist); 12 cameras 320x240 "
              "at -15-50 deg; a flash beside the lens with a fixed light in one frame, then "
              "a low light", "the waist is concave and shadowed; the caps are seen only at "
              "grazing angles; two lights in one frame", _lambert_ggx(0.35), 128, 0.025,
              (0.08, 0.5), 31, 64, _vase_flash),
    SceneSpec("quad_flash_gaussian", "quad_flash's quad, maps, cameras and lights, rendered "
              "through Mitsuba's default film filter (gaussian, stddev 0.5 pixel)",
              "each pixel weighs the image plane over a radius of 2 pixels (the box: half a "
              "pixel), so the flash's narrow highlights spread over several pixels",
              _lambert_ggx(0.3), 128, 0.02, (0.05, 0.4), 11, 64, _quad_flash,
              PixelFilter("gaussian")),
]}
