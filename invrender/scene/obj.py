"""A Wavefront OBJ reader in numpy alone (vectorised over the file's lines), so that
reading a dataset's mesh imports no mesh library: :func:`read_obj`."""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import NoReturn

import numpy as np

from invrender.errors import InvrenderError
from invrender.scene.mesh import Mesh, no_uv_message

__all__ = ["read_obj"]


#: The lines read_obj reads (it skips all others) and what each holds, for errors.
_OBJ_KEYWORDS = (b"v", b"vt", b"vn", b"f")
_OBJ_NAMES = ("vertex", "texture coordinate", "normal", "face")


def read_obj(path: Path) -> Mesh:
    """Read a Wavefront OBJ with numpy alone, vectorised (no trimesh import).

    Reads ``v`` (``w`` and vertex colours dropped), ``vt`` (``v`` flipped to ours), ``vn``
    and ``f`` with corners ``i``, ``i/j``, ``i//k``, ``i/j/k`` (a negative index counts back
    from the face's line), polygons fan-triangulated (0,1,2), (0,2,3), ... as trimesh does;
    other lines and trailing ``#`` comments are skipped, ``\\`` continuations joined (an
    error's line number then counts a continued line as one). The vertices are the unique
    (position, uv, normal) corners, ordered by position index, so a uv seam splits them.
    Normals are the file's where every corner names one, else :meth:`Mesh.from_arrays`'
    angle-weighted ones over the split vertices (as Mitsuba 3's ``obj`` plugin and
    trimesh compute them).

    Raises:
        InvrenderError: unreadable file, malformed number or corner, index out of range,
            a corner without texture coordinates, or no faces.
    """
    obj = _ObjFile(path)
    v, vt, vn = obj.table(0, 3), obj.table(1, 2), obj.table(2, 3)
    (vi, ti, ni), corners = obj.corners((len(v), len(vt), len(vn)))
    if (ti < 0).any():
        raise InvrenderError(no_uv_message(path))
    key = vi * len(vt) + ti
    with_normals = bool((ni >= 0).all())
    if with_normals:
        if (int(key.max()) + 1) * len(vn) >= 2**63:  # rank first so that the key fits
            key = np.unique(key, return_inverse=True)[1].reshape(-1)
        key = key * len(vn) + ni
    unique, inverse = np.unique(key, return_inverse=True)
    inverse = inverse.reshape(-1)
    corner = np.empty(len(unique), np.int64)
    corner[inverse] = np.arange(len(inverse))  # a corner of each unique tuple
    uv = vt[ti[corner]]
    uv[:, 1] = 1.0 - uv[:, 1]  # OBJ keeps v up; ours is v down
    normals = vn[ni[corner]] if with_normals else None
    faces = inverse[_fan(np.cumsum(corners) - corners, corners)]
    return Mesh.from_arrays(v[vi[corner]], faces, uv, normals)


class _ObjFile:
    """An OBJ file's lines for :func:`read_obj`: the numbers of each keyword's lines,
    checked, with errors naming the line."""

    def __init__(self, path: Path):
        try:
            data = path.read_bytes()
        except OSError as e:
            raise InvrenderError(f"cannot read mesh {path}: {e}") from None
        if b"\\" in data:
            data = data.replace(b"\\\r\n", b" ").replace(b"\\\n", b" ")
        if data[:1] in (b" ", b"\t") or b"\n " in data or b"\n\t" in data:
            data = re.sub(rb"(?m)^[ \t]+", b"", data)
        self.path, self.data = path, data
        self.buf, self.starts, self.ends, self.kind = _obj_lines(data)

    def fail(self, line: int, what: str) -> NoReturn:
        raise InvrenderError(f"cannot read mesh {self.path}: line {line + 1}: {what}")

    def parse(self, k: int) -> tuple[np.ndarray, ...]:
        """The lines of keyword ``k``, their numbers, each token's line (of these) and
        count of numbers, each line's count of tokens."""
        lines = np.flatnonzero(self.kind == k)
        buf, starts, ends = self.buf, self.starts, self.ends
        got = _obj_numbers(_join(buf, starts[lines], ends[lines]), k == 3)
        if got is None:  # find the line: each parses alone as in the whole
            bad = next((i for i in lines if _obj_numbers(
                buf[starts[i]:ends[i] + 1].tobytes(), k == 3) is None), lines[0])
            text = self.data[starts[bad]:ends[bad]].decode(errors="replace").strip()
            self.fail(bad, f"malformed {_OBJ_NAMES[k]} {text[:60]!r}")
        return lines, *got, np.bincount(got[1], minlength=len(lines))

    def table(self, k: int, width: int) -> np.ndarray:
        """The first ``width`` numbers ``[n, width]`` of the lines of keyword ``k``."""
        lines, nums, _, _, per = self.parse(k)
        if (per < width).any():
            self.fail(lines[np.argmax(per < width)],
                      f"{_OBJ_NAMES[k]} with fewer than {width} numbers")
        if (per == width).all():
            return nums.reshape(-1, width)
        return nums[(np.cumsum(per) - per)[:, None] + np.arange(width)]

    def corners(self, sizes: tuple[int, int, int]) -> tuple[list[np.ndarray], np.ndarray]:
        """The 0-based position, uv and normal indices of the faces' corners, in order
        (-1 where a corner has no uv or normal), and each face's count of corners;
        ``sizes``: how many positions, uvs and normals the file has."""
        lines, nums, line, count, per = self.parse(3)
        if not lines.size:
            raise InvrenderError(f"mesh {self.path} has no faces")
        if (per < 3).any():
            self.fail(lines[np.argmax(per < 3)], "a face needs at least 3 corners")
        corner_line = lines[line]
        first = np.cumsum(count) - count
        nums = np.r_[nums, 0, 0]
        out = []
        for field, n in enumerate(sizes):
            raw = np.where(count > field, nums[first + field], 0)
            i = raw - 1
            neg = raw < 0
            if neg.any():  # relative: -1 is the last one above the face's line
                above = np.searchsorted(np.flatnonzero(self.kind == field), corner_line[neg])
                i[neg] = above + raw[neg]
            bad = ((raw != 0) | (field == 0)) & ((i < 0) | (i >= n))
            if bad.any():
                j = int(np.argmax(bad))
                self.fail(int(corner_line[j]), f"{_OBJ_NAMES[field]} index {raw[j]} out of "
                          f"range (the file has {n})")
            out.append(i)
        return out, per


def _obj_lines(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``data`` as a writable byte array with the keywords and trailing comments of the
    data lines blanked; each line's start and end (its newline, one past ``data`` for the
    last); each line's keyword (an index into ``_OBJ_KEYWORDS``, -1 for any other)."""
    n = len(data)
    buf = np.full(n + 3, 10, np.uint8)  # newlines past the end to look ahead into
    buf[:n] = np.frombuffer(data, np.uint8)
    ends = np.flatnonzero(buf[:n + 1] == 10)
    starts = np.r_[0, ends[:-1] + 1]
    head = [buf[starts + i] for i in range(3)]
    kind = np.full(len(starts), -1, np.int8)
    for k, word in enumerate(_OBJ_KEYWORDS):
        hit = head[len(word)] <= 32  # the keyword, then blank (or the line's end)
        for i, c in enumerate(word):
            hit &= head[i] == c
        kind[hit] = k
        for i in range(len(word)):
            buf[starts[hit] + i] = 32
    if b"#" in data:
        hashes = np.flatnonzero(buf == 35)
        line = np.searchsorted(ends, hashes)
        keep = kind[line] >= 0
        for a, b in zip(hashes[keep].tolist(), ends[line[keep]].tolist(), strict=True):
            buf[a:b] = 32
    return buf, starts, ends, kind


def _join(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> bytes:
    """The lines ``buf[starts:ends + 1]`` (with their newlines) as one ``bytes``, copied
    run by run of adjacent lines."""
    if not starts.size:
        return b""
    cut = np.flatnonzero(starts[1:] != ends[:-1] + 1) + 1
    a, b = starts[np.r_[0, cut]], ends[np.r_[cut - 1, len(ends) - 1]] + 1
    view = memoryview(buf)
    return b"".join(view[i:j] for i, j in zip(a.tolist(), b.tolist(), strict=True))


def _obj_numbers(blob: bytes, faces: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The numbers of data lines ``blob`` (keywords blanked, each line ending in a
    newline): the numbers (float64, or for faces int64 indices with 0 for an empty
    field), each token's line, each token's count of numbers; None if any is malformed."""
    if faces and b"//" in blob:
        blob = blob.replace(b"//", b"/0/")
    b = np.frombuffer(blob, np.uint8)
    blank = b <= 32
    tokens = np.flatnonzero(blank[:-1] & ~blank[1:]) + 1  # every line starts blank
    line = np.searchsorted(np.flatnonzero(b == 10), tokens)
    count = np.ones(len(tokens), np.int64)
    if faces:
        slash = np.flatnonzero(b == 47)
        around = np.r_[b[slash - 1], b[slash + 1]]
        if ((around <= 32) | (around == 47)).any():
            return None  # a corner starting or ending with "/", or "///"
        first = np.arange(len(tokens)) + np.searchsorted(slash, tokens)
        count = np.diff(np.r_[first, len(tokens) + len(slash)])
        if count.size and count.max() > 3:
            return None
        blob = blob.replace(b"/", b" ")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # older numpy only warns
        try:
            nums = np.fromstring(blob, dtype=np.int64 if faces else np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None
    return (nums, line, count) if len(nums) == count.sum() else None


def _fan(first: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Triangles ``[T, 3]`` (corner indices) fanning each polygon, whose corners are
    ``first[i]`` to ``first[i] + corners[i] - 1``: (0,1,2), (0,2,3), ..."""
    if (corners == 3).all():
        return np.arange(3 * len(corners)).reshape(-1, 3)
    tris = corners - 2
    face = np.repeat(np.arange(len(corners)), tris)
    step = np.arange(int(tris.sum())) - np.repeat(np.cumsum(tris) - tris, tris)
    base = first[face]
    return np.stack([base, base + step + 1, base + step + 2], -1)
