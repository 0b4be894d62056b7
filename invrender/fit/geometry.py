"""Geometry and camera refinement: the fit's re-rasterizing path.

When no geometry or camera parameter requires a gradient the fit rasterizes each
camera once (:mod:`invrender.fit.forward`'s fixed path). When the user refines vertex
positions (``fit.refine_vertices``) or camera poses (``fit.refine_cameras``), every
step rasterizes the train cameras again with the current parameters and shades the
samples with the differentiable sampler (:func:`invrender.ops.texture.sample`), so
that gradients reach the vertices and poses through the barycentrics (the positions,
uv, normals and view directions they interpolate) as in nvdiffrast's ``rasterize``.
Coverage itself is not differentiated: silhouette pixels are left out of the loss
(the soft rasterizer, :mod:`invrender.ops.soft_raster`, is the tool for silhouettes).

Pose parameterisation: ``world_to_camera = [exp(ω^) | t] · world_to_camera_0``
(rotation ``ω`` as an axis-angle vector in radians, translation ``t`` in scene units,
both zero at the start), applied on the camera side so that ``ω`` rotates about the
camera's own centre. The first train camera is the reference and stays fixed: the
maps are free too, so moving all cameras together (with the texture sliding along the
surface) would otherwise be a direction no image constrains — as in bundle
adjustment. Vertex offsets are regularised by the squared uniform Laplacian (so the
surface moves smoothly, Sorkine 2005) times ``vertex_smoothness``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from invrender.ops.texture import build_mips
from invrender.render.core import LightSamples, frame_incident, look_up, shade_texels
from invrender.render.gbuffer import build_gbuffer, fitted_world_to_clip, resolve
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.scene.mesh import Mesh, vertex_normals
from invrender.shading.lights import Occlusion
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings


def skew(w: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` cross-product matrix of ``w`` ``[..., 3]``."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack([torch.stack([z, -zz, y], -1), torch.stack([zz, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)


def pose_delta(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``[..., 4, 4]`` rigid transform ``[exp(ω^) | t]`` from ``ω`` and ``t`` ``[..., 3]``
    (``matrix_exp`` is smooth at ``ω = 0``, where Rodrigues' formula divides by |ω|)."""
    r = torch.linalg.matrix_exp(skew(rotation))
    top = torch.cat([r, translation[..., None]], -1)
    bottom = torch.zeros(*rotation.shape[:-1], 1, 4, dtype=r.dtype, device=r.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def perturb_camera_poses(transforms: str | Path, sigma: float, seed: int = 0
                         ) -> dict[str, np.ndarray]:
    """Move every camera of a dataset's ``transforms.json`` but the first by a random
    rigid motion (rotation and translation with standard deviation ``sigma`` radians /
    scene units per axis, applied on the camera side as the refinement's pose
    parameters), as a calibration error would; frames that share a camera move
    together. Rewrites the file; returns the true ``camera_to_world`` per
    ``file_path``."""
    path = Path(transforms)
    tj = json.loads(path.read_text())
    rng = np.random.default_rng(seed)
    moved: dict[str, np.ndarray] = {}
    true = {}
    for fr in tj["frames"]:
        key = json.dumps(fr["transform_matrix"])
        c2w = np.array(fr["transform_matrix"], dtype=np.float64)
        true[fr["file_path"]] = c2w
        if key not in moved:
            if not moved:
                moved[key] = c2w
            else:
                d = pose_delta(torch.tensor(rng.normal(0, sigma, 3), device="cpu"),
                               torch.tensor(rng.normal(0, sigma, 3), device="cpu")).numpy()
                moved[key] = np.linalg.inv(d @ np.linalg.inv(c2w))
        fr["transform_matrix"] = moved[key].tolist()
    path.write_text(json.dumps(tj, indent=1))
    return true


def reprojection_error_px(camera: Camera, camera_to_world: np.ndarray,
                          true_camera_to_world: np.ndarray, points: np.ndarray) -> float:
    """The largest image distance (pixels) between where ``camera``'s intrinsics with
    the pose ``camera_to_world`` and with ``true_camera_to_world`` see ``points``
    ``[N, 3]`` (world space)."""
    pts = np.concatenate([np.asarray(points, np.float64), np.ones((len(points), 1))], 1)

    def project(c2w: np.ndarray) -> np.ndarray:
        cam = dataclasses.replace(camera, camera_to_world=np.asarray(c2w, np.float64))
        q = (cam.world_to_clip() @ pts.T).T
        return q[:, :2] / q[:, 3:4] * np.array([camera.width / 2, camera.height / 2])

    return float(np.linalg.norm(project(camera_to_world) - project(true_camera_to_world),
                                axis=1).max())


def mesh_edges(faces: torch.Tensor) -> torch.Tensor:
    """``[E, 2]`` the undirected edges of a triangle mesh, each once (``i < j``)."""
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return torch.unique(torch.sort(e, dim=1).values, dim=0)


def uniform_laplacian(x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """``L·x = x − mean of the neighbours' x`` ``[V, C]`` over the edge graph ``[E, 2]``
    (a vertex without neighbours gets 0)."""
    i = torch.cat([edges[:, 0], edges[:, 1]])
    j = torch.cat([edges[:, 1], edges[:, 0]])
    deg = torch.zeros(len(x), dtype=x.dtype, device=x.device).index_add_(
        0, i, torch.ones(len(i), dtype=x.dtype, device=x.device))
    total = torch.zeros_like(x).index_add(0, i, x[j])
    return torch.where(deg[:, None] > 0, x - total / deg.clamp_min(1.0)[:, None],
                       torch.zeros_like(x))


class GeometryParams(torch.nn.Module):
    """The refinable geometry: per-vertex offsets and per-camera pose corrections.

    Args:
        mesh: the dataset's mesh (its positions are the starting point).
        cameras: the train cameras, in the order the fit groups them.
        vertices, poses: which of the two to refine.
    """

    def __init__(self, mesh: Mesh, cameras: Sequence[Camera], vertices: bool, poses: bool):
        super().__init__()
        self.mesh = mesh
        self.refine_vertices = vertices
        self.refine_poses = poses
        V, C = len(mesh.positions), len(cameras)
        dev = mesh.positions.device
        self.offset = torch.nn.Parameter(torch.zeros(V, 3, dtype=torch.float64, device=dev),
                                         requires_grad=vertices)
        self.rotation = torch.nn.Parameter(torch.zeros(C, 3, dtype=torch.float64, device=dev),
                                           requires_grad=poses)
        self.translation = torch.nn.Parameter(
            torch.zeros(C, 3, dtype=torch.float64, device=dev), requires_grad=poses)
        self.register_buffer("base_world_to_camera", torch.stack([
            torch.as_tensor(c.world_to_camera(), dtype=torch.float64, device=dev)
            for c in cameras]))
        # index -> (rotation, translation) used instead of the parameters (to optimise
        # some poses with everything else frozen)
        self.pose_override: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._edges = mesh_edges(mesh.faces) if vertices else None

    def positions(self) -> torch.Tensor:
        """``[V, 3]`` float64 current vertex positions."""
        return self.mesh.positions.double() + self.offset

    def normals(self, positions: torch.Tensor) -> torch.Tensor:
        """``[V, 3]`` vertex normals of the current geometry (the mesh's own when the
        vertices are not refined, so imported normals are kept)."""
        if not self.refine_vertices:
            return self.mesh.normals.double()
        return vertex_normals(positions, self.mesh.faces.long())

    def world_to_camera(self, index: int) -> torch.Tensor:
        """``[4, 4]`` float64 current pose of camera ``index`` (camera 0, the reference,
        keeps its pose)."""
        if index == 0:
            return self.base_world_to_camera[0]
        rot, trans = self.pose_override.get(index, (self.rotation[index],
                                                    self.translation[index]))
        return pose_delta(rot, trans) @ self.base_world_to_camera[index]

    def camera_to_world(self, index: int) -> torch.Tensor:
        return torch.linalg.inv(self.world_to_camera(index))

    def smoothness(self) -> torch.Tensor:
        """``Σ |L·offset|²`` over the vertices (0 when the vertices are fixed)."""
        if self._edges is None:
            return self.offset.new_zeros(())
        lo = uniform_laplacian(self.offset, self._edges)
        return (lo * lo).sum()

    def refined_mesh(self) -> Mesh:
        """The mesh with the current positions and normals (uvs and faces unchanged), on
        the CPU."""
        with torch.no_grad():
            p = self.positions()
            return Mesh.from_arrays(p.float().cpu(), self.mesh.faces.cpu(),
                                    self.mesh.uvs.cpu(), self.normals(p).float().cpu())

    def pose_change(self) -> dict[str, float]:
        """Largest rotation (degrees) and translation (scene units) applied so far."""
        with torch.no_grad():
            rot = float(self.rotation.norm(dim=-1).max()) if len(self.rotation) else 0.0
            tr = float(self.translation.norm(dim=-1).max()) if len(self.translation) else 0.0
            off = float(self.offset.norm(dim=-1).max()) if len(self.offset) else 0.0
        return {"max_rotation_deg": math.degrees(rot), "max_translation": tr,
                "max_vertex_offset": off}


@dataclass
class ViewTarget:
    """One train camera of the re-rasterizing path.

    Attributes:
        camera: intrinsics (and the starting pose); index: its row in
            :class:`GeometryParams`; lights: per frame, the lights that were on;
        targets: ``[F, H·W, 3]`` images; mask: ``[H·W]`` pixels the loss uses (fully
            covered at the start: interior pixels); silhouette: the object's coverage
            in the image, when the dataset has a mask for it.
    """

    camera: Camera
    index: int
    lights: list[list[Light]]
    targets: torch.Tensor
    mask: torch.Tensor
    silhouette: torch.Tensor | None = None  # ``[H, W]`` the dataset's coverage mask


def render_view(geometry: GeometryParams, view: ViewTarget, levels: list[torch.Tensor],
                material: Material, settings: RenderSettings,
                positions: torch.Tensor | None = None, normals: torch.Tensor | None = None,
                occlusion: Occlusion | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rasterize one camera with the current geometry and shade all its frames through
    the shared core.

    Args:
        levels: the texel table as an image ``[R, R, C + 3]``
            (:func:`~invrender.render.core.texel_table` reshaped) and, when mipmapping,
            its further pyramid levels.
        positions, normals: ``[V, 3]`` current geometry (computed when omitted).
        occlusion: shadow test (with refined vertices, of the starting mesh).
    Returns:
        ``(image [F, H·W, 3], coverage [H·W])``.
    """
    if positions is None:
        positions = geometry.positions()
    if normals is None:
        normals = geometry.normals(positions)
    cam = view.camera
    dtype = levels[0].dtype
    gb = build_gbuffer(geometry.mesh, cam, settings.supersample, positions=positions.to(dtype),
                       normals=normals.to(dtype),
                       world_to_camera=geometry.world_to_camera(view.index),
                       tangent_frame=settings.tangent_frame)
    F = len(view.lights)
    if gb.num_samples == 0:
        out = gb.uv.new_zeros(cam.height * cam.width, F * 3)
        return out.view(-1, F, 3).transpose(0, 1), gb.coverage
    texels = look_up(levels, gb.uv, gb.uv_grad, settings.texture)
    light_dir, light_scale = frame_incident(view.lights, gb.points, settings, occlusion)
    n = len(texels)
    light = LightSamples(light_dir.reshape(n, -1, 3), light_scale.reshape(n, -1, 3), F)
    rad = shade_texels(texels, gb.frame, gb.view_dir, light, material)
    out = resolve(rad, gb.pixel, gb.weight, cam.height * cam.width)
    return out.view(-1, F, 3).transpose(0, 1), gb.coverage


def soft_silhouette(geometry: GeometryParams, view: ViewTarget, sigma: float,
                    positions: torch.Tensor | None = None) -> torch.Tensor:
    """``[H, W]`` soft coverage (SoftRas ``A = 1 − Π(1 − D)``) of the current geometry in
    ``view``'s camera, differentiable with respect to the vertices and the pose."""
    from invrender.ops.soft_raster import soft_rasterize

    if positions is None:
        positions = geometry.positions()
    cam = view.camera
    dev = positions.device
    pos_h = torch.cat([positions.double(),
                       torch.ones(len(positions), 1, dtype=torch.float64, device=dev)], 1)
    clip_m, near, far = fitted_world_to_clip(cam, pos_h, geometry.world_to_camera(view.index))
    soft = soft_rasterize((pos_h @ clip_m.T)[None], geometry.mesh.faces,
                          (cam.height, cam.width), sigma=sigma, faces_per_pixel=4,
                          z_near=near, z_far=far)
    return soft.alpha[0]


def texel_levels(table: torch.Tensor, size: tuple[int, int], mip: str) -> list[torch.Tensor]:
    """The texel table ``[R·R, C]`` as an image and (unless ``mip == "none"``) its
    pyramid, differentiable back to the table."""
    img = table.reshape(size[0], size[1], -1)
    return [img] if mip == "none" else build_mips(img)
