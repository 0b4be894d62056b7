"""The PyTorch forward model and rasterizer against Mitsuba 3 renders of the same scene.

1. ``render.image.render`` (supersample 2) vs ``render_frames`` of the procedural quad: PSNR.
2. uv / camera conventions: an asymmetric albedo pattern lands on the same pixels in both
   renderers and where the analytic projection puts it.
3. Geometry: Mitsuba's intersections at the pixel centres (rays from
   ``sensor.sample_ray``, ``scene.ray_intersect``) vs ``rasterize`` + ``interpolate`` on a
   quad, a UV sphere and a torus: coverage, triangle, uv, position, depth; and what the
   ``aov`` integrator's ``depth`` is (distance along the ray from Mitsuba's ray origin,
   which sits on the near plane — not the view-space ``z`` the rasterizer stores).

Measured figures are printed (``-s``) and recorded as junit properties.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_dilation, binary_erosion, maximum_filter, minimum_filter

from invrender.data.mitsuba_scene import (
    RenderJob,
    mitsuba_mesh,
    render_aovs,
    render_frames,
    scene_points,
    sensor_dict,
)
from invrender.data.procedural import procedural_maps
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import texel_metric
from invrender.ops.raster import interpolate, rasterize
from invrender.render.image import render as render_image
from invrender.scene import Camera, MaterialMaps, Mesh, PointLight, look_at, make_quad
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings
from tests import mitsuba_utils

pytestmark = pytest.mark.mitsuba

K_S = 0.2
MATERIAL = Material.of(DEFAULT_MODEL, k_s=K_S)


def render(mesh, maps, cam, lights, material, supersample: int = 2) -> torch.Tensor:
    settings = RenderSettings(supersample=supersample)
    return render_image(mesh, cam, lights, material, maps.as_dict(), settings)[..., :3]


def quad_maps(mesh, res: int, height_scale: float, seed: int):
    metric = texel_metric(mesh, (res, res))
    return procedural_maps(res, lambda h: normal_from_height(h, height_scale, metric), seed=seed)


@pytest.fixture(scope="module")
def mi():
    return mitsuba_utils.require_mitsuba()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))
    return 10.0 * math.log10(1.0 / max(mse, 1e-30))


# --------------------------------------------------------------------------- images


def mirrored_quad() -> Mesh:
    """The quad with its uv mirrored in u (u along -x): tangent handedness w = -1."""
    q = make_quad()
    uv = q.uvs.clone()
    uv[:, 0] = 1.0 - uv[:, 0]
    return Mesh.from_arrays(q.positions.numpy(), q.faces.numpy(), uv.numpy(),
                            q.normals.numpy())


@pytest.mark.parametrize("layout", ["plain", "mirrored"])
def test_torch_render_matches_mitsuba_psnr(mi, record_property, layout):
    """Also on a mirrored uv layout (w = -1): Mitsuba's normalmap frame ignores the
    handedness, so the dataset writer hands it the map with Y flipped there."""
    torch.manual_seed(0)
    mesh = make_quad() if layout == "plain" else mirrored_quad()
    assert bool((mesh.tangents[:, 3] == (1.0 if layout == "plain" else -1.0)).all())
    maps = quad_maps(mesh, 64, 0.02, seed=3)
    cam = Camera.from_fov(look_at([0.6, 2.2, 2.0]), 128, 128, 45.0)
    light = PointLight([1.0, 1.8, 0.8], [6.0, 6.0, 6.0])
    ours = render(mesh, maps, cam, [light], MATERIAL, supersample=2).numpy()
    theirs = render_frames(mesh, maps, MATERIAL, [cam], [RenderJob(0, [light])], spp=256,
                           seed=1)[0]
    assert ours.shape == theirs.shape == (128, 128, 3)
    covered = (ours.sum(-1) > 0) | (theirs.sum(-1) > 0)
    assert covered.mean() > 0.3  # the quad fills a good part of the frame
    interior = binary_erosion(covered, iterations=2)
    # Not vacuous: the image has texture detail and a specular highlight.
    assert np.std(np.clip(theirs[covered], 0, 1)) > 0.05
    assert (theirs[covered] > (1.0 if layout == "plain" else 0.25)).any()

    value = psnr(ours[covered], theirs[covered])
    inner = psnr(ours[interior], theirs[interior])
    print(f"\nPSNR torch (supersample 2) vs Mitsuba (256 spp): {value:.2f} dB on covered "
          f"pixels, {inner:.2f} dB on interior pixels")
    record_property("psnr_covered_db", round(value, 3))
    record_property("psnr_interior_db", round(inner, 3))
    assert value >= 40.0
    # Away from the silhouette (where 4 samples estimate partial coverage) the two
    # models agree far more closely: a model difference would show here first.
    assert inner >= 50.0


def block_maps(res: int = 64) -> tuple[MaterialMaps, dict[str, tuple[int, int, int, int]]]:
    """Grey albedo with a red block in the top-left quadrant and a blue one in the
    bottom-right, all with channel sum 0.9 (so ``(R − G)/(R + G + B)`` measures the red
    block's coverage independently of the illumination). Blocks as texel ranges
    ``(row0, row1, col0, col1)``, deliberately not square."""
    blocks = {"red": (6, 22, 10, 26), "blue": (40, 58, 44, 56)}
    albedo = torch.full((res, res, 3), 0.3)
    r0, r1, c0, c1 = blocks["red"]
    albedo[r0:r1, c0:c1] = torch.tensor([0.7, 0.1, 0.1])
    r0, r1, c0, c1 = blocks["blue"]
    albedo[r0:r1, c0:c1] = torch.tensor([0.1, 0.1, 0.7])
    flat = torch.zeros(res, res, 3)
    flat[..., 2] = 1.0
    return MaterialMaps(albedo=albedo, roughness=torch.full((res, res, 1), 0.5),
                        height=torch.zeros(res, res, 1), normal=flat), blocks


def block_coverage(img: np.ndarray, colour: str) -> np.ndarray:
    s = img.sum(-1)
    other = img[..., 0] if colour == "red" else img[..., 2]
    c = np.where(s > 1e-6, 1.5 * (other - img[..., 1]) / np.maximum(s, 1e-12), 0.0)
    return np.clip(c, 0.0, 1.0)


def centroid(weight: np.ndarray) -> np.ndarray:
    """``(x, y)`` in pixel units (pixel centres at half-integers)."""
    rows, cols = np.indices(weight.shape)
    w = weight.sum()
    return np.array([((cols + 0.5) * weight).sum() / w, ((rows + 0.5) * weight).sum() / w])


def project(cam: Camera, points: np.ndarray) -> np.ndarray:
    """World points ``[N, 3]`` → pixel ``(x, y)`` through ``world_to_clip``."""
    ph = np.concatenate([points, np.ones((len(points), 1))], 1)
    clip = ph @ cam.world_to_clip().T
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) * 0.5 * cam.width, (1 - ndc[:, 1]) * 0.5 * cam.height], 1)


def polygon_centroid(p: np.ndarray) -> np.ndarray:
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * a)


def test_uv_and_camera_conventions_agree(mi, record_property):
    mesh = make_quad()
    maps, blocks = block_maps(64)
    cam = Camera.from_fov(look_at([1.4, 2.3, 2.2]), 128, 128, 45.0)
    light = PointLight([0.5, 3.0, 1.0], [12.0, 12.0, 12.0])
    material = Material.of(DEFAULT_MODEL, k_s=0.0)
    ours = render(mesh, maps, cam, [light], material, supersample=2).numpy()
    theirs = render_frames(mesh, maps, material, [cam], [RenderJob(0, [light])], spp=64,
                           seed=2)[0]
    res = 64
    for colour, (r0, r1, c0, c1) in blocks.items():
        cov_t, cov_m = block_coverage(ours, colour), block_coverage(theirs, colour)
        mask_t, mask_m = cov_t > 0.5, cov_m > 0.5
        assert mask_m.sum() > 50, colour  # the block is visible and reasonably large
        iou = (mask_t & mask_m).sum() / (mask_t | mask_m).sum()
        # Analytic: the block's corners (texel edges in uv, v down) on the quad
        # (x = 2u − 1, z = 2v − 1), projected.
        u0, u1, v0, v1 = c0 / res, c1 / res, r0 / res, r1 / res
        corners = np.array([[2 * u - 1, 0.0, 2 * v - 1] for u, v in
                            [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]])
        poly = polygon_centroid(project(cam, corners))  # exact area centroid
        centre = project(cam, np.array([[u0 + u1 - 1, 0.0, v0 + v1 - 1]]))[0]
        c_t, c_m = centroid(cov_t), centroid(cov_m)
        b_t, b_m = centroid(mask_t.astype(float)), centroid(mask_m.astype(float))
        d_tm = float(np.linalg.norm(c_t - c_m))
        d_poly = max(float(np.linalg.norm(c_t - poly)), float(np.linalg.norm(c_m - poly)))
        print(f"\n[{colour}] IoU={iou:.4f} centroid torch-Mitsuba={d_tm:.4f} px, "
              f"mask centroids {np.linalg.norm(b_t - b_m):.4f} px, vs projected polygon "
              f"{d_poly:.4f} px (projected centre {np.linalg.norm(c_m - centre):.3f} px "
              f"off the area centroid: perspective)")
        record_property(f"{colour}_iou", round(float(iou), 5))
        record_property(f"{colour}_centroid_px", round(d_tm, 5))
        assert iou >= 0.95, colour
        assert d_tm <= 0.5 and np.linalg.norm(b_t - b_m) <= 0.5, colour
        assert d_poly <= 0.1, colour
        # The block centre (projected) lies well inside the block in both renders: the
        # area centroid of a projected square is not the image of its centre, so the
        # test above uses the projected corners.
        col, row = int(centre[0]), int(centre[1])
        assert cov_t[row, col] > 0.95 and cov_m[row, col] > 0.95, colour
    # The two blocks are where the conventions say: red (u, v < ½: far-left from this
    # camera, which sits on the +x, +z side) above and left of blue in the image.
    red, blue = centroid(block_coverage(theirs, "red")), centroid(block_coverage(theirs, "blue"))
    assert red[1] < blue[1]


# --------------------------------------------------------------------------- geometry


def uv_sphere(n_lat: int = 24, n_lon: int = 48, radius: float = 1.0) -> Mesh:
    """Parametric UV sphere: ``u = φ/2π`` around ``+y``, ``v = θ/π`` from the north
    pole (``v = 0``, top of the texture) to the south pole; a duplicated seam column and
    one pole vertex per column, triangles counter-clockwise seen from outside."""
    th = np.linspace(0.0, math.pi, n_lat + 1)
    ph = np.linspace(0.0, 2 * math.pi, n_lon + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    pos = radius * np.stack([np.sin(T) * np.sin(P), np.cos(T), np.sin(T) * np.cos(P)], -1)
    uv = np.stack([P / (2 * math.pi), T / math.pi], -1)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            if i > 0:
                faces.append([a, b, d])
            if i < n_lat - 1:
                faces.append([b, c, d])
    pos = pos.reshape(-1, 3)
    return Mesh.from_arrays(pos, np.array(faces), uv.reshape(-1, 2), normals=pos / radius)


def torus(R: float = 1.0, r: float = 0.4, n_u: int = 48, n_v: int = 24) -> Mesh:
    """Parametric torus around ``+y``: ``u`` along the ring, ``v`` around the tube, both
    with duplicated seams."""
    a = np.linspace(0.0, 2 * math.pi, n_u + 1)
    b = np.linspace(0.0, 2 * math.pi, n_v + 1)
    B, A = np.meshgrid(b, a, indexing="ij")
    ring = np.stack([np.sin(A), np.zeros_like(A), np.cos(A)], -1)
    nrm = np.cos(B)[..., None] * ring + np.sin(B)[..., None] * np.array([0.0, 1.0, 0.0])
    pos = R * ring + r * nrm
    uv = np.stack([A / (2 * math.pi), B / (2 * math.pi)], -1)
    idx = np.arange((n_v + 1) * (n_u + 1)).reshape(n_v + 1, n_u + 1)
    faces = []
    for i in range(n_v):
        for j in range(n_u):
            p, q, s, t = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[p, t, s], [p, s, q]]
    return Mesh.from_arrays(pos.reshape(-1, 3), np.array(faces), uv.reshape(-1, 2),
                            normals=nrm.reshape(-1, 3))


def test_parametric_meshes_face_outward():
    for mesh in (uv_sphere(), torus()):
        p = mesh.positions.double()
        f = mesh.faces
        fn = torch.linalg.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
        vn = mesh.normals.double()[f].sum(1)
        assert (fn.norm(dim=-1) > 0).all()
        assert ((fn * vn).sum(-1) > 0).all()


GEOMETRY = {
    "quad": (make_quad, look_at([0.9, 1.6, 2.3], [0.1, 0.0, 0.05]), 50.0),
    "sphere": (uv_sphere, look_at([1.2, 1.4, 2.6]), 45.0),
    "torus": (torus, look_at([0.4, 1.3, 2.9]), 50.0),
}


def rasterized(mesh: Mesh, cam: Camera):
    clip_m = torch.as_tensor(cam.world_to_clip(), dtype=torch.float64)
    ph = torch.cat([mesh.positions.double(), torch.ones(len(mesh.positions), 1,
                                                        dtype=torch.float64)], 1)
    rast = rasterize((ph @ clip_m.T)[None], mesh.faces, (cam.height, cam.width))
    attrs = torch.cat([mesh.uvs.double(), mesh.positions.double()], 1)
    a = interpolate(attrs, rast, mesh.faces)[0].numpy()
    return (rast.tri_id[0].numpy(), a[..., :2], a[..., 2:5], rast.depth[0].numpy())


def pixel_centre_hits(mi, mesh: Mesh, cam: Camera):
    """Mitsuba's first hits along rays through the pixel centres: valid, prim_index, uv,
    t, hit point p = o + t·d (float64 from the float32 ray), ray origin and direction."""
    scene = mi.load_dict({"type": "scene", "shape": mitsuba_mesh(mi, mesh, {"type": "diffuse"})})
    sensor = mi.load_dict(sensor_dict(mi, cam, 1, points=scene_points(mesh)))
    H, W = cam.height, cam.width
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    fx, fy = (cols / W).ravel().astype(np.float32), (rows / H).ravel().astype(np.float32)
    if mitsuba_utils.is_scalar(mi):
        out = {k: [] for k in ("valid", "prim", "uv", "t", "o", "d")}
        for x, y in zip(fx, fy, strict=True):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float(x), float(y)),
                                       mi.Point2f(0.5, 0.5))
            si = scene.ray_intersect(ray)
            out["valid"].append(bool(si.is_valid()))
            out["prim"].append(int(si.prim_index))
            out["uv"].append(np.array(si.uv, dtype=np.float64))
            out["t"].append(float(si.t) if si.is_valid() else 0.0)
            out["o"].append(np.array(ray.o, dtype=np.float64))
            out["d"].append(np.array(ray.d, dtype=np.float64))
        vals = {k: np.array(v) for k, v in out.items()}
    else:
        n = H * W
        ray, _ = sensor.sample_ray(mi.Float(np.zeros(n, np.float32)),
                                   mi.Float(np.full(n, 0.5, np.float32)), mi.Point2f(fx, fy),
                                   mi.Point2f(np.full(n, 0.5, np.float32),
                                              np.full(n, 0.5, np.float32)))
        si = scene.ray_intersect(ray)
        tonp = mitsuba_utils.to_numpy
        vals = {"valid": np.asarray(si.is_valid()), "prim": np.asarray(si.prim_index),
                "uv": tonp(si.uv), "t": tonp(si.t), "o": tonp(ray.o), "d": tonp(ray.d)}
    valid = vals["valid"].reshape(H, W).astype(bool)
    t = np.where(valid, vals["t"].reshape(H, W), 0.0)
    o, d = vals["o"].reshape(H, W, 3), vals["d"].reshape(H, W, 3)
    return {"valid": valid, "prim": vals["prim"].reshape(H, W).astype(np.int64),
            "uv": vals["uv"].reshape(H, W, 2), "t": t, "o": o, "d": d,
            "p": o + t[..., None] * d}


def interior_and_edges(mask_a: np.ndarray, mask_b: np.ndarray):
    both = mask_a & mask_b
    interior = binary_erosion(both, np.ones((3, 3), bool), border_value=0)
    edge = binary_dilation(mask_a, np.ones((3, 3), bool)) & ~binary_erosion(
        mask_a, np.ones((3, 3), bool), border_value=0)
    return interior, edge


def away_from_seams(uv: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Pixels whose 3×3 neighbourhood shows no uv jump (a seam) in either coordinate."""
    ok = np.ones(covered.shape, bool)
    for c in range(2):
        x = np.where(covered, uv[..., c], np.nan)
        hi = maximum_filter(np.nan_to_num(x, nan=-1e9), size=3)
        lo = minimum_filter(np.nan_to_num(x, nan=1e9), size=3)
        ok &= (hi - lo) < 0.25
    return ok


@pytest.mark.parametrize("name", list(GEOMETRY))
def test_rasterizer_matches_mitsuba_intersections(mi, name, record_property):
    make, c2w, fov = GEOMETRY[name]
    mesh = make()
    cam = Camera.from_fov(c2w, 96, 80, fov)  # not square: rows and columns differ
    tri, uv_r, pos_r, w_r = rasterized(mesh, cam)
    hit = pixel_centre_hits(mi, mesh, cam)
    mask_r, mask_m = tri >= 0, hit["valid"]
    assert mask_r.mean() > 0.15

    interior, edge = interior_and_edges(mask_r, mask_m)
    differ = mask_r != mask_m
    frac = differ.sum() / max(mask_r.sum(), 1)
    assert not (differ & ~edge).any(), "coverage differs away from the silhouette"
    assert frac <= 0.005

    interior &= away_from_seams(uv_r, mask_r)
    assert interior.sum() > 0.5 * mask_r.sum()
    same_tri = (tri == hit["prim"])[interior].mean()
    uv_err = np.abs(uv_r - hit["uv"])[interior].max()
    pos_err = np.abs(pos_r - hit["p"])[interior].max()
    # Rasterizer depth is the clip w = view-space z along the camera's axis.
    fwd = -cam.camera_to_world[:3, 2]
    z_m = (hit["p"] - cam.position) @ fwd
    depth_rel = (np.abs(w_r - z_m) / z_m)[interior].max()
    print(f"\n[{name}] coverage disagreement {differ.sum()} px = {100 * frac:.3f}% of "
          f"{mask_r.sum()} covered; same triangle on {100 * same_tri:.2f}% of interior; "
          f"uv max err {uv_err:.2e}; position max err {pos_err:.2e}; depth max rel err "
          f"{depth_rel:.2e}")
    record_property(f"{name}_coverage_disagreement", float(frac))
    record_property(f"{name}_uv_max_err", float(uv_err))
    record_property(f"{name}_depth_max_rel_err", float(depth_rel))
    assert same_tri >= 0.99
    assert uv_err <= 1e-3
    assert pos_err <= 1e-4
    assert depth_rel <= 1e-4


def half_pixel_bound(x: np.ndarray) -> np.ndarray:
    """Bound of a value's change within ±½ px in x and y: ½ max|∂x| + ½ max|∂y|, the
    derivatives from central differences and maximised over the 3×3 neighbourhood (for
    interior pixels)."""
    gx, gy = np.zeros_like(x), np.zeros_like(x)
    gx[:, 1:-1] = 0.5 * np.abs(x[:, 2:] - x[:, :-2])
    gy[1:-1] = 0.5 * np.abs(x[2:] - x[:-2])
    return 0.5 * (maximum_filter(gx, size=3) + maximum_filter(gy, size=3))


@pytest.mark.parametrize("name", ["quad", "sphere"])
def test_aov_integrator_uv_and_depth(mi, name, record_property):
    """``render_aovs`` (the ``aov`` integrator) at 1 spp jitters its one sample inside
    the pixel, so it is held to the pixel-centre values within the first-order change
    over half a pixel. Its ``depth`` is the ray distance ``t`` from Mitsuba's ray origin
    (on the near plane, ``near_clip / cos`` from the eye) — not view-space ``z``."""
    make, c2w, fov = GEOMETRY[name]
    mesh = make()
    cam = Camera.from_fov(c2w, 96, 80, fov)
    hit = pixel_centre_hits(mi, mesh, cam)
    tri, uv_r, _, w_r = rasterized(mesh, cam)
    aov = render_aovs(mesh, cam, "uv:uv,depth:depth", spp=1, seed=3)
    assert aov.shape == (cam.height, cam.width, 3)
    interior, _ = interior_and_edges(tri >= 0, hit["valid"])
    interior &= away_from_seams(uv_r, tri >= 0)
    interior[[0, -1]] = False
    interior[:, [0, -1]] = False

    slack = 1.1
    for c in range(2):
        bound = slack * half_pixel_bound(hit["uv"][..., c]) + 1e-5
        assert (np.abs(aov[..., c] - hit["uv"][..., c]) <= bound)[interior].all()
        assert (np.abs(aov[..., c] - uv_r[..., c]) <= bound)[interior].all()  # ours too
    t = hit["t"]
    bound_t = slack * half_pixel_bound(t) + 1e-5 * t
    err_t = np.abs(aov[..., 2] - t)
    assert (err_t <= bound_t)[interior].all()
    # The ray origin really is on the near plane: t = |p − eye| − near / cos.
    fwd = -cam.camera_to_world[:3, 2]
    near = sensor_dict(mi, cam, 1, points=scene_points(mesh))["near_clip"]  # render_aovs'
    dist = np.linalg.norm(hit["p"] - cam.position, axis=-1)
    cos = hit["d"] @ fwd
    assert (np.abs(t + near / np.where(cos > 0, cos, 1) - dist) <= 1e-5 * dist)[interior].all()
    # View-space z (what the rasterizer stores) is not what the AOV holds.
    z_wrong = np.abs(aov[..., 2] - w_r) > bound_t
    frac_z = z_wrong[interior].mean()
    ratio = (err_t[interior] / bound_t[interior] * slack).max()
    print(f"\n[{name}] aov depth vs ray t: max |err| / half-pixel change = {ratio:.3f}; "
          f"read as view z it is off on {100 * frac_z:.1f}% of interior pixels")
    record_property(f"{name}_aov_depth_err_over_bound", float(ratio))
    assert frac_z > 0.5
