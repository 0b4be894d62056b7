"""``ops.compress``: BC1 / BC5 block layout, decoding rules on hand-made blocks, encoder
quality, normal reconstruction and input checks (no GL; ``test_compress_gl.py``
compares the decoders with OpenGL's)."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.ops.compress import (
    decode_bc1,
    decode_bc5,
    decode_normals_bc5,
    encode_bc1,
    encode_bc5,
    encode_normals_bc5,
)
from invrender.ops.metrics import angular_error_deg, psnr


def bc1_block(c0: int, c1: int, idx: list[int]) -> torch.Tensor:
    word = sum(k << (2 * n) for n, k in enumerate(idx))
    raw = [c0 & 0xFF, c0 >> 8, c1 & 0xFF, c1 >> 8] + [(word >> (8 * b)) & 0xFF
                                                      for b in range(4)]
    return torch.tensor(raw, dtype=torch.uint8).view(1, 1, 8)


def rgtc_block(v0: int, v1: int, idx: list[int]) -> list[int]:
    word = sum(k << (3 * n) for n, k in enumerate(idx))
    return [v0, v1] + [(word >> (8 * b)) & 0xFF for b in range(6)]


def smooth_image(h: int, w: int, c: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    y = torch.linspace(0, 1, h)[:, None, None]
    x = torch.linspace(0, 1, w)[None, :, None]
    f = torch.rand(1, 1, c, generator=g) * 3
    p = torch.rand(1, 1, c, generator=g) * 6
    return 0.5 + 0.4 * torch.sin(2 * math.pi * (f * x + 0.7 * f * y) + p)


def test_bc1_decoding_rules_and_texel_order():
    # c0 = pure red (31, 0, 0) > c1 = blue (0, 0, 31): 4-colour block
    red, blue = 31 << 11, 31
    idx = [n % 4 for n in range(16)]
    img = decode_bc1(bc1_block(red, blue, idx), as_uint8=True)
    assert img.shape == (4, 4, 3)
    pal = torch.tensor([[255, 0, 0], [0, 0, 255], [170, 0, 84], [85, 0, 169]])
    # row j, column i holds index 4j + i; Mesa's 8-bit lerp: 255·(1 − 85/256)…
    for n in range(16):
        assert img[n // 4, n % 4].tolist() == pal[idx[n]].tolist(), n
    # c0 ≤ c1: 3-colour block, midpoint rounds up, index 3 is black / transparent
    img3 = decode_bc1(bc1_block(blue, red, [2, 3] + [0] * 14), alpha=True, as_uint8=True)
    assert img3[0, 0].tolist() == [128, 0, 128, 255]
    assert img3[0, 1].tolist() == [0, 0, 0, 0]
    assert img3[0, 2].tolist() == [0, 0, 255, 255]
    # bit replication of the 565 endpoints: 0b10000 → 0b10000100 = 132
    grey = (16 << 11) | (32 << 5) | 16
    assert decode_bc1(bc1_block(grey, 0, [0] * 16), as_uint8=True)[0, 0].tolist() == [
        132, 130, 132]
    assert decode_bc1(bc1_block(red, blue, [0] * 16)).dtype == torch.float32


def test_bc5_decoding_rules():
    idx = list(range(8)) * 2
    red = rgtc_block(200, 60, idx)  # 8-value mode
    green = rgtc_block(60, 200, idx)  # 6-value mode + 0 and 255
    blocks = torch.tensor(red + green, dtype=torch.uint8).view(1, 1, 16)
    img = decode_bc5(blocks, as_uint8=True).long()
    r = img[..., 0].reshape(-1)[:8].tolist()
    g = img[..., 1].reshape(-1)[:8].tolist()
    assert r[:2] == [200, 60] and g[:2] == [60, 200] and g[6:] == [0, 255]
    for k in range(2, 8):  # ≈ ((8 − k)·200 + (k − 1)·60) / 7, within one step
        assert abs(r[k] - ((8 - k) * 200 + (k - 1) * 60) / 7) < 1.0
    for k in range(2, 6):
        assert abs(g[k] - ((6 - k) * 60 + (k - 1) * 200) / 5) <= 1.0
    assert r[2:] == sorted(r[2:], reverse=True)  # 200 → 60 in index order


@pytest.mark.parametrize("size", [(16, 16), (13, 6), (5, 9)])
def test_roundtrip_shapes_and_orientation(size):
    H, W = size
    img = smooth_image(H, W, 3, 1)
    img[:4, :4] = torch.tensor([1.0, 0.0, 0.0])  # a marker in the top-left block
    blocks = encode_bc1(img)
    assert blocks.shape == (-(-H // 4), -(-W // 4), 8) and blocks.dtype == torch.uint8
    out = decode_bc1(blocks, (H, W))
    assert out.shape == (H, W, 3)
    assert out[0, 0, 0] > 0.6 and out[0, 0, 1] < 0.4
    two = encode_bc5(img[..., :2])
    assert two.shape == (-(-H // 4), -(-W // 4), 16)
    assert decode_bc5(two, (H, W)).shape == (H, W, 2)


@pytest.fixture(scope="module")
def demo_maps():
    from invrender.data.procedural import procedural_maps
    from invrender.mapping.height import normal_rule
    from invrender.mapping.metric import affine_metric

    return procedural_maps(64, normal_rule(0.02, affine_metric((2.0, 2.0), (64, 64))), seed=0)


def test_bc1_encoder_quality(demo_maps):
    """The demo's albedo: high PSNR; flat blocks within the 565 grid; the refinement and
    the endpoint search improve on principal-axis endpoints alone."""
    img = demo_maps.albedo.float()
    base = psnr(decode_bc1(encode_bc1(img, iterations=0, search_rounds=0)), img)
    full = psnr(decode_bc1(encode_bc1(img)), img)
    assert full > 40.0 and full >= base + 0.5, (base, full)
    flat = torch.full((8, 8, 3), 0.3)
    flat[..., 1] = 0.62
    err = (decode_bc1(encode_bc1(flat)) - flat).abs().max()
    assert err < 4.5 / 255  # half a 5-bit step is 4.1/255
    # the encoder never produces a 3-colour block's black for a bright block
    bright = torch.full((4, 4, 3), 0.8)
    assert decode_bc1(encode_bc1(bright)).min() > 0.7


def test_bc5_encoder_quality_and_normals(demo_maps):
    img = smooth_image(32, 32, 2, 3)
    out = decode_bc5(encode_bc5(img))
    assert (out - img).abs().max() < 3.0 / 255
    assert psnr(out, img) > 50.0
    n = demo_maps.normal.float()  # unit tangent-space normals (bricks with bevels)
    dec = decode_normals_bc5(encode_normals_bc5(n))
    assert torch.allclose(dec.norm(dim=-1), torch.ones(n.shape[:2]), atol=1e-5)
    err = angular_error_deg(dec, n)
    assert err.mean() < 0.6 and err.max() < 4.0, (err.mean(), err.max())


def test_normal_reconstruction_clamps_outside_the_disk():
    # x = y = 1 (both channels 255): x² + y² > 1 → z = 0, renormalised in the xy plane
    blk = rgtc_block(255, 255, [0] * 16)
    blocks = torch.tensor(blk + blk, dtype=torch.uint8).view(1, 1, 16)
    n = decode_normals_bc5(blocks)
    assert torch.allclose(n[0, 0], torch.tensor([2 ** -0.5, 2 ** -0.5, 0.0]), atol=1e-6)


def test_metrics():
    a = torch.zeros(4, 4, 3)
    assert psnr(a, a) == float("inf")
    assert psnr(a + 0.1, a, clip=False) == pytest.approx(20.0)
    z = torch.tensor([[0.0, 0.0, 1.0]])
    x = torch.tensor([[1.0, 0.0, 1.0]])
    assert angular_error_deg(x, z).item() == pytest.approx(45.0)


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="image"):
        encode_bc1(torch.rand(8, 8, 4))
    with pytest.raises(ValueError, match="image"):
        encode_bc5(torch.rand(8, 8))
    with pytest.raises(ValueError, match="normals"):
        encode_normals_bc5(torch.rand(8, 8, 2))
    with pytest.raises(ValueError, match="BC1"):
        decode_bc1(torch.zeros(2, 2, 8))  # float, not uint8
    with pytest.raises(ValueError, match="BC5"):
        decode_bc5(torch.zeros(2, 2, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="size"):
        decode_bc1(torch.zeros(2, 2, 8, dtype=torch.uint8), (9, 8))
    with pytest.raises(ValueError, match="shapes"):
        psnr(torch.zeros(2), torch.zeros(3))
