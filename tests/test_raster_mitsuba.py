"""The rasterizer against Mitsuba 3's ``aov`` integrator: uv, depth, geometric normal,
shape index and primitive index, for a quad, a UV sphere and a trimesh torus, each
with a second shape in the scene and seen from three cameras (one image not square).

The integrator runs with a stratified sampler without jitter, so its one sample per
pixel lies at the pixel centre, where the rasterizer samples. Its ``depth`` is the ray
distance from Mitsuba's ray origin, which sits on the near plane (``near / cos`` from
the eye), so the rasterizer's view depth ``w`` is compared as ``(w − near) / cos``.

Measured figures are printed (``-s``) and recorded as junit properties.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import binary_dilation, binary_erosion, maximum_filter, minimum_filter

from invrender.data.mitsuba_scene import mitsuba_mesh, scene_points, sensor_dict
from invrender.ops.raster import interpolate, rasterize
from invrender.scene import Camera, Mesh, look_at, make_quad
from invrender.scene.camera import pixel_rays
from tests import mitsuba_utils
from tests.test_render_mitsuba import uv_sphere

pytestmark = pytest.mark.mitsuba


@pytest.fixture(scope="module")
def mi():
    return mitsuba_utils.require_mitsuba()


def trimesh_torus() -> Mesh:
    """``trimesh.creation.torus`` (no seam vertices) with uv from the two angles: the
    seam triangles interpolate across the wrap, in both renderers alike."""
    tm = trimesh.creation.torus(major_radius=0.9, minor_radius=0.35, major_sections=40,
                                minor_sections=20)
    p = np.asarray(tm.vertices)
    u = (np.arctan2(p[:, 0], p[:, 2]) / (2 * math.pi)) % 1.0
    rho = np.hypot(p[:, 0], p[:, 2])
    v = (np.arctan2(p[:, 1], rho - 0.9) / (2 * math.pi)) % 1.0
    return Mesh.from_arrays(p, np.asarray(tm.faces), np.stack([u, v], 1),
                            normals=np.array(tm.vertex_normals))


def panel() -> Mesh:
    """A small tilted quad, the second shape of every scene (partly in front)."""
    q = make_quad()
    p = q.positions.double().numpy() * 0.35
    c, s = math.cos(0.6), math.sin(0.6)
    p = p @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T + np.array([0.55, 0.75, 0.6])
    return Mesh.from_arrays(p, q.faces.numpy(), q.uvs.numpy(), normals=None)


SCENES = {
    "quad": (make_quad, [([0.9, 1.6, 2.3], [0.1, 0.0, 0.05], 96, 80, 50.0),
                         ([-1.8, 1.2, 1.0], [0.0, 0.0, 0.0], 64, 64, 55.0),
                         ([0.2, 2.8, 0.4], [0.0, 0.0, 0.0], 80, 56, 45.0)]),
    "sphere": (uv_sphere, [([1.2, 1.4, 2.6], [0.0, 0.0, 0.0], 96, 80, 45.0),
                           ([-2.2, -0.8, 1.6], [0.0, 0.0, 0.0], 64, 64, 50.0),
                           ([0.3, 3.0, 0.5], [0.0, 0.0, 0.0], 80, 56, 45.0)]),
    "torus": (trimesh_torus, [([0.4, 1.3, 2.9], [0.0, 0.0, 0.0], 96, 80, 50.0),
                              ([2.6, 0.5, -1.2], [0.0, 0.0, 0.0], 64, 64, 50.0),
                              ([0.0, 3.2, 0.3], [0.0, 0.0, 0.0], 80, 56, 55.0)]),
}


def face_normals(pos: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def mitsuba_aovs(mi, meshes: list[Mesh], cam: Camera) -> dict[str, np.ndarray]:
    sensor = sensor_dict(mi, cam, 1, points=np.concatenate([scene_points(m) for m in meshes]))
    sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    scene = {"type": "scene", "sensor": sensor,
             "integrator": {"type": "aov",
                            "aovs": "uv:uv,t:depth,ng:geo_normal,s:shape_index,p:prim_index"}}
    for i, m in enumerate(meshes):
        scene[f"shape{i}"] = mitsuba_mesh(mi, m, {"type": "diffuse"}, f"shape{i}")
    img = np.asarray(mi.render(mi.load_dict(scene), spp=1), dtype=np.float64)
    return {"uv": img[..., 0:2], "t": img[..., 2], "ng": img[..., 3:6],
            "shape": np.rint(img[..., 6]).astype(np.int64),
            "prim": np.rint(img[..., 7]).astype(np.int64), "near": sensor["near_clip"]}


def ours(meshes: list[Mesh], cam: Camera) -> dict[str, np.ndarray]:
    pos = np.concatenate([m.positions.double().numpy() for m in meshes])
    offs = np.cumsum([0] + [len(m.positions) for m in meshes])[:-1]
    faces = np.concatenate([m.faces.numpy() + o for m, o in zip(meshes, offs, strict=True)])
    uvs = np.concatenate([m.uvs.double().numpy() for m in meshes])
    shape_of = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
    first = np.concatenate([[0], np.cumsum([len(m.faces) for m in meshes])[:-1]])
    clip = torch.tensor(np.concatenate([pos, np.ones((len(pos), 1))], 1) @ cam.world_to_clip().T)
    tris = torch.tensor(faces)
    rast = rasterize(clip[None], tris, (cam.height, cam.width))
    tid = rast.tri_id[0].numpy()
    cov = tid >= 0
    uv = interpolate(torch.tensor(uvs), rast, tris)[0].numpy()
    shape = np.where(cov, shape_of[np.maximum(tid, 0)], -1)
    prim = np.where(cov, tid - first[np.maximum(shape, 0)], -1)
    b = rast.bary[0].numpy()
    bmin = np.minimum(np.minimum(b[..., 0], b[..., 1]), 1 - b[..., 0] - b[..., 1])
    return {"covered": cov, "uv": uv, "w": rast.depth[0].numpy(), "shape": shape,
            "prim": prim, "ng": face_normals(pos, faces)[np.maximum(tid, 0)], "bmin": bmin}


@pytest.mark.parametrize("name", list(SCENES))
def test_rasterizer_matches_mitsuba_aovs(mi, name, record_property):
    make, views = SCENES[name]
    meshes = [make(), panel()]
    worst = {"coverage": 0.0, "uv": 0.0, "depth": 0.0, "normal": 0.0, "prim": 1.0}
    for ci, (eye, target, W, H, fov) in enumerate(views):
        cam = Camera.from_fov(look_at(eye, target), W, H, fov)
        m = mitsuba_aovs(mi, meshes, cam)
        r = ours(meshes, cam)
        cov_m = m["shape"] > 0
        cov_r = r["covered"]
        assert cov_r.mean() > 0.1, (name, ci)
        # Coverage: disagreement only next to the silhouette, ≤ 0.5 % of covered pixels.
        differ = cov_r != cov_m
        edge = binary_dilation(cov_r, np.ones((3, 3), bool)) & ~binary_erosion(
            cov_r, np.ones((3, 3), bool), border_value=0)
        assert not (differ & ~edge).any(), (name, ci, "coverage differs off the silhouette")
        frac = differ.sum() / cov_r.sum()
        assert frac <= 0.005, (name, ci, frac)
        # Shape index: one-to-one with ours on the pixels both cover.
        both = cov_r & cov_m
        pairs = {(int(a), int(b)) for a, b in zip(r["shape"][both], m["shape"][both],
                                                    strict=True)}
        mapping = {}
        for a, b in pairs:
            mapping.setdefault(a, []).append(b)
        # Interior: both cover the 3×3 neighbourhood, one shape of ours throughout it.
        s = np.where(cov_r, r["shape"], -1).astype(float)
        one_shape = (maximum_filter(s, 3) == minimum_filter(s, 3))
        interior = binary_erosion(both, np.ones((3, 3), bool), border_value=0) & one_shape
        assert interior.sum() > 0.5 * cov_r.sum(), (name, ci)
        ids_m = {a: max(set(v), key=v.count) for a, v in mapping.items()}
        assert len(set(ids_m.values())) == len(ids_m) == 2, (name, ci, mapping)
        lut = np.full(len(meshes) + 1, -9)
        for a, b in ids_m.items():
            lut[a] = b
        same_shape = lut[r["shape"]] == m["shape"]  # background (−1) maps to −9
        assert same_shape[interior].all(), (name, ci)
        # Primitive index: the same triangle but where the pixel centre lies within
        # float32 rounding of an edge between two (Mitsuba intersects in float32).
        same_prim = r["prim"] == m["prim"]
        off = interior & ~same_prim
        assert (r["bmin"][off] < 1e-4).all(), (name, ci, "a triangle differs off the edges")
        prim_frac = same_prim[interior].mean()
        # uv, depth, normal on interior pixels (on the same triangle for the normal).
        uv_err = np.abs(r["uv"] - m["uv"])[interior].max()
        _, d = pixel_rays(cam, torch.float64)
        cos = d.numpy() @ (-cam.camera_to_world[:3, 2])
        t_ours = (r["w"] - m["near"]) / cos
        depth_rel = (np.abs(t_ours - m["t"])[interior] / m["t"][interior]).max()
        ng_err = np.linalg.norm(r["ng"] - m["ng"], axis=-1)[interior & same_prim].max()
        print(f"\n[{name} cam{ci} {W}x{H}] coverage differs on {differ.sum()} px "
              f"({100 * frac:.3f} % of {cov_r.sum()}); same triangle on "
              f"{100 * prim_frac:.3f} % of {interior.sum()} interior px; uv max err "
              f"{uv_err:.2e}; depth max rel err {depth_rel:.2e}; normal max err {ng_err:.2e}")
        worst["coverage"] = max(worst["coverage"], float(frac))
        worst["uv"] = max(worst["uv"], float(uv_err))
        worst["depth"] = max(worst["depth"], float(depth_rel))
        worst["normal"] = max(worst["normal"], float(ng_err))
        worst["prim"] = min(worst["prim"], float(prim_frac))
        assert prim_frac >= 0.99, (name, ci)
        assert uv_err <= 1e-3, (name, ci)
        assert depth_rel <= 1e-4, (name, ci)
        assert ng_err <= 1e-5, (name, ci)
    for k, v in worst.items():
        record_property(f"{name}_{k}", v)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (5.0, -4.0), (-3.5, 6.0)])
def test_mitsuba_masks_are_the_rasterizers_coverage(mi, shift):
    """``render_masks`` (the dataset's silhouettes: the alpha of Mitsuba's RGBA film,
    box filter) equals the pixel coverage of the rasterizer at 8×8 samples per pixel
    up to the sample counts' quantisation (non-square image, off-centre view), with the
    principal point at the image's centre and moved by ``shift`` pixels (``cx``, ``cy``:
    Mitsuba's ``principal_point_offset`` has the opposite sign, which a dataset rendered
    with it would show as an image shifted twice over)."""
    from invrender.data.mitsuba_scene import render_masks
    from invrender.render.gbuffer import build_gbuffer

    mesh = uv_sphere()
    cam = Camera.from_fov(look_at([0.7, 1.1, 2.9], [0.2, 0.0, 0.0]), 40, 30, 45.0)
    cam = dataclasses.replace(cam, cx=cam.cx + shift[0], cy=cam.cy + shift[1])
    mask = render_masks(mesh, [cam], 256)[0]
    cov = build_gbuffer(mesh, cam, 8).coverage.view(cam.height, cam.width).numpy()
    edge = (cov > 0) & (cov < 1)
    print(f"\n[masks] max |mask - coverage| {np.abs(mask - cov).max():.4f}, mean on edge "
          f"pixels {np.abs(mask - cov)[edge].mean():.4f}")
    assert np.array_equal(mask[~edge] > 0.5, cov[~edge] > 0.5)
    assert np.abs(mask - cov).max() < 0.1
    assert np.abs(mask - cov)[edge].mean() < 0.03
