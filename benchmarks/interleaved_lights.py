"""The pixel error of the interleaved light samples (``RenderSettings.interleaved_lights``):
a 2×2 quad at 2 × 2 sub-pixel samples under each area, volume and ambient light,
rendered with all samples at every point, with them dealt out over the sub-pixel
samples (a quarter per point), and with a quarter of them at every point, each against
a dense reference.

    python benchmarks/interleaved_lights.py [--res 32]

Prints the mean relative pixel error (over the lit pixels) of each against the
reference: 1024 samples per area and volume light, 16384 for the ambient environment.
"""

from __future__ import annotations

import argparse

import torch

from invrender.render.image import render
from invrender.scene import lights as L
from invrender.scene.camera import Camera, look_at
from invrender.scene.mesh import make_quad
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings

LIGHTS = {
    "rectangle": L.RectangleLight([0.0, 2.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.3],
                                  [2.0, 2.0, 2.0]),
    "disk": L.DiskLight([0.0, 2.0, 0.0], [0.0, -1.0, 0.0], 0.4, [1.0, 1.0, 1.0]),
    "sphere": L.SphereLight([0.0, 2.0, 0.0], 0.3, [3.0, 2.0, 1.0]),
    "box volume": L.BoxVolumeLight([0.0, 2.0, 0.0], [0.2, 0.3, 0.4], [1.0, 1.0, 1.0]),
    "sphere volume": L.SphereVolumeLight([0.0, 2.0, 0.0], 0.5, [1.0, 0.5, 0.25]),
    "ambient": L.AmbientLight([0.5, 0.5, 0.5]),
}


def _error(img: torch.Tensor, ref: torch.Tensor) -> float:
    """Mean relative pixel error over the lit pixels of ``ref`` ``[H, W, 3]``."""
    lit = ref.sum(-1) > 1e-3 * float(ref.sum(-1).max())
    return float(((img - ref).norm(dim=-1)[lit] / ref.norm(dim=-1)[lit]).mean())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=32, help="image size in pixels")
    args = ap.parse_args(argv)
    quad = make_quad(2.0)
    cam = Camera.from_fov(look_at([0.0, 3.0, 0.01], [0.0, 0.0, 0.0]), args.res, args.res, 30.0)
    material = Material.of(DEFAULT_MODEL, k_s=0.3)
    print("| light | samples | all at every point | dealt out (the default) | a quarter at "
          "every point |")
    print("|---|---|---|---|---|")
    for name, light in LIGHTS.items():
        ambient = isinstance(light, L.AmbientLight)
        params = {"albedo": torch.tensor([0.6, 0.5, 0.4]),
                  "roughness": torch.tensor([0.2 if ambient else 0.4])}
        field = "ambient_samples" if ambient else "light_samples"
        n, dense = (256, 16384) if ambient else (16, 1024)
        images = {}
        for key, samples, dealt in (("ref", dense, False), ("all", n, False),
                                    ("dealt", n, True), ("quarter", n // 4, False)):
            settings = RenderSettings(interleaved_lights=dealt, **{field: samples})
            images[key] = render(quad, cam, [light], material, params, settings)[..., :3]
        ref = images["ref"]
        print(f"| {name} | {n} | " + " | ".join(
            f"{100 * _error(images[k], ref):.2f} %" for k in ("all", "dealt", "quarter")) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
