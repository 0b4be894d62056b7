"""Block texture compression as tensors of blocks: BC1 (S3TC / DXT1) for colour maps and
BC5 (RGTC2 / 3Dc) for tangent-space normal maps.

Blocks cover 4×4 texels, row-major like the image (block row 0 holds texel rows 0–3,
which OpenGL reads at ``t = 0``: the same orientation as uncompressed uploads). An image
whose size is not a multiple of 4 is padded by repeating its last row / column; decoders
take ``size`` to crop it back.

**BC1** (``EXT_texture_compression_s3tc``), 8 bytes per block: ``color0``, ``color1``
(RGB565, little-endian, red in the high bits) then 32 bits of 2-bit indices, texel
``(j, i)`` of the block at bit ``2(4j + i)``. The endpoints expand to 8 bits by bit
replication; with ``color0 > color1`` the palette is ``c0, c1, ≈(2c0 + c1)/3,
≈(c0 + 2c1)/3``, otherwise ``c0, c1, ≈(c0 + c1)/2, black`` (transparent for the RGBA
variant).

The specifications leave the interpolants' rounding to the implementation. The decoders
here reproduce Mesa's (its GL readback and its llvmpipe sampler agree; measured with the
tests against OpenGL, bit for bit): an 8-bit lerp ``a + ((b − a) · w >> 8)`` (arithmetic
shift) with ``w = ⌊k · 255 / n⌋`` for the ``k``-th of ``n`` steps — ``w = 85, 170`` for
BC1's thirds — and ``(a + b + 1) >> 1`` for BC1's 3-colour midpoint. Other drivers may
differ by one step of 1/255.

**BC5** (``ARB_texture_compression_rgtc``, unsigned ``COMPRESSED_RG_RGTC2``), 16 bytes:
two RGTC1 channel blocks (red, then green), each ``v0, v1`` (8 bits) then 48 bits of
3-bit indices, texel ``(j, i)`` at bit ``3(4j + i)``. With ``v0 > v1``: ``v0, v1`` and
six interpolants ``≈((8 − k) v0 + (k − 1) v1) / 7``, ``k = 2..7``; otherwise ``v0, v1``,
four interpolants ``≈((6 − k) v0 + (k − 1) v1) / 5``, ``k = 2..5``, then 0 and 255
(rounded as above).

Encoders: BC1 takes the block's principal axis (covariance eigenvector) through its mean,
the extreme projections as endpoints, assigns indices, refits both endpoints by least
squares for those indices, and finishes with a ±1 search on the quantised endpoints,
trying the 3-colour mode too; BC5 searches each channel's endpoints around the block's
range in both modes. Both minimise the squared error in 8-bit units.

Normal maps (:func:`encode_normals_bc5` / :func:`decode_normals_bc5`): ``x, y`` are
stored as ``0.5 n + 0.5`` (the project's normal-map convention) and ``z = √(1 − x² − y²)``
is reconstructed (clamped at 0, then renormalised).
"""

from __future__ import annotations

import torch

BC1_BYTES = 8
BC5_BYTES = 16
CHUNK = 1024  # blocks encoded at a time (bounds the candidate tensors' memory)


# --------------------------------------------------------------------------- blocks


def _check_image(image: torch.Tensor, channels: int, name: str) -> None:
    if not isinstance(image, torch.Tensor) or image.ndim != 3 or image.shape[-1] != channels \
            or image.shape[0] < 1 or image.shape[1] < 1:
        got = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"{name} must be [H, W, {channels}], got {got}")


def _to_blocks(image: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """``[H, W, C]`` → ``[bh·bw, 16, C]`` (edge-padded to multiples of 4)."""
    H, W, C = image.shape
    ph, pw = -H % 4, -W % 4
    if ph or pw:
        rows = torch.cat([torch.arange(H), torch.full((ph,), H - 1)])
        cols = torch.cat([torch.arange(W), torch.full((pw,), W - 1)])
        image = image[rows][:, cols]
    bh, bw = image.shape[0] // 4, image.shape[1] // 4
    blocks = image.reshape(bh, 4, bw, 4, C).permute(0, 2, 1, 3, 4).reshape(bh * bw, 16, C)
    return blocks, bh, bw


def _from_blocks(texels: torch.Tensor, bh: int, bw: int, size: tuple[int, int] | None
                 ) -> torch.Tensor:
    """``[bh·bw, 16, C]`` → ``[4bh, 4bw, C]`` (cropped to ``size``)."""
    C = texels.shape[-1]
    img = texels.reshape(bh, bw, 4, 4, C).permute(0, 2, 1, 3, 4).reshape(4 * bh, 4 * bw, C)
    if size is not None:
        H, W = size
        if not (0 < H <= 4 * bh and 0 < W <= 4 * bw and H > 4 * bh - 4 and W > 4 * bw - 4):
            raise ValueError(f"size {tuple(size)} does not fit {bh}×{bw} blocks")
        img = img[:H, :W]
    return img


def _check_blocks(blocks: torch.Tensor, nbytes: int, name: str) -> None:
    if not isinstance(blocks, torch.Tensor) or blocks.ndim != 3 or blocks.shape[-1] != nbytes \
            or blocks.dtype != torch.uint8:
        got = (f"{tuple(blocks.shape)} {blocks.dtype}" if isinstance(blocks, torch.Tensor)
               else type(blocks).__name__)
        raise ValueError(f"{name} blocks must be uint8 [bh, bw, {nbytes}], got {got}")


def _pack_bits(idx: torch.Tensor, bits: int, nbytes: int) -> torch.Tensor:
    """``[n, 16]`` small ints → ``[n, nbytes]`` little-endian bytes of
    ``Σ idx_k << (bits·k)``."""
    shifts = torch.arange(16, dtype=torch.int64) * bits
    word = (idx.long() << shifts).sum(1)
    out = torch.stack([(word >> (8 * b)) & 0xFF for b in range(nbytes)], 1)
    return out.to(torch.uint8)


def _unpack_bits(data: torch.Tensor, bits: int) -> torch.Tensor:
    """``[n, nbytes]`` bytes → ``[n, 16]`` indices."""
    word = torch.zeros(data.shape[0], dtype=torch.int64)
    for b in range(data.shape[1]):
        word |= data[:, b].long() << (8 * b)
    shifts = torch.arange(16, dtype=torch.int64) * bits
    return (word[:, None] >> shifts) & ((1 << bits) - 1)


# --------------------------------------------------------------------------- BC1


def _expand565(c: torch.Tensor) -> torch.Tensor:
    """``[...]`` int64 RGB565 → ``[..., 3]`` 8-bit ints (bit replication)."""
    r = ((c >> 8) & 0xF8) | ((c >> 13) & 0x07)
    g = ((c >> 3) & 0xFC) | ((c >> 9) & 0x03)
    b = ((c << 3) & 0xF8) | ((c >> 2) & 0x07)
    return torch.stack([r, g, b], -1)


def _lerp8(a: torch.Tensor, b: torch.Tensor, k: int, n: int) -> torch.Tensor:
    """Mesa's 8-bit interpolation ``a + ((b − a) · ⌊k · 255 / n⌋ >> 8)`` (int64)."""
    return a + (((b - a) * (k * 255 // n)) >> 8)


def _bc1_palette(c0: torch.Tensor, c1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[...]`` packed endpoints → palette ``[..., 4, 3]`` (8-bit ints) and the
    3-colour flag ``[...]`` (``c0 ≤ c1``: entry 3 is black / transparent)."""
    e0, e1 = _expand565(c0), _expand565(c1)
    four = (c0 > c1)[..., None]
    p2 = torch.where(four, _lerp8(e0, e1, 1, 3), (e0 + e1 + 1) >> 1)
    p3 = torch.where(four, _lerp8(e0, e1, 2, 3), torch.zeros_like(e0))
    return torch.stack([e0, e1, p2, p3], -2), ~four[..., 0]


def decode_bc1(blocks: torch.Tensor, size: tuple[int, int] | None = None, *,
               alpha: bool = False, as_uint8: bool = False) -> torch.Tensor:
    """BC1 blocks → image.

    Args:
        blocks: uint8 ``[bh, bw, 8]``.
        size: ``(H, W)`` to crop to (default: ``4bh × 4bw``).
        alpha: return RGBA with the punch-through alpha of
            ``COMPRESSED_RGBA_S3TC_DXT1`` (index 3 of a 3-colour block: alpha 0);
            otherwise RGB (``COMPRESSED_RGB_S3TC_DXT1``: that texel is opaque black).
        as_uint8: 8-bit values instead of float32 ``k / 255``.
    Returns:
        ``[H, W, 3]`` (or 4 channels with ``alpha``).
    """
    _check_blocks(blocks, BC1_BYTES, "BC1")
    bh, bw = blocks.shape[:2]
    data = blocks.reshape(-1, BC1_BYTES).long()
    c0 = data[:, 0] | (data[:, 1] << 8)
    c1 = data[:, 2] | (data[:, 3] << 8)
    pal, three = _bc1_palette(c0, c1)
    idx = _unpack_bits(data[:, 4:8], 2)
    rgb = torch.gather(pal, 1, idx[..., None].expand(-1, -1, 3))
    out = rgb
    if alpha:
        a = torch.where(three[:, None] & (idx == 3), 0, 255)
        out = torch.cat([rgb, a[..., None]], -1)
    img = _from_blocks(out, bh, bw, size)
    return img.to(torch.uint8) if as_uint8 else img.float() / 255.0


def _pack565(rgb: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` 8-bit-scale floats → nearest RGB565 ``[...]`` int64 (per channel
    rounding of the expanded value)."""
    r = torch.round(rgb[..., 0].clamp(0, 255) * 31 / 255).long()
    g = torch.round(rgb[..., 1].clamp(0, 255) * 63 / 255).long()
    b = torch.round(rgb[..., 2].clamp(0, 255) * 31 / 255).long()
    return (r << 11) | (g << 5) | b


def _bc1_fit(px: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Best indices and squared error of each block's pixels ``[n, 16, 3]`` for
    candidate endpoints ``[n, K]``: ``(idx [n, K, 16], err [n, K])``."""
    pal, _ = _bc1_palette(c0, c1)  # [n, K, 4, 3]
    d = ((px[:, None, :, None, :] - pal[:, :, None].float()) ** 2).sum(-1)  # [n, K, 16, 4]
    best, idx = d.min(-1)
    return idx, best.sum(-1)


def _neighbours565(c: torch.Tensor) -> list[torch.Tensor]:
    """``c`` and its ±1 steps in each of R, G, B (clamped)."""
    r, g, b = (c >> 11) & 31, (c >> 5) & 63, c & 31
    out = [c]
    for comp, hi in ((0, 31), (1, 63), (2, 31)):
        for step in (-1, 1):
            rr, gg, bb = r.clone(), g.clone(), b.clone()
            t = (rr, gg, bb)[comp]
            t.add_(step).clamp_(0, hi)
            out.append((rr << 11) | (gg << 5) | bb)
    return out


def encode_bc1(image: torch.Tensor, *, iterations: int = 2, search_rounds: int = 2
               ) -> torch.Tensor:
    """Compress a colour image to BC1.

    Args:
        image: ``[H, W, 3]`` in ``[0, 1]`` (values outside are clamped), any encoding
            (compress sRGB-encoded albedo for 8-bit-like quality in the darks).
        iterations: least-squares endpoint refits after the principal-axis start.
        search_rounds: rounds of the ±1 endpoint search.
    Returns:
        uint8 blocks ``[⌈H/4⌉, ⌈W/4⌉, 8]``.
    """
    _check_image(image, 3, "image")
    px, bh, bw = _to_blocks(image.detach().float().cpu().clamp(0, 1) * 255.0)
    out = torch.cat([_encode_bc1_blocks(px[s:s + CHUNK], iterations, search_rounds)
                     for s in range(0, px.shape[0], CHUNK)])
    return out.reshape(bh, bw, BC1_BYTES)


def _encode_bc1_blocks(px: torch.Tensor, iterations: int, search_rounds: int
                       ) -> torch.Tensor:
    """``[n, 16, 3]`` pixels in 8-bit units → ``[n, 8]`` BC1 bytes."""
    n = px.shape[0]
    mean = px.mean(1, keepdim=True)
    centred = px - mean
    cov = centred.transpose(1, 2) @ centred
    _, vecs = torch.linalg.eigh(cov.double())
    axis = vecs[..., -1].float()  # principal direction [n, 3]
    t = (centred * axis[:, None]).sum(-1)
    e0 = mean[:, 0] + t.max(1).values[:, None] * axis
    e1 = mean[:, 0] + t.min(1).values[:, None] * axis
    c0, c1 = _pack565(e0), _pack565(e1)
    cand0, cand1 = c0[:, None], c1[:, None]
    idx, err = _bc1_fit(px, cand0, cand1)
    best_c0, best_c1, best_err = c0, c1, err[:, 0]
    # weights of c0 for palette indices 0..3 (4-colour mode; the ordering is fixed later)
    wts = torch.tensor([1.0, 0.0, 2.0 / 3.0, 1.0 / 3.0])
    for _ in range(iterations):
        idx, _ = _bc1_fit(px, best_c0[:, None], best_c1[:, None])
        w = wts[idx[:, 0]]  # [n, 16]
        # 3-colour blocks: their index semantics differ; refit only 4-colour ones
        four = best_c0 > best_c1
        a = (w * w).sum(1)
        b = (w * (1 - w)).sum(1)
        c = ((1 - w) * (1 - w)).sum(1)
        det = a * c - b * b
        rx0 = (w[..., None] * px).sum(1)
        rx1 = ((1 - w)[..., None] * px).sum(1)
        ok = (det.abs() > 1e-6) & four
        safe = torch.where(ok, det, torch.ones_like(det))[:, None]
        n0 = (c[:, None] * rx0 - b[:, None] * rx1) / safe
        n1 = (a[:, None] * rx1 - b[:, None] * rx0) / safe
        c0n, c1n = _pack565(n0), _pack565(n1)
        _, e_new = _bc1_fit(px, torch.stack([c0n, c1n], 1), torch.stack([c1n, c0n], 1))
        e_new = torch.where(ok[:, None], e_new, torch.full_like(e_new, float("inf")))
        k = e_new.argmin(1)
        e_best = e_new.gather(1, k[:, None])[:, 0]
        better = e_best < best_err
        nc0 = torch.where(k == 0, c0n, c1n)
        nc1 = torch.where(k == 0, c1n, c0n)
        best_c0 = torch.where(better, nc0, best_c0)
        best_c1 = torch.where(better, nc1, best_c1)
        best_err = torch.minimum(best_err, e_best)
    for _ in range(search_rounds):
        cands = []
        for a0 in _neighbours565(best_c0):
            cands.append((a0, best_c1))
        for a1 in _neighbours565(best_c1)[1:]:
            cands.append((best_c0, a1))
        k0 = torch.stack([c for c, _ in cands], 1)
        k1 = torch.stack([c for _, c in cands], 1)
        # both orders: 4-colour (c0 > c1) and 3-colour (c0 ≤ c1) palettes
        k0, k1 = torch.cat([k0, k1], 1), torch.cat([k1, k0], 1)
        _, e_c = _bc1_fit(px, k0, k1)
        k = e_c.argmin(1)
        e_best = e_c.gather(1, k[:, None])[:, 0]
        better = e_best < best_err
        best_c0 = torch.where(better, k0.gather(1, k[:, None])[:, 0], best_c0)
        best_c1 = torch.where(better, k1.gather(1, k[:, None])[:, 0], best_c1)
        best_err = torch.minimum(best_err, e_best)
    idx, _ = _bc1_fit(px, best_c0[:, None], best_c1[:, None])
    idx = idx[:, 0]
    # equal endpoints decode as a 3-colour block: keep to indices 0..2 (all equal colours)
    idx = torch.where((best_c0 == best_c1)[:, None] & (idx == 3), 0, idx)
    out = torch.empty(n, BC1_BYTES, dtype=torch.uint8)
    out[:, 0] = (best_c0 & 0xFF).to(torch.uint8)
    out[:, 1] = (best_c0 >> 8).to(torch.uint8)
    out[:, 2] = (best_c1 & 0xFF).to(torch.uint8)
    out[:, 3] = (best_c1 >> 8).to(torch.uint8)
    out[:, 4:] = _pack_bits(idx, 2, 4)
    return out


# --------------------------------------------------------------------------- BC5 / RGTC


def _rgtc_palette(v0: torch.Tensor, v1: torch.Tensor) -> torch.Tensor:
    """``[...]`` int64 endpoints → ``[..., 8]`` palette (8-bit ints)."""
    a, b = v0[..., None], v1[..., None]
    eight = torch.cat([_lerp8(a, b, k - 1, 7) for k in range(2, 8)], -1)
    six = torch.cat([_lerp8(a, b, k - 1, 5) for k in range(2, 6)], -1)
    six = torch.cat([six, torch.zeros_like(six[..., :1]), torch.full_like(six[..., :1], 255)],
                    -1)
    inter = torch.where((v0 > v1)[..., None], eight, six)
    return torch.cat([v0[..., None], v1[..., None], inter], -1)


def _rgtc_decode_channel(data: torch.Tensor) -> torch.Tensor:
    """``[n, 8]`` bytes of one RGTC1 block → ``[n, 16]`` 8-bit ints."""
    v0, v1 = data[:, 0].long(), data[:, 1].long()
    pal = _rgtc_palette(v0, v1)
    idx = _unpack_bits(data[:, 2:8], 3)
    return torch.gather(pal, 1, idx)


def decode_bc5(blocks: torch.Tensor, size: tuple[int, int] | None = None, *,
               as_uint8: bool = False) -> torch.Tensor:
    """BC5 (unsigned RGTC2) blocks ``[bh, bw, 16]`` uint8 → ``[H, W, 2]`` (red, green)
    float32 ``k / 255`` (or uint8 with ``as_uint8``), cropped to ``size``."""
    _check_blocks(blocks, BC5_BYTES, "BC5")
    bh, bw = blocks.shape[:2]
    data = blocks.reshape(-1, BC5_BYTES)
    rg = torch.stack([_rgtc_decode_channel(data[:, :8]), _rgtc_decode_channel(data[:, 8:])],
                     -1)
    img = _from_blocks(rg, bh, bw, size)
    return img.to(torch.uint8) if as_uint8 else img.float() / 255.0


def _rgtc_encode_channel(x: torch.Tensor, radius: int) -> torch.Tensor:
    """``[n, 16]`` values in 8-bit units → ``[n, 8]`` RGTC1 bytes (endpoint search around
    the block's range, both modes)."""
    n = x.shape[0]
    lo = torch.floor(x.min(1).values).long()
    hi = torch.ceil(x.max(1).values).long()
    off = torch.arange(-radius, radius + 1)
    a = (hi[:, None] + off).clamp(0, 255)  # candidates for the larger endpoint
    b = (lo[:, None] + off).clamp(0, 255)
    A = a[:, :, None].expand(-1, -1, len(off)).reshape(n, -1)
    B = b[:, None, :].expand(-1, len(off), -1).reshape(n, -1)
    # mode 8 (v0 > v1) as (A, B); mode 6 + {0, 255} as (B, A) (v0 ≤ v1)
    v0 = torch.cat([A, B], 1)
    v1 = torch.cat([B, A], 1)
    best_err = torch.full((n,), float("inf"))
    best = torch.zeros(n, 2, dtype=torch.long)
    chunk = 64
    for s in range(0, v0.shape[1], chunk):
        p0, p1 = v0[:, s:s + chunk], v1[:, s:s + chunk]
        pal = _rgtc_palette(p0, p1).float()  # [n, K, 8]
        d = (x[:, None, :, None] - pal[:, :, None, :]) ** 2  # [n, K, 16, 8]
        err = d.min(-1).values.sum(-1)
        e, k = err.min(1)
        better = e < best_err
        best_err = torch.where(better, e, best_err)
        pick = torch.stack([p0.gather(1, k[:, None])[:, 0], p1.gather(1, k[:, None])[:, 0]], 1)
        best = torch.where(better[:, None], pick, best)
    pal = _rgtc_palette(best[:, 0], best[:, 1]).float()
    idx = ((x[:, :, None] - pal[:, None, :]) ** 2).argmin(-1)
    out = torch.empty(n, 8, dtype=torch.uint8)
    out[:, 0] = best[:, 0].to(torch.uint8)
    out[:, 1] = best[:, 1].to(torch.uint8)
    out[:, 2:] = _pack_bits(idx, 3, 6)
    return out


def encode_bc5(image: torch.Tensor, *, radius: int = 4) -> torch.Tensor:
    """Compress a two-channel image ``[H, W, 2]`` in ``[0, 1]`` to BC5 (unsigned RGTC2):
    uint8 blocks ``[⌈H/4⌉, ⌈W/4⌉, 16]``. ``radius``: the endpoint search reaches this many
    8-bit steps beyond each block's range."""
    _check_image(image, 2, "image")
    px, bh, bw = _to_blocks(image.detach().float().cpu().clamp(0, 1) * 255.0)
    out = torch.cat([torch.cat([_rgtc_encode_channel(px[s:s + CHUNK, :, 0], radius),
                                _rgtc_encode_channel(px[s:s + CHUNK, :, 1], radius)], 1)
                     for s in range(0, px.shape[0], CHUNK)])
    return out.reshape(bh, bw, BC5_BYTES)


def encode_normals_bc5(normals: torch.Tensor, *, radius: int = 4) -> torch.Tensor:
    """Tangent-space unit normals ``[H, W, 3]`` (``+Z`` out of the surface) → BC5 blocks
    of ``x, y`` stored as ``0.5 n + 0.5``."""
    _check_image(normals, 3, "normals")
    return encode_bc5(0.5 * normals[..., :2] + 0.5, radius=radius)


def decode_normals_bc5(blocks: torch.Tensor, size: tuple[int, int] | None = None
                       ) -> torch.Tensor:
    """BC5 blocks → unit normals ``[H, W, 3]``: ``x, y = 2c − 1``,
    ``z = √max(0, 1 − x² − y²)``, renormalised (only changes texels with ``x² + y² > 1``)."""
    xy = 2.0 * decode_bc5(blocks, size) - 1.0
    z = (1.0 - (xy * xy).sum(-1, keepdim=True)).clamp_min(0.0).sqrt()
    n = torch.cat([xy, z], -1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
