"""Triangle meshes with UVs and per-vertex tangent frames.

Conventions (DESIGN.md): ``uv = (0, 0)`` is the top-left of the texture, ``v``
down. File formats that store ``v`` up (OBJ, and trimesh's in-memory uv for
every format it reads) are flipped once, here, on read and on write.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from invrender.errors import InvrenderError


@dataclass
class Mesh:
    """A triangle mesh with texture coordinates.

    Attributes:
        positions: ``[V, 3]`` float world positions.
        faces: ``[F, 3]`` int64 vertex indices, counter-clockwise seen from the front.
        uvs: ``[V, 2]`` float texture coordinates, ``v`` down (DESIGN.md).
        normals: ``[V, 3]`` unit vertex normals.
        tangents: ``[V, 4]`` unit ``∂p/∂u`` orthogonalised against the normal, with the
            handedness sign in ``w`` (glTF): bitangent ``= w · (N × T)`` points toward
            decreasing ``v`` (the normal map's ``+Y``).
    """

    positions: torch.Tensor
    faces: torch.Tensor
    uvs: torch.Tensor
    normals: torch.Tensor
    tangents: torch.Tensor

    @staticmethod
    def from_arrays(positions, faces, uvs, normals=None) -> Mesh:
        """Build a mesh, computing normals (angle-weighted, :func:`vertex_normals`) and tangents.

        Args:
            positions: ``[V, 3]``; faces: ``[F, 3]``; uvs: ``[V, 2]`` (v down);
            normals: optional ``[V, 3]``.
        """
        p = torch.as_tensor(np.asarray(positions), dtype=torch.float32)
        f = torch.as_tensor(np.asarray(faces), dtype=torch.int64)
        uv = torch.as_tensor(np.asarray(uvs), dtype=torch.float32)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"positions must be [V, 3], got {tuple(p.shape)}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be [F, 3], got {tuple(f.shape)}")
        if uv.shape != (p.shape[0], 2):
            raise ValueError(f"uvs must be [V, 2] = [{p.shape[0]}, 2], got {tuple(uv.shape)}")
        if f.numel() and (int(f.min()) < 0 or int(f.max()) >= p.shape[0]):
            raise ValueError(f"face indices must lie in [0, {p.shape[0]}), got "
                             f"[{int(f.min())}, {int(f.max())}]")
        if normals is None:
            n = vertex_normals(p, f)
        else:
            n = torch.nn.functional.normalize(
                torch.tensor(np.asarray(normals), dtype=torch.float32), dim=-1, eps=1e-12)
        t = vertex_tangents(p, f, uv, n)
        return Mesh(p, f, uv, n, t)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def uv_scale(self) -> tuple[float, float]:
        """World length of a unit step in ``u`` and in ``v``: area-weighted mean of
        ``|∂p/∂u|`` and ``|∂p/∂v|`` over the faces (exact for an affine uv layout)."""
        dpdu, dpdv, area = face_uv_derivatives(self.positions.double(), self.faces,
                                                self.uvs.double())
        w = area / area.sum().clamp_min(1e-30)
        return (float((dpdu.norm(dim=-1) * w).sum()), float((dpdv.norm(dim=-1) * w).sum()))

    def to(self, device: torch.device | str) -> Mesh:
        return Mesh(*(getattr(self, k).to(device) for k in
                      ("positions", "faces", "uvs", "normals", "tangents")))

    def with_face_tangents(self) -> Mesh:
        """This mesh unwelded, three vertices per face (positions, normals and uv copied),
        each corner's tangent its face's own unit ``∂p/∂u`` with the vertex's handedness
        (the vertex tangent where the face's uv is degenerate). The three corners share
        it, so interpolated it stays the face's, and every frame built from it (glTF
        viewers, the viewer, :func:`~invrender.mapping.frame.surface_frame`) makes it
        orthogonal to the interpolated normal: the frame of
        ``RenderSettings.tangent_frame = "face"``, Mitsuba 3's ``normalmap`` frame. (The
        tangents are not orthogonal to the corner normals, unlike :attr:`tangents`
        otherwise.)"""
        f = self.faces.long()
        corner = f.reshape(-1)
        n = self.normals[corner]
        of_face = torch.arange(len(f), device=f.device).repeat_interleave(3)
        tangents = face_tangents(self.positions.double(), f, self.uvs.double(), of_face,
                                 self.tangents[corner], unit=True)
        faces = torch.arange(len(corner), dtype=self.faces.dtype,
                             device=self.faces.device).reshape(-1, 3)
        return Mesh(self.positions[corner], faces, self.uvs[corner], n, tangents)


def face_tangents(positions: torch.Tensor, faces: torch.Tensor, uvs: torch.Tensor,
                  face: torch.Tensor, fallback: torch.Tensor, unit: bool = False
                  ) -> torch.Tensor:
    """``[N, 4]`` the tangent of Mitsuba 3's ``normalmap`` at ``N`` points on the faces
    ``face`` ``[N]`` of ``positions`` ``[V, 3]``, ``faces`` ``[F, 3]``, ``uvs`` ``[V, 2]``:
    the face's ``∂p/∂u`` (normalised, in ``positions``' dtype, with ``unit``) with the
    handedness ``w`` of ``fallback`` ``[N, 4]`` (the points' vertex tangents), and
    ``fallback`` itself where the face's uv is degenerate. In ``fallback``'s dtype."""
    dpdu = face_uv_derivatives(positions, faces, uvs)[0][face]
    ok = dpdu.norm(dim=-1, keepdim=True) > 0
    if unit:
        dpdu = torch.nn.functional.normalize(dpdu, dim=-1, eps=1e-300)
    return torch.cat([torch.where(ok, dpdu.to(fallback.dtype), fallback[:, :3]),
                      fallback[:, 3:]], -1)


def corner_normals(positions: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``[F, 3, 3]`` each face corner's share of its vertex's normal: the face's unit
    normal times the face's angle at that corner (Thürmer and Wüthrich 1998, "Computing
    vertex normals from polygonal facets"; the weighting Mitsuba 3 and trimesh use when a
    file has no normals). Zero for a degenerate face, with finite gradients."""
    p = positions[faces]  # [F, 3 corners, 3]
    fn = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    twice_area = (fn.square().sum(-1) + 1e-30).sqrt()  # = |a × b| at every corner
    a, b = p.roll(-1, 1) - p, p.roll(-2, 1) - p  # the two edges leaving each corner
    angle = torch.atan2(twice_area[:, None], (a * b).sum(-1))
    return (fn / twice_area[:, None])[:, None, :] * angle[..., None]


def vertex_normals(positions: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Angle-weighted vertex normals ``[V, 3]`` (:func:`corner_normals`; a vertex on no
    face, or whose faces cancel, gets ``+y``)."""
    n = torch.zeros_like(positions).index_add_(0, faces.reshape(-1),
                                               corner_normals(positions, faces).reshape(-1, 3))
    fallback = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device).expand_as(n)
    ok = n.norm(dim=-1, keepdim=True) > 1e-20
    return torch.where(ok, torch.nn.functional.normalize(n, dim=-1, eps=1e-30), fallback)


def face_uv_derivatives(p: torch.Tensor, f: torch.Tensor, uv: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-face ``∂p/∂u``, ``∂p/∂v`` ``[F, 3]`` and world area ``[F]`` from positions
    ``[V, 3]``, faces ``[F, 3]`` and uvs ``[V, 2]`` (zero derivatives where the uv
    triangle is degenerate)."""
    p0, p1, p2 = (p[f[:, k]] for k in range(3))
    t0, t1, t2 = (uv[f[:, k]] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    safe = torch.where(det.abs() > 1e-20, det, torch.ones_like(det))
    r = torch.where(det.abs() > 1e-20, 1.0 / safe, torch.zeros_like(det))[:, None]
    dpdu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r
    dpdv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r
    area = 0.5 * torch.linalg.cross(e1, e2).norm(dim=-1)
    return dpdu, dpdv, area


def vertex_tangents(positions: torch.Tensor, faces: torch.Tensor, uvs: torch.Tensor,
                    normals: torch.Tensor) -> torch.Tensor:
    """Per-vertex tangents ``[V, 4]``: ``T = ∂p/∂u`` (area-weighted over faces),
    Gram-Schmidt against the normal, ``w = ±1`` so that ``w·(N × T)`` is ``-∂p/∂v``
    (the direction of decreasing ``v``). Faces with degenerate uv contribute nothing;
    a vertex with no usable face gets any unit vector orthogonal to its normal."""
    dpdu, dpdv, area = face_uv_derivatives(positions, faces, uvs)
    idx = faces.reshape(-1)
    w = area[:, None]
    t = torch.zeros_like(positions).index_add_(0, idx, (dpdu * w).repeat_interleave(3, 0))
    b = torch.zeros_like(positions).index_add_(0, idx, (-dpdv * w).repeat_interleave(3, 0))
    n = normals
    t = t - n * (n * t).sum(-1, keepdim=True)
    # Fallback tangent: the axis least aligned with n, orthogonalised.
    axis = torch.eye(3, dtype=n.dtype)[n.abs().argmin(dim=-1)]
    fb = axis - n * (n * axis).sum(-1, keepdim=True)
    ok = t.norm(dim=-1, keepdim=True) > 1e-12
    t = torch.where(ok, t, fb)
    t = torch.nn.functional.normalize(t, dim=-1, eps=1e-30)
    sign = torch.where((torch.linalg.cross(n, t) * b).sum(-1) < 0, -1.0, 1.0).to(n.dtype)
    return torch.cat([t, sign[:, None]], dim=-1)


def face_normals(positions: torch.Tensor, faces: torch.Tensor,
                 vertex_normals: torch.Tensor) -> torch.Tensor:
    """Unit face normals ``[F, 3]`` (the geometric normals) of ``positions [V, 3]`` and
    ``faces [F, 3]``, oriented like the faces' ``vertex_normals [V, 3]``."""
    p0, p1, p2 = (positions[faces[:, k]] for k in range(3))
    fn = torch.nn.functional.normalize(torch.linalg.cross(p1 - p0, p2 - p0, dim=-1), dim=-1,
                                       eps=1e-30)
    vn = vertex_normals[faces].sum(1).to(fn.dtype)
    return torch.where((fn * vn).sum(-1, keepdim=True) < 0, -fn, fn)


def make_quad(size: float = 2.0) -> Mesh:
    """A ``size × size`` quad in the ``y = 0`` plane facing ``+y``.

    ``u`` runs along ``+x`` and ``v`` along ``+z`` (v down in the image is toward
    the viewer of a camera on the ``+z`` side), so the tangent is ``+x`` and the
    normal map's ``+Y`` is ``-z``.
    """
    h = size / 2
    positions = [[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h]]
    uvs = [[0, 0], [1, 0], [1, 1], [0, 1]]
    faces = [[0, 2, 1], [0, 3, 2]]  # counter-clockwise seen from +y
    return Mesh.from_arrays(positions, faces, uvs, normals=[[0, 1, 0]] * 4)


def load_mesh(path: str | Path) -> Mesh:
    """Load an OBJ (:func:`invrender.scene.obj.read_obj`, numpy only) or a
    PLY/GLB/GLTF/OFF mesh (through trimesh) with UVs.

    The texture coordinates are read as Mitsuba 3's loaders read them by default, so a
    dataset rendered from the same file sees the same texels: an OBJ's ``vt`` has ``v``
    up (``flip_tex_coords`` true in Mitsuba's ``obj`` plugin), a PLY's ``u, v`` (or
    ``s, t``, ``texture_u, texture_v``) are taken as stored (``flip_tex_coords`` false
    in its ``ply`` plugin), and glTF's are ``v`` down by that format's definition.

    Raises:
        InvrenderError: missing file, unreadable file, or a mesh without UVs.
    """
    path = Path(path)
    if not path.is_file():
        raise InvrenderError(f"mesh not found: {path}")
    if path.suffix.lower() == ".obj":
        from invrender.scene.obj import read_obj

        return read_obj(path)
    import trimesh

    try:
        # Not force="mesh": that path drops the file's vertex normals.
        loaded = trimesh.load(str(path), process=False)
        if isinstance(loaded, trimesh.Scene):
            geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
            if not geoms:
                raise InvrenderError(f"mesh {path} holds no triangle mesh")
            loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    except InvrenderError:
        raise
    except Exception as e:
        raise InvrenderError(f"cannot read mesh {path}: {e}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise InvrenderError(f"{path} is not a triangle mesh ({type(loaded).__name__})")
    uv = getattr(getattr(loaded, "visual", None), "uv", None)
    if uv is None or len(uv) != len(loaded.vertices):
        raise InvrenderError(no_uv_message(path))
    if len(loaded.faces) == 0:
        raise InvrenderError(f"mesh {path} has no faces")
    uv = np.asarray(uv, dtype=np.float64).copy()
    if path.suffix.lower() != ".ply":  # trimesh turns glTF's v to v up; a PLY's it keeps
        uv[:, 1] = 1.0 - uv[:, 1]
    normals = np.array(loaded.vertex_normals)  # the file's, else trimesh's own
    return Mesh.from_arrays(np.asarray(loaded.vertices), np.asarray(loaded.faces), uv, normals)


def no_uv_message(path: Path) -> str:
    """The error for a mesh without texture coordinates, with the fix."""
    return (f"mesh {path} has no texture coordinates; unwrap it (e.g. in Blender: "
            "UV > Smart UV Project) and export with UVs")


def save_obj(mesh: Mesh, path: str | Path) -> None:
    """Write a Wavefront OBJ (``vt`` with ``v`` up, as the format expects), atomically."""
    from invrender.io import write_text

    p, uv, n = mesh.positions.numpy(), mesh.uvs.numpy(), mesh.normals.numpy()
    lines = ["# invrender mesh"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in p]
    lines += [f"vt {u:.9g} {1.0 - v:.9g}" for u, v in uv]
    lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in n]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in face)
              for face in mesh.faces.numpy()]
    write_text(path, "\n".join(lines) + "\n")
