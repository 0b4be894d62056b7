"""The numpy OBJ reader behind :func:`load_mesh`: the same triangles as trimesh's OBJ
loader (which the ``.obj`` path no longer imports), the file's normals, relative indices,
polygons, uv seams, and one-line errors naming the line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.scene.mesh import Mesh, load_mesh, make_quad, save_obj
from invrender.scene.obj import read_obj
from tests.meshes import cylinder_point, grid_mesh, sphere_point

ROOT = Path(__file__).resolve().parents[1]


def trimesh_mesh(path: Path) -> Mesh:
    """``path`` read by trimesh as ``load_mesh``'s trimesh path reads any format."""
    trimesh = pytest.importorskip("trimesh")
    loaded = trimesh.load(str(path), process=False)
    assert isinstance(loaded, trimesh.Trimesh), type(loaded)
    uv = np.asarray(loaded.visual.uv, dtype=np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return Mesh.from_arrays(np.asarray(loaded.vertices), np.asarray(loaded.faces), uv,
                            np.array(loaded.vertex_normals))


def triangles(mesh: Mesh, normals: bool = False) -> np.ndarray:
    """``[F, 3, 5]`` (or ``[F, 3, 8]`` with the normals) corner (position, uv[, normal])
    of every face, each face rotated to start at its smallest corner (the winding kept),
    the faces sorted: equal for the same triangles whatever the vertex and face order."""
    parts = [mesh.positions, mesh.uvs] + ([mesh.normals] if normals else [])
    c = torch.cat(parts, -1).double().numpy()[mesh.faces.numpy()]
    key = np.round(c, 5)
    _, rank = np.unique(key.reshape(-1, c.shape[-1]), axis=0, return_inverse=True)
    start = rank.reshape(-1, 3).argmin(1)
    roll = (start[:, None] + np.arange(3)) % 3
    rows = np.arange(len(c))[:, None]
    c, key = c[rows, roll], key[rows, roll]
    return c[np.lexsort(key.reshape(len(c), -1).T[::-1])]


def assert_same_triangles(a: Mesh, b: Mesh, normals: bool = False) -> None:
    ta, tb = triangles(a, normals), triangles(b, normals)
    assert ta.shape == tb.shape
    np.testing.assert_allclose(ta, tb, atol=1e-6)


def write(tmp_path: Path, text: str, name: str = "m.obj", newline: str = "\n") -> Path:
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


# --------------------------------------------------------------------------- trimesh


SAVED = {
    "quad": make_quad,
    "sphere": lambda: grid_mesh(sphere_point, 12, 6, v_range=(0.1, 0.9)),
    "cylinder": lambda: grid_mesh(cylinder_point, 9, 4),
}


@pytest.mark.parametrize("name", sorted(SAVED))
def test_save_obj_files_read_as_trimesh_does(tmp_path, name):
    mesh = SAVED[name]()
    path = tmp_path / f"{name}.obj"
    save_obj(mesh, path)
    ours = load_mesh(path)
    assert_same_triangles(ours, trimesh_mesh(path), normals=True)
    assert_same_triangles(ours, mesh, normals=True)  # and the mesh written
    assert torch.equal(ours.faces, mesh.faces)  # i/i/i corners keep the file's order


# Quads and a triangle, i/j corners without normals, negative indices after all data
# (where trimesh, which counts them from the file's end, agrees with the format).
QUADS = """# two quads and a triangle
mtllib absent.mtl
o strip
v 0 0 0
v 1 0 0
v 1 1 0.25
v 0 1 0
v 2 0 0.5
v 2 1 0.75
vt 0 0
vt 0.5 0
vt 0.5 1
vt 0 1
vt 1 0
vt 1 1
g front
usemtl paint
s 1
f 1/1 2/2 3/3 4/4
f -5/-5 -2/-2 -1/-1 -4/-4
f 4/4 3/3 -1/-1
l 1 2
"""

# Position 2 and 3 on a uv seam: the left face uses vt 2, 3 and the right one vt 5, 6.
SEAM = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0.3
v 2 1 0.3
vt 0 0
vt 0.5 0
vt 0.5 1
vt 0 1
vt 0.1 0.2
vt 0.1 0.8
vt 0.6 0.2
vt 0.6 0.8
vn 0 0 1
vn -0.3 0 1
f 1/1/1 2/2/1 3/3/1
f 1/1/1 3/3/1 4/4/1
f 2/5/2 5/7/2 6/8/2
f 2/5/2 6/8/2 3/6/2
"""

# A crease: positions 2 and 3 share their uv across it but not their normal.
CREASE = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 1
v 2 1 1
vt 0 0
vt 0.5 0
vt 0.5 1
vt 0 1
vt 1 0
vt 1 1
vn 0 0 1
vn -0.7071 0 0.7071
f 1/1/1 2/2/1 3/3/1 4/4/1
f 2/2/2 5/5/2 6/6/2 3/3/2
"""

# A hexagon (fanned) with a w on the positions and texture coordinates, and a triangle.
HEXAGON = "".join(
    [f"v {np.cos(a):.6f} {np.sin(a):.6f} {0.1 * np.sin(3 * a):.6f} 1.0\n"
     for a in np.linspace(0, 2 * np.pi, 7)[:6]]
    + ["v 0 0 1\n"]
    + [f"vt {0.5 + 0.5 * np.cos(a):.6f} {0.5 + 0.5 * np.sin(a):.6f} 0\n"
       for a in np.linspace(0, 2 * np.pi, 7)[:6]]
    + ["vt 0.5 0.5\n", "f 1/1 2/2 3/3 4/4 5/5 6/6\n", "f 1/1 6/6 7/7\n"])


@pytest.mark.parametrize("name", ["QUADS", "SEAM", "CREASE", "HEXAGON"])
def test_hand_written_files_read_as_trimesh_does(tmp_path, name):
    text = globals()[name]
    path = write(tmp_path, text)
    ours = read_obj(path)
    theirs = trimesh_mesh(path)
    with_normals = "vn " in text
    assert_same_triangles(ours, theirs, normals=with_normals)
    faces = [line.split()[1:] for line in text.splitlines() if line.startswith("f ")]
    if name != "QUADS":  # the relative corners there name the same tuples as others
        assert ours.positions.shape[0] == len({c for f in faces for c in f})  # one a tuple
    assert ours.num_faces == sum(len(f) - 2 for f in faces)
    if not with_normals:  # computed over the split vertices (against Mitsuba's own:
        own = Mesh.from_arrays(ours.positions, ours.faces, ours.uvs)  # test_mesh_uv_mitsuba)
        assert torch.allclose(ours.normals, own.normals)


def test_seam_splits_the_vertex(tmp_path):
    mesh = read_obj(write(tmp_path, SEAM))
    assert mesh.positions.shape[0] == 8  # 6 positions, 2 of them on the seam
    at = (mesh.positions - torch.tensor([1.0, 0.0, 0.0])).norm(dim=-1) < 1e-6
    assert at.sum() == 2
    uvs = {tuple(np.round(uv, 5)) for uv in mesh.uvs[at].tolist()}
    assert uvs == {(0.5, 1.0), (0.1, 0.8)}  # v flipped: ours is v down
    n = torch.nn.functional.normalize(torch.tensor([-0.3, 0.0, 1.0]), dim=0)
    assert sorted(mesh.normals[at][:, 0].tolist()) == pytest.approx([float(n[0]), 0.0])


def test_an_xatlas_obj_reads_as_trimesh_reads_it(tmp_path):
    """An icosphere unwrapped by xatlas into an atlas (seams everywhere, vertices split
    along them) and written by xatlas's own OBJ writer, with normals: the same mesh as
    trimesh reads, tensor for tensor (the generalization suite's ``atlas_obj`` is such a
    file)."""
    xatlas, trimesh = pytest.importorskip("xatlas"), pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=2)
    vmap, faces, uvs = xatlas.parametrize(np.asarray(sphere.vertices, np.float32),
                                          np.asarray(sphere.faces, np.uint32))
    positions = np.asarray(sphere.vertices, np.float32)[vmap]
    normals = np.asarray(sphere.vertex_normals, np.float32)[vmap]
    path = tmp_path / "atlas.obj"
    xatlas.export(str(path), positions, faces, uvs, normals)
    ours, theirs = load_mesh(path), trimesh_mesh(path)
    assert ours.num_faces == len(sphere.faces) and ours.positions.shape[0] == len(vmap)
    assert len(vmap) > len(sphere.vertices)  # split along the charts' seams
    assert_same_triangles(ours, theirs, normals=True)
    for k in ("positions", "faces", "uvs", "normals", "tangents"):
        assert torch.equal(getattr(ours, k), getattr(theirs, k)), k


# ---------------------------------------------------------------- the format's corners


def test_relative_indices_count_back_from_the_face(tmp_path):
    # The first face comes before the second quad's data: -1 is vertex 4 there.
    relative = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                "f -4/-4 -3/-3 -2/-2 -1/-1\n"
                "v 2 0 0\nv 2 1 0\nvt 0.5 0\nvt 0.5 1\n"
                "f -5/-5 -2/-2 -1/-1 -4/-4\n")
    absolute = relative.replace("f -4/-4 -3/-3 -2/-2 -1/-1", "f 1/1 2/2 3/3 4/4").replace(
        "f -5/-5 -2/-2 -1/-1 -4/-4", "f 2/2 5/5 6/6 3/3")
    a = read_obj(write(tmp_path, relative, "relative.obj"))
    b = read_obj(write(tmp_path, absolute, "absolute.obj"))
    assert a.num_faces == 4
    for k in ("positions", "faces", "uvs", "normals"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


def test_polygons_fan_from_the_first_corner(tmp_path):
    mesh = read_obj(write(tmp_path, HEXAGON))
    p = mesh.positions[mesh.faces[:4]]
    first = torch.tensor([1.0, 0.0, 0.0])
    assert all((p[i, 0] - first).norm() < 1e-6 for i in range(4))  # (0,1,2), (0,2,3), ...


def test_the_noise_of_real_files_is_skipped(tmp_path):
    """CRLF, comments after data, indented lines, continuations, tabs, vertex colours,
    object, group, smoothing, material, line and point lines: the same mesh."""
    clean = write(tmp_path, QUADS, "clean.obj")
    lines = QUADS.splitlines()
    noisy = []
    for i, line in enumerate(lines):
        if line.startswith("v "):
            line += " 0.5 0.5 0.5"  # a vertex colour
        if i % 3 == 0:
            line = "  " + line.replace(" ", "\t", 1)
        if line.strip().startswith(("f", "vt")):
            line += "  # a comment"
        noisy.append(line)
    noisy[-3] = noisy[-3].replace(" -2/-2", " \\\n -2/-2")  # a continued face
    text = "\n".join(noisy + ["p 1", "vp 0.5 0.5", "newkeyword 1 2", "# end"]) + "\n"
    a = read_obj(write(tmp_path, text, "noisy.obj", newline="\r\n"))
    b = read_obj(clean)
    for k in ("positions", "faces", "uvs", "normals", "tangents"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


def test_a_crease_splits_the_vertex(tmp_path):
    mesh = read_obj(write(tmp_path, CREASE))
    assert mesh.positions.shape[0] == 8  # 6 positions, 2 of them on the crease
    at = (mesh.positions - torch.tensor([1.0, 0.0, 0.0])).norm(dim=-1) < 1e-6
    assert torch.equal(mesh.uvs[at][0], mesh.uvs[at][1])
    assert sorted(mesh.normals[at][:, 0].tolist()) == pytest.approx([-0.5 ** 0.5, 0.0],
                                                                    abs=1e-4)


def test_normals_only_where_every_corner_has_one(tmp_path):
    some = SEAM.replace("f 2/5/2 5/7/2 6/8/2", "f 2/5 5/7 6/8")
    mesh = read_obj(write(tmp_path, some))
    own = Mesh.from_arrays(mesh.positions, mesh.faces, mesh.uvs)
    assert torch.allclose(mesh.normals, own.normals)
    assert mesh.positions.shape[0] == 8


def test_dtypes_match_the_trimesh_path(tmp_path):
    # More digits than float32 holds: parsed as float64 and rounded once, as trimesh's.
    text = ("v 0.123456789012345 -7.00000012345 1e-3\nv 1 0 0\nv 0 1 0.33333333333333\n"
            "vt 0.1 0.2\nvt 0.7 0.2\nvt 0.1 0.9\nf 1/1 2/2 3/3\n")
    path = write(tmp_path, text)
    ours, theirs = read_obj(path), trimesh_mesh(path)
    for k in ("positions", "faces", "uvs", "normals", "tangents"):
        a, b = getattr(ours, k), getattr(theirs, k)
        assert a.dtype == b.dtype and a.shape == b.shape, k
    assert ours.positions.dtype == torch.float32 and ours.faces.dtype == torch.int64
    assert torch.equal(ours.positions, theirs.positions)
    assert torch.equal(ours.uvs, theirs.uvs)
    expect = torch.tensor(np.array([[0.123456789012345, -7.00000012345, 1e-3]]),
                          dtype=torch.float32)
    assert torch.equal(ours.positions[:1], expect)


def test_reading_an_obj_does_not_import_trimesh(tmp_path):
    path = tmp_path / "quad.obj"
    save_obj(make_quad(), path)
    code = ("import sys; from invrender.scene.mesh import load_mesh; "
            f"m = load_mesh({str(path)!r}); assert m.num_faces == 2; "
            "print('trimesh' in sys.modules, 'scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


# --------------------------------------------------------------------------- errors

V3 = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
VT3 = "vt 0 0\nvt 1 0\nvt 0 1\n"

ERRORS = {
    "no uv": (V3 + "f 1 2 3\n", "has no texture coordinates; unwrap it"),
    "normals, no uv": (V3 + "vn 0 0 1\nf 1//1 2//1 3//1\n", "has no texture coordinates"),
    "some uv": (V3 + VT3 + "f 1/1 2/2 3\n", "UV > Smart UV Project"),
    "no faces": (V3 + VT3 + "l 1 2\n", "has no faces"),
    "empty": ("", "has no faces"),
    "vertex index": (V3 + VT3 + "f 1/1 2/2 9/3\n", "line 7: vertex index 9 out of range"),
    "relative index": (V3 + VT3 + "f -4/1 2/2 3/3\n", "line 7: vertex index -4 out of range"),
    "index 0": (V3 + VT3 + "f 0/1 2/2 3/3\n", "line 7: vertex index 0 out of range"),
    "uv index": (V3 + VT3 + "f 1/1 2/5 3/3\n",
                 "line 7: texture coordinate index 5 out of range"),
    "normal index": (V3 + VT3 + "vn 0 0 1\nf 1/1/1 2/2/1 3/3/2\n",
                     "line 8: normal index 2 out of range"),
    "bad float": ("v 0 0 0\nv 1 0,5 0\n" + VT3, "line 2: malformed vertex 'v 1 0,5 0'"),
    "bad uv": (V3 + "vt 0 0\nvt 1 zero\n", "line 5: malformed texture coordinate"),
    "bad index": (V3 + VT3 + "f 1/1 2/2 3.0/3\n", "line 7: malformed face"),
    "four fields": (V3 + VT3 + "f 1/1/1/1 2/2 3/3\n", "line 7: malformed face"),
    "empty field": (V3 + VT3 + "f 1/ 2/2 3/3\n", "line 7: malformed face"),
    "two corners": (V3 + VT3 + "f 1/1 2/2 3/3\nf 1/1 2/2\n", "line 8: a face needs at least"),
    "short vertex": ("v 0 0 0\nv 1 0\n", "line 2: vertex with fewer than 3 numbers"),
    "short uv": (V3 + "vt 0.5\n", "line 4: texture coordinate with fewer than 2"),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_bad_files_are_one_line_errors(tmp_path, case):
    text, fragment = ERRORS[case]
    path = write(tmp_path, text, "bad.obj")
    with pytest.raises(InvrenderError) as err:
        load_mesh(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert fragment in msg, msg
    if "line " in fragment:
        assert msg.startswith(f"cannot read mesh {path}: line "), msg


def test_a_missing_file_is_a_one_line_error(tmp_path):
    with pytest.raises(InvrenderError, match="mesh not found"):
        load_mesh(tmp_path / "absent.obj")
    with pytest.raises(InvrenderError, match="cannot read mesh"):
        read_obj(tmp_path / "absent.obj")
