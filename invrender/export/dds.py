"""Block-compressed copies of a package's maps as DDS files, with their full mip chains.

What is compressed (:func:`compressible_maps`):

- **BC1** for every 3-channel model parameter whose range lies in ``[0, 1]`` (``albedo``,
  ``base_color``, ``specular``, ``f0``, ...). Parameters the model stores with the sRGB
  transfer function (``ParamSpec.srgb``: the diffuse colours) are encoded sRGB and
  tagged ``BC1_UNORM_SRGB``: GL decodes them to linear before filtering
  (``GL_COMPRESSED_SRGB_S3TC_DXT1_EXT``), which keeps 8-bit-like steps in the darks;
  the others are linear ``BC1_UNORM`` (``GL_COMPRESSED_RGB_S3TC_DXT1_EXT``).
- **BC5** (``BC5_UNORM``, ``GL_COMPRESSED_RG_RGTC2``) for the normal map: ``x, y`` as
  ``0.5 n + 0.5``; readers reconstruct ``z = √max(0, 1 − x² − y²)``.

Each level of the chain (:func:`~invrender.ops.texture.mip_sizes`: down to 1×1) is the
box-downsampled float map (:func:`~invrender.ops.texture.build_mips`; colours averaged
in linear, normals renormalised), then encoded by :mod:`invrender.ops.compress` (levels
under 4 texels a side are edge-padded to one block, as that module does).

File layout: ``"DDS "``, the 124-byte ``DDS_HEADER`` (``DDSD_CAPS | HEIGHT | WIDTH |
PIXELFORMAT | MIPMAPCOUNT | LINEARSIZE``, ``DDSCAPS_TEXTURE | MIPMAP | COMPLEX``), its
pixel format ``DDPF_FOURCC`` with FourCC ``DX10``, then the 20-byte
``DDS_HEADER_DXT10`` (``DXGI_FORMAT`` 71 ``BC1_UNORM``, 72 ``BC1_UNORM_SRGB`` or 83
``BC5_UNORM``; ``TEXTURE2D``, array size 1) and the levels, largest first, each block
row top to bottom (row 0 of the map first: ``v = 0``, the orientation of every upload).
:func:`read_dds` also takes the legacy FourCCs ``DXT1`` and ``ATI2`` / ``BC5U``.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from invrender.errors import InvrenderError
from invrender.io import atomic_path, linear_to_srgb
from invrender.ops.compress import BC1_BYTES, BC5_BYTES, encode_bc1, encode_normals_bc5
from invrender.ops.texture import build_mips, mip_sizes
from invrender.shading.models import ModelSpec

__all__ = ["CONVENTION", "FORMATS", "CompressedMap", "compress_map", "compressed_file",
           "compressible_maps", "dds_bytes", "manifest_entries", "read_compressed", "read_dds",
           "write_dds"]

CONVENTION = (
    "DDS with the DX10 header, full mip chains, largest level first, row 0 = v 0; "
    "BC1_UNORM_SRGB holds the sRGB-encoded colour (decoded to linear before filtering), "
    "BC1_UNORM linear values; BC5_UNORM holds 0.5*n+0.5 of the normal's x, y in R, G: "
    "z = sqrt(max(0, 1 - x^2 - y^2))")

#: DXGI format name → (DXGI code, bytes per 4×4 block).
FORMATS: dict[str, tuple[int, int]] = {"BC1_UNORM": (71, BC1_BYTES),
                                       "BC1_UNORM_SRGB": (72, BC1_BYTES),
                                       "BC5_UNORM": (83, BC5_BYTES)}
_BY_CODE = {code: name for name, (code, _) in FORMATS.items()}
_LEGACY = {b"DXT1": "BC1_UNORM", b"ATI2": "BC5_UNORM", b"BC5U": "BC5_UNORM"}

_MAGIC = b"DDS "
_HEADER = struct.Struct("<7I44x8I5I")  # size, flags, h, w, linear size, depth, mips | pf | caps
_DX10 = struct.Struct("<5I")
_FLAGS = 0x1 | 0x2 | 0x4 | 0x1000 | 0x20000 | 0x80000
_CAPS = 0x1000 | 0x400000 | 0x8
_DDPF_FOURCC = 0x4
_DIM_TEXTURE2D = 3


@dataclass(frozen=True)
class CompressedMap:
    """A block-compressed mip chain.

    Attributes:
        format: a key of :data:`FORMATS`.
        levels: uint8 blocks ``[⌈H_l/4⌉, ⌈W_l/4⌉, bytes]`` per level, largest first.
        sizes: ``(H_l, W_l)`` texels of each level.
    """

    format: str
    levels: tuple[torch.Tensor, ...]
    sizes: tuple[tuple[int, int], ...]

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of level 0."""
        return self.sizes[0]

    @property
    def block_bytes(self) -> int:
        return FORMATS[self.format][1]


def compressed_file(name: str, fmt: str) -> str:
    """The package file of map ``name`` in ``fmt`` (``albedo.bc1.dds``, ``normal.bc5.dds``)."""
    return f"{name}.{fmt.split('_')[0].lower()}.dds"


def compressible_maps(spec: ModelSpec, names: set[str] | list[str]) -> dict[str, str]:
    """``{map name: format}`` of the maps of ``names`` a package of ``spec`` compresses:
    3-channel parameters in ``[0, 1]`` as BC1 (sRGB where ``ParamSpec.srgb``) and the
    normal map as BC5."""
    out = {p.name: "BC1_UNORM_SRGB" if p.srgb else "BC1_UNORM" for p in spec.params
           if p.channels == 3 and p.lo >= 0.0 and p.hi <= 1.0 and p.name in names}
    if "normal" in names:
        out["normal"] = "BC5_UNORM"
    return out


def compress_map(image: np.ndarray | torch.Tensor, fmt: str) -> CompressedMap:
    """Encode a float map ``[H, W, 3]`` (linear colour, or unit normals for
    ``BC5_UNORM``) with its full mip chain (see the module docstring)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown compressed format {fmt!r}; one of {sorted(FORMATS)}")
    t = torch.as_tensor(np.asarray(image, np.float32))
    levels = []
    for lv in build_mips(t):
        if fmt == "BC5_UNORM":
            lv = lv / lv.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            levels.append(encode_normals_bc5(lv))
        else:
            if fmt == "BC1_UNORM_SRGB":
                lv = torch.from_numpy(linear_to_srgb(lv.numpy()).astype(np.float32))
            levels.append(encode_bc1(lv))
    return CompressedMap(fmt, tuple(levels), tuple(mip_sizes(tuple(t.shape[:2]))))


def dds_bytes(cm: CompressedMap) -> bytes:
    """The DDS file of ``cm`` (DX10 header; see the module docstring)."""
    h, w = cm.size
    top = cm.levels[0]
    header = _HEADER.pack(124, _FLAGS, h, w, int(top.numel()), 0, len(cm.levels),
                          32, _DDPF_FOURCC, int.from_bytes(b"DX10", "little"), 0, 0, 0, 0, 0,
                          _CAPS, 0, 0, 0, 0)
    dx10 = _DX10.pack(FORMATS[cm.format][0], _DIM_TEXTURE2D, 0, 1, 0)
    data = b"".join(np.ascontiguousarray(lv.numpy()).tobytes() for lv in cm.levels)
    return _MAGIC + header + dx10 + data


def write_dds(path: str | os.PathLike, cm: CompressedMap) -> None:
    """Write ``cm`` to ``path`` atomically."""
    data = dds_bytes(cm)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _bad(path: Path, why: str) -> InvrenderError:
    return InvrenderError(f"{path} is not a readable BC1/BC5 DDS file ({why}); re-export it "
                          "with `invrender export`")


def read_dds(path: str | os.PathLike) -> CompressedMap:
    """Read a DDS file of BC1 / BC5 levels (as :func:`write_dds` writes, or with the
    legacy FourCCs ``DXT1`` / ``ATI2`` / ``BC5U``).

    Raises:
        InvrenderError: missing, truncated, another format, or sizes that do not add up
            (one line).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InvrenderError(f"cannot read {path}: {e.strerror or e}") from None
    if data[:4] != _MAGIC:
        raise _bad(path, "no 'DDS ' magic")
    if len(data) < 4 + _HEADER.size:
        raise _bad(path, f"{len(data)} bytes, shorter than the header")
    f = _HEADER.unpack_from(data, 4)
    size, _, h, w, _, _, mips, pf_size, pf_flags, fourcc = f[:10]
    if size != 124 or pf_size != 32:
        raise _bad(path, f"header sizes {size}/{pf_size}, expected 124/32")
    if not pf_flags & _DDPF_FOURCC:
        raise _bad(path, "uncompressed pixel format")
    code = fourcc.to_bytes(4, "little")
    offset = 4 + _HEADER.size
    if code == b"DX10":
        if len(data) < offset + _DX10.size:
            raise _bad(path, "truncated DX10 header")
        dxgi, dim, _, array, _ = _DX10.unpack_from(data, offset)
        offset += _DX10.size
        if dxgi not in _BY_CODE or dim != _DIM_TEXTURE2D or array != 1:
            raise _bad(path, f"DXGI format {dxgi}, dimension {dim}, array size {array}; "
                       f"expected a 2-D texture of {sorted(FORMATS)}")
        fmt = _BY_CODE[dxgi]
    elif code in _LEGACY:
        fmt = _LEGACY[code]
    else:
        raise _bad(path, f"FourCC {code!r}")
    if not (1 <= h <= 1 << 16 and 1 <= w <= 1 << 16):
        raise _bad(path, f"size {w}x{h}")
    sizes = mip_sizes((h, w), max(1, mips))
    if mips > len(mip_sizes((h, w))):
        raise _bad(path, f"{mips} mip levels for {w}x{h}")
    nbytes = FORMATS[fmt][1]
    shapes = [(-(-lh // 4), -(-lw // 4)) for lh, lw in sizes]
    want = offset + sum(bh * bw * nbytes for bh, bw in shapes)
    if len(data) != want:
        raise _bad(path, f"{len(data)} bytes, expected {want} for {len(sizes)} levels of "
                   f"{w}x{h} {fmt}")
    levels = []
    for bh, bw in shapes:
        n = bh * bw * nbytes
        a = np.frombuffer(data, np.uint8, n, offset).reshape(bh, bw, nbytes)
        levels.append(torch.from_numpy(a.copy()))
        offset += n
    return CompressedMap(fmt, tuple(levels), tuple(sizes))


# --------------------------------------------------------------------------- manifest


def manifest_entries(compressed: dict[str, CompressedMap]) -> dict:
    """The manifest's ``"compressed"`` object: per map its file, format, levels and
    size, and the ``"convention"``."""
    out: dict = {k: {"file": compressed_file(k, cm.format), "format": cm.format,
                     "levels": len(cm.levels), "size": list(cm.size)}
                 for k, cm in compressed.items()}
    return {"convention": CONVENTION, "maps": out}


def read_compressed(root: Path, manifest: dict, where: Path,
                    sizes: dict[str, tuple[int, int]]) -> dict[str, CompressedMap]:
    """The compressed maps a package manifest lists, each checked against its entry and
    the ``(H, W)`` of its float map in ``sizes`` (one-line errors)."""
    fix = "re-export it with `invrender export`"
    section = manifest.get("compressed") or {}
    entries = section.get("maps", {}) if isinstance(section, dict) else None
    if not isinstance(entries, dict):
        raise InvrenderError(f"{where}: 'compressed' must be an object; {fix}")
    out: dict[str, CompressedMap] = {}
    for name, entry in entries.items():
        try:
            file, fmt = str(entry["file"]), str(entry["format"])
        except (KeyError, TypeError) as e:
            raise InvrenderError(f"{where}: compressed map {name!r} is malformed "
                                 f"({type(e).__name__}: {e}); {fix}") from None
        cm = read_dds(root / file)
        if cm.format != fmt or cm.size != sizes.get(name):
            raise InvrenderError(f"{root / file} holds {cm.format} {cm.size}, the manifest "
                                 f"says {fmt} for map {name!r} of size {sizes.get(name)}; "
                                 f"{fix}")
        out[str(name)] = cm
    return out
