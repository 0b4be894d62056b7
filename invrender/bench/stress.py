"""Numerical stress beyond the PyTorch BRDFs, the sections of ``invrender bench
stability`` after its model table; each counts NaN/Inf values (and gradients where the
code is differentiable), which must be 0:

- ``glsl_brdfs``: every viewer model's GLSL function at the same parameter sets and
  direction set as the PyTorch sweep (:func:`~invrender.bench.stability.param_sets`,
  :func:`~invrender.bench.stability.stress_directions`), one evaluation per fragment
  (``shaders/stress.frag.glsl``), float32;
- ``glsl_techniques``: every mapping technique drawn by the viewer with a relief half
  the quad's size, 256 layers and shadow samples, a hard self-shadow, shadow maps, and
  cameras at 89.9° and from below;
- ``soft_raster``: the soft rasterizer at extreme ``sigma`` / ``gamma`` and on
  degenerate triangles (zero area, repeated vertices, huge and tiny coordinates, one
  behind the camera), values and gradients with respect to the vertices;
- ``height_normals``: :func:`~invrender.mapping.height.normal_from_height` at height
  scales from 0 to 1e8, with its gradient;
- ``emitters``: the incident light of every light type at shading points on and inside
  the emitters (at a point light, on the rectangle and the disk, at the centres of the
  sphere and the volumes), with the gradient with respect to the point.

The GLSL sections need an OpenGL 3.3 context (EGL); without one they are reported as
skipped with the reason, never as passed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Section", "SECTIONS", "run_sections", "format_sections"]


@dataclass
class Section:
    """One section's outcome: evaluations, NaN/Inf count, largest finite magnitude,
    the first failing case, or why it was skipped."""

    name: str
    evaluations: int = 0
    nonfinite: int = 0
    max_value: float = 0.0
    worst: str = ""
    skipped: str = ""

    def add(self, values: torch.Tensor | np.ndarray, where: str) -> None:
        x = (torch.from_numpy(np.array(values, dtype=np.float64)) if isinstance(values, np.ndarray)
             else values.detach().double())
        bad = int((~torch.isfinite(x)).sum())
        if bad and not self.nonfinite:
            self.worst = where
        self.nonfinite += bad
        self.evaluations += x.numel()
        if x.numel():
            self.max_value = max(self.max_value, float(x.nan_to_num(0, 0, 0).abs().max()))


# ------------------------------------------------------------------------- GLSL BRDFs

def _glsl_program(ctx, spec):
    from invrender.viewer.glsl import assemble_shader, glsl_type

    decl = " ".join([f"uniform {glsl_type(p.channels)} u_p_{p.name};" for p in spec.params]
                    + [f"uniform float u_c_{c};" for c in spec.constants])
    args = ["n", "l", "v", *[f"u_p_{p.name}" for p in spec.params],
            *[f"u_c_{c}" for c in spec.constants]] + (["t"] if spec.needs_tangent else [])
    fs, _ = assemble_shader("stress.frag.glsl", model=spec.name, defines={
        "STRESS_UNIFORMS": decl, "STRESS_CALL": f"{spec.glsl.function}({', '.join(args)})"})
    vs = ("#version 330 core\nvoid main() { vec2 p = vec2(gl_VertexID & 1, gl_VertexID >> 1);"
          " gl_Position = vec4(4.0 * p - 1.0, 0.0, 1.0); }\n")
    return ctx.program(vertex_shader=vs, fragment_shader=fs)


def glsl_brdfs(ctx) -> Section:
    import moderngl

    from invrender.bench.stability import param_sets, stress_directions
    from invrender.viewer.glsl import viewer_models, viewer_spec
    from invrender.viewer.textures import upload_map

    sec = Section("glsl_brdfs")
    n, l, v = (x.float().numpy() for x in stress_directions())
    m = len(n)
    width = 64
    rows = (m + width - 1) // width

    def grid(x: np.ndarray) -> np.ndarray:
        out = np.zeros((rows * width, 3), np.float32)
        out[:m] = x
        return out.reshape(rows, width, 3)

    tangent = np.tile(np.array([1.0, 0.0, 0.0], np.float32), (m, 1))
    tangent[-1] = 0.0  # a zero-length tangent, as the PyTorch sweep
    textures = [upload_map(ctx, torch.from_numpy(grid(x))) for x in (n, l, v, tangent)]
    target = ctx.texture((width, rows), 4, dtype="f4")
    fbo = ctx.framebuffer([target])
    vao_progs = []
    try:
        for name in viewer_models():
            spec = viewer_spec(name)
            prog = _glsl_program(ctx, spec)
            vao = ctx.vertex_array(prog, [])
            vao_progs.append((vao, prog))
            for unit, sampler in enumerate(("u_n", "u_l", "u_v", "u_t")):
                textures[unit].use(location=unit)
                if sampler in prog:
                    prog[sampler].value = unit
            for params, consts in param_sets(spec):
                for p in spec.params:
                    key = f"u_p_{p.name}"
                    if key in prog:
                        x = float(params[p.name])
                        prog[key].value = (x, x, x) if p.channels == 3 else x
                for c, x in consts.items():
                    if f"u_c_{c}" in prog:
                        prog[f"u_c_{c}"].value = float(x)
                fbo.use()
                ctx.viewport = (0, 0, width, rows)
                ctx.enable_only(moderngl.NOTHING)
                vao.render(moderngl.TRIANGLES, vertices=3)
                out = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32)
                sec.add(out.reshape(rows * width, 4)[:m, :3],
                        f"{name} params={params} constants={consts}")
    finally:
        for vao, prog in vao_progs:
            vao.release()
            prog.release()
        for tex in (*textures, target):
            tex.release()
        fbo.release()
    return sec


# ------------------------------------------------------------------- GLSL techniques

def glsl_techniques(ctx) -> Section:
    import tempfile
    from pathlib import Path

    from invrender.export.package import export_package, load_package
    from invrender.mapping.height import normal_from_height
    from invrender.mapping.metric import affine_metric
    from invrender.mapping.techniques import TECHNIQUES
    from invrender.scene.camera import Camera, look_at
    from invrender.scene.lights import AmbientLight, PointLight
    from invrender.scene.mesh import make_quad
    from invrender.shading.models import Material
    from invrender.shading.settings import ReliefSettings, RenderSettings
    from invrender.viewer import Viewer

    sec = Section("glsl_techniques")
    res = 32
    u = (torch.arange(res) + 0.5) / res
    vv, uu = torch.meshgrid(u, u, indexing="ij")
    height = (0.5 + 0.5 * torch.sin(2 * math.pi * 3 * uu) * torch.cos(2 * math.pi * 2 * vv))
    height = height[..., None]
    mesh = make_quad(2.0)
    maps = {"albedo": torch.full((res, res, 3), 0.5), "roughness": torch.full((res, res, 1), 0.3),
            "height": height,
            "normal": normal_from_height(height, 1.0, affine_metric(mesh.uv_scale(), (res, res)))}
    relief = ReliefSettings(min_layers=256, max_layers=256, refine_steps=16, shadow_layers=256,
                            shadow_sharpness=1e6, texels_per_edge=0.5)
    settings = RenderSettings(supersample=1, ambient_samples=4, shadows="on", relief=relief)
    lights = [PointLight([0.5, 2.5, 1.5], [4.0, 4.0, 4.0]),
              PointLight([0.0, 1e-3, -3.0], [5.0, 5.0, 5.0]), AmbientLight([0.2, 0.2, 0.2])]

    def cam(deg: float, dist: float) -> Camera:
        a = math.radians(deg)
        return Camera.from_fov(look_at((0.0, dist * math.cos(a), dist * math.sin(a)),
                                       (0.0, 0.0, 0.0)), 24, 24, 40.0)

    cams = [cam(89.9, 3.0), cam(-120.0, 3.0), cam(30.0, 0.6), cam(0.0, 2.5)]
    with tempfile.TemporaryDirectory() as tmp:
        for scale in (1e-6, 1.0, 50.0):
            export_package(Path(tmp) / "pkg", mesh, maps, Material("lambert_ggx", {"k_s": 0.5}),
                           scale)
            pkg = load_package(Path(tmp) / "pkg")
            with Viewer(pkg, 24, 24, settings, ctx=ctx) as viewer:
                viewer.parallax_bias = 0.3 * scale
                viewer.shadow_map_size = 64
                for tech in TECHNIQUES:
                    for k, c in enumerate(cams):
                        sec.add(viewer.render_rgba(c, lights, tech),
                                f"{tech} height_scale={scale} camera {k}")
    return sec


# ----------------------------------------------------------------------- PyTorch side

def soft_raster() -> Section:
    from invrender.ops.soft_raster import soft_rasterize

    sec = Section("soft_raster")
    tri = torch.tensor([[0, 1, 2]])
    cases = {
        "regular": [[-0.5, -0.5, 0.5, 1.0], [0.5, -0.5, 0.5, 1.0], [0.0, 0.6, 0.5, 1.0]],
        "zero area": [[-0.5, -0.5, 0.5, 1.0], [0.0, 0.0, 0.5, 1.0], [0.5, 0.5, 0.5, 1.0]],
        "one point": [[0.1, 0.1, 0.5, 1.0]] * 3,
        "two equal": [[-0.5, -0.5, 0.5, 1.0], [-0.5, -0.5, 0.5, 1.0], [0.5, 0.5, 0.5, 1.0]],
        "huge": [[-1e6, -1e6, 0.5, 1.0], [1e6, -1e6, 0.5, 1.0], [0.0, 1e6, 0.5, 1.0]],
        "tiny": [[0.0, 0.0, 0.5, 1.0], [1e-9, 0.0, 0.5, 1.0], [0.0, 1e-9, 0.5, 1.0]],
        "behind": [[-0.5, -0.5, 0.5, 1.0], [0.5, -0.5, 0.5, 1.0], [0.0, 0.6, -2.0, -1.0]],
        "at w=0": [[-0.5, -0.5, 0.5, 1.0], [0.5, -0.5, 0.5, 1.0], [0.0, 0.6, 0.0, 0.0]],
        "far": [[-0.5, -0.5, 1e5, 1e5], [0.5, -0.5, 1e5, 1e5], [0.0, 0.6, 1e5, 1e5]],
    }
    for sigma in (1e-12, 1e-5, 1.0, 1e3):
        for gamma in (1e-12, 1e-4, 1e4):
            for label, verts in cases.items():
                pos = torch.tensor(verts, dtype=torch.float64, requires_grad=True)
                out = soft_rasterize(pos, tri, (8, 8), sigma=sigma, gamma=gamma)
                loss = out.alpha.sum() + (out.prob * out.depth).sum() + out.bg_weight.sum()
                grad = (torch.autograd.grad(loss, pos, allow_unused=True)[0]
                        if loss.requires_grad else None)  # nothing on screen: constant
                where = f"{label} sigma={sigma:g} gamma={gamma:g}"
                sec.add(torch.stack([out.alpha.flatten(), out.bg_weight.flatten()]), where)
                sec.add(out.prob, where)
                if grad is not None:
                    sec.add(grad, where + " (gradient)")
    return sec


def height_normals() -> Section:
    from invrender.mapping.height import normal_from_height
    from invrender.mapping.metric import affine_metric

    sec = Section("height_normals")
    g = torch.Generator().manual_seed(0)
    base = torch.rand(16, 16, 1, generator=g, dtype=torch.float64)
    heights = {"random": base, "flat": torch.zeros_like(base),
               "step": (base > 0.5).double(), "huge": base * 1e12}
    for scale in (0.0, 1e-12, 1e-3, 1.0, 1e4, 1e8):
        for size in ((2.0, 2.0), (1e-6, 1e-6), (1e6, 1e-6)):
            for label, h in heights.items():
                hh = h.clone().requires_grad_(True)
                n = normal_from_height(hh, scale, affine_metric(size, (16, 16)))
                (grad,) = torch.autograd.grad((n * torch.linspace(-1, 1, 3,
                                               dtype=n.dtype)).sum(), hh)
                where = f"{label} height_scale={scale:g} uv_scale={size}"
                sec.add(n, where)
                sec.add(grad, where + " (gradient)")
    return sec


def emitters() -> Section:
    from invrender.scene.lights import (
        BoxVolumeLight,
        DirectionalLight,
        DiskLight,
        PointLight,
        RectangleLight,
        SphereLight,
        SphereVolumeLight,
    )
    from invrender.shading.lights import incident

    sec = Section("emitters")
    lights = {
        "point": (PointLight([0.0, 1.0, 0.0], [1.0, 1.0, 1.0]), [[0.0, 1.0, 0.0]]),
        "point kc": (PointLight([0.0, 1.0, 0.0], [1.0, 1.0, 1.0], 0.0, 1.0, 0.0),
                     [[0.0, 1.0, 0.0]]),
        "directional": (DirectionalLight([0.0, -1.0, 0.0], [1.0, 1.0, 1.0]), [[0.0, 0.0, 0.0]]),
        "rectangle": (RectangleLight([0.0, 1.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.5],
                                     [1.0, 1.0, 1.0]),
                      [[0.0, 1.0, 0.0], [0.5, 1.0, 0.5], [0.2, 1.0, 0.0], [0.0, 1.0 + 1e-9, 0.0]]),
        "disk": (DiskLight([0.0, 1.0, 0.0], [0.0, -1.0, 0.0], 0.5, [1.0, 1.0, 1.0]),
                 [[0.0, 1.0, 0.0], [0.5, 1.0, 0.0], [0.1, 1.0, 0.1]]),
        "sphere": (SphereLight([0.0, 1.0, 0.0], 0.5, [1.0, 1.0, 1.0]),
                   [[0.0, 1.0, 0.0], [0.0, 1.5, 0.0], [0.2, 1.1, 0.0]]),
        "box_volume": (BoxVolumeLight([0.0, 1.0, 0.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0]),
                       [[0.0, 1.0, 0.0], [0.5, 1.5, 0.5], [0.5, 1.0, 0.0]]),
        "sphere_volume": (SphereVolumeLight([0.0, 1.0, 0.0], 0.5, [1.0, 1.0, 1.0]),
                          [[0.0, 1.0, 0.0], [0.0, 1.5, 0.0]]),
    }
    for name, (light, points) in lights.items():
        x = torch.tensor(points, dtype=torch.float64, requires_grad=True)
        inc = incident(light, x, samples=16)
        total = inc.radiance.sum() + (inc.direction * inc.radiance[..., :1]).sum()
        grad = (torch.autograd.grad(total, x, allow_unused=True)[0]
                if total.requires_grad else None)  # directional: independent of the point
        sec.add(inc.direction, f"{name} direction")
        sec.add(inc.radiance, f"{name} radiance")
        # an infinite distance (no end: directional light) is right; NaN is not
        sec.add(inc.distance.nan_to_num(nan=math.nan, posinf=0.0), f"{name} distance")
        if grad is not None:
            sec.add(grad, f"{name} gradient")
    return sec


GL_SECTIONS: dict[str, Callable] = {"glsl_brdfs": glsl_brdfs,
                                    "glsl_techniques": glsl_techniques}
TORCH_SECTIONS: dict[str, Callable[[], Section]] = {"soft_raster": soft_raster,
                                                    "height_normals": height_normals,
                                                    "emitters": emitters}
SECTIONS = (*GL_SECTIONS, *TORCH_SECTIONS)


def format_sections(sections: list[Section]) -> str:
    lines = [f"{'section':52s} {'max |value|':>11s} {'NaN/Inf':>8s} {'evals':>8s}"]
    for s in sections:
        if s.skipped:
            lines.append(f"{s.name:52s} skipped: {s.skipped}")
            continue
        lines.append(f"{s.name:52s} {s.max_value:11.3e} {s.nonfinite:8d} {s.evaluations:8d}")
        if s.nonfinite:
            lines.append(f"    first failure: {s.worst}")
    return "\n".join(lines)


def run_sections(names: tuple[str, ...] = SECTIONS, ctx=None) -> list[Section]:
    """The named sections; the GLSL ones in ``ctx`` (None: a new EGL context, or
    skipped with the reason where none can be made)."""
    out = [TORCH_SECTIONS[n]() for n in names if n in TORCH_SECTIONS]
    gl = [n for n in names if n in GL_SECTIONS]
    if not gl:
        return out
    own = ctx is None
    if own:
        try:
            from invrender.errors import first_line
            from invrender.viewer.glsl import create_gl_context

            ctx = create_gl_context("egl")
        except Exception as e:  # no EGL / no driver: say so
            why = first_line(e, 160)
            return out + [Section(n, skipped=f"no OpenGL 3.3 context ({why})") for n in gl]
    try:
        out += [GL_SECTIONS[n](ctx) for n in gl]
    finally:
        if own:
            ctx.release()
    return out
