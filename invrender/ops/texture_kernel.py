"""A fused CPU kernel for :func:`invrender.ops.texture.sample`: level of detail, level
choice, every filter's taps on one or two mip levels, wrap modes and the blend in one
pass per lookup, forward and backward (the backward recomputes the taps instead of
saving them, so it keeps no per-tap tensors).

It is the C++ of ``texture_kernel.cpp`` (next to this file; also the taps of the fixed
lookups' operator, :func:`invrender.ops.texture.mip_operator`), built into one
extension with the shading core's ``shade_kernel.cpp`` (:mod:`invrender.render.native`)
the rasterizer's ``raster_kernel.cpp`` (:mod:`invrender.ops.raster`) and the fixed
sparse operators' ``sparse_kernel.cpp`` (:mod:`invrender.ops.texture_operators`),
compiled on first use with
``torch.utils.cpp_extension.load`` (OpenMP through ATen's ``parallel_for``;
``-march=native`` where the CPU's model and flags are known, else portable flags; the
first build takes about a minute). Builds are cached in torch's extension cache
(``$TORCH_EXTENSIONS_DIR``, else ``<torch cache>/torch_extensions/py3X_cpu``), each in a
folder named by a hash of what the binary depends on (source, flags, CPU where tuned,
torch, Python), so that a later process imports the finished build directly. Where no
compiler is available, the build fails or ``INVRENDER_TEXTURE_NATIVE=0`` is set,
:func:`available` returns False (with one warning), ``sample`` runs its pure-PyTorch
lookups, which compute the same function (tests hold both to the reference sampler and
to each other), and the shading and the rasterizer run their PyTorch paths.

Loading never waits on another process: a build runs in a private temporary folder
(torch's build lock lives there, so nobody else waits on it) that is renamed into place
once finished (an atomic rename; where another process got there first, its build is
kept). A process killed mid-build leaves only its own folder, which later processes
ignore and remove; processes starting while a build runs build too.

Speed: probes are processed in blocks of 16 — first each probe's level choice and tap
addresses, with a prefetch of every tap's cache line, then the arithmetic — so that the
cache misses of random access overlap; the forward skips the second level where its
blend weight is 0 (magnified samples).

What the kernel computes per probe ``p`` (the semantics of ``texture.py``'s docs):

- ``λ``: from ``uv_grad [P, 4]`` (``lod = "gl"``: ``½ log₂ max(P_x², P_y²)``;
  ``"area"``: ``½ log₂ |det J|``) plus ``lod_bias`` (a float or ``[P]``), or given
  per probe (``lam [P]``, the anisotropic probes); NaN reads as ``−∞``;
- the levels and the blend weight of ``mip`` (``"none"``: level 0; ``"nearest"``;
  ``"linear"``: ``d₁, d₂, f``);
- per level the separable taps of ``filter`` (1, 2 or 4 per axis) at the wrapped texel
  coordinates, ``"border"`` taps reading the border colour.

Gradients: the levels (scatter-add, atomic with more than one thread), ``uv`` (the
derivatives of the tap weights), ``λ``'s inputs through ``f`` (``uv_grad``, the bias or
the given ``lam``) and the border colour.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import shutil
import socket
import sys
import uuid
import warnings
from typing import Any

import torch

from invrender.io import pid_alive

FILTER_CODE = {"nearest": 0, "linear": 1, "cubic": 2, "bspline": 3}
MIP_CODE = {"none": 0, "nearest": 1, "linear": 2}
WRAP_CODE = {"repeat": 0, "mirror": 1, "clamp": 2, "border": 3}
LOD_CODE = {"gl": 1, "area": 2, "given": 3}  # 0: no λ (level 0 only)

_HERE = os.path.dirname(os.path.abspath(__file__))
# the texture sampler, the shading core (invrender.render.native), the rasterizer's
# coverage (invrender.ops.raster) and the fixed sparse operators: one extension
_SOURCES = tuple(os.path.join(_HERE, f)
                 for f in ("texture_kernel.cpp", "shade_kernel.cpp", "raster_kernel.cpp",
                           "sparse_kernel.cpp"))
_PREFIX = "invrender_texture_kernel"
_LIB_EXT = ".pyd" if os.name == "nt" else ".so"

_module: Any = None
_failed: str | None = None
_build_dir: str | None = None  # the folder of the loaded build


def _cpu_tag() -> str | None:
    """A short hash of this CPU's model and feature flags (None where unknown)."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "Features"))]
    except OSError:
        return None
    if not lines:
        return None
    return hashlib.sha1("".join(sorted(set(lines))).encode()).hexdigest()[:10]


def _cache_root() -> str:
    """The folder that holds the builds: ``$TORCH_EXTENSIONS_DIR``, else torch's default
    extension root with a folder per Python (``py311_cpu``, as torch names it)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        return root
    # torch.utils.cpp_extension.get_default_build_root()'s folder, without importing that
    # module (it imports setuptools: half a second of every start)
    from torch._appdirs import user_cache_dir

    py = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
    return os.path.join(os.path.realpath(user_cache_dir(appname="torch_extensions")),
                        f"{py}_cpu")


def _build_name(flags: list[str], cpu: str | None) -> str:
    """The extension's name (and its build folder's): a hash of the source, the flags,
    the CPU tag (for ``-march=native``), torch and Python, so that a change of any of
    them builds anew instead of loading a stale binary."""
    h = hashlib.sha1()
    for source in _SOURCES:
        with open(source, "rb") as f:
            h.update(f.read())
    for part in (*flags, cpu or "", torch.__version__, str(torch.version.git_version),
                 sys.version, sys.platform):
        h.update(b"\0" + part.encode())
    return f"{_PREFIX}_{h.hexdigest()[:16]}"


def _owner() -> str:
    """``host-pid`` of this process (the host name reduced to ``[A-Za-z0-9_]``), in the
    names of its private build folders."""
    host = re.sub(r"\W", "_", socket.gethostname(), flags=re.ASCII) or "host"
    return f"{host}-{os.getpid()}"


def _private_build_dir(root: str, name: str) -> str:
    """A new private folder under ``root`` to build ``name`` in (``.name.build-host-pid-*``;
    made as torch makes its build folders, with the umask's permissions)."""
    while True:
        path = os.path.join(root, f".{name}.build-{_owner()}-{uuid.uuid4().hex[:8]}")
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue


def _remove_stale_builds(root: str) -> None:
    """Remove the private build folders that processes of this host left when they were
    killed mid-build (their pid no longer runs)."""
    host = _owner().rsplit("-", 1)[0]
    pattern = re.compile(rf"\.{_PREFIX}_\w+\.build-{re.escape(host)}-(\d+)-.*")
    for entry in os.listdir(root):
        m = pattern.fullmatch(entry)
        if m and not pid_alive(int(m.group(1))):
            shutil.rmtree(os.path.join(root, entry), ignore_errors=True)


def _import(path: str, name: str) -> Any:
    """The extension module ``name`` of the finished build in ``path``."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(path, name + _LIB_EXT))
    if spec is None or spec.loader is None:
        raise ImportError(f"no extension module {name} in {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build(root: str, name: str, flags: list[str]) -> Any:
    """Compile the extension's sources (``_SOURCES``) as ``name`` in a private
    folder, import it, then move the folder to ``root/name`` (kept as it is where another
    process was first)."""
    from torch.utils.cpp_extension import load

    tmp = _private_build_dir(root, name)
    try:
        module = load(name=name, sources=list(_SOURCES), extra_cflags=flags,
                      extra_ldflags=["-fopenmp"], build_directory=tmp, verbose=False)
        try:
            os.rename(tmp, os.path.join(root, name))
        except OSError:  # root/name exists: another process's finished build
            pass
        return module
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing left after the rename


def _load() -> Any:
    """The compiled module, building it on first use; None where that is impossible."""
    global _module, _failed, _build_dir
    if _module is not None or _failed is not None:
        return _module
    if os.environ.get("INVRENDER_TEXTURE_NATIVE", "1") == "0":
        _failed = "disabled by INVRENDER_TEXTURE_NATIVE=0"
        return None
    base = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno"]
    tag = _cpu_tag()
    # tuned for this CPU where its features are known (the build is cached per CPU
    # type), else portable
    attempts = ([([*base, "-march=native"], tag)] if tag else []) + [(base, None)]
    try:
        root = _cache_root()
        os.makedirs(root, exist_ok=True)
        _remove_stale_builds(root)
        names = [(_build_name(flags, cpu), flags) for flags, cpu in attempts]
    except Exception as e:  # an unwritable cache, no source file: fall back
        _failed = f"{type(e).__name__}: {e}"
        names = []
    # a finished build first (of any attempt: no compiler run), else build in order
    for name, _ in names:
        path = os.path.join(root, name)
        if _module is None and os.path.isfile(os.path.join(path, name + _LIB_EXT)):
            try:
                _module, _build_dir, _failed = _import(path, name), path, None
            except Exception as e:  # a broken build: remove it, build anew below
                _failed = f"{type(e).__name__}: {e}"
                shutil.rmtree(path, ignore_errors=True)
    for name, flags in names:
        if _module is not None:
            break
        try:
            _module, _failed = _build(root, name, flags), None
            _build_dir = os.path.join(root, name)
        except Exception as e:  # no compiler, no ninja, a failed build: fall back
            _failed = f"{type(e).__name__}: {e}"
    if _module is None:
        warnings.warn(f"texture kernel unavailable, using the PyTorch lookups ({_failed})",
                      RuntimeWarning, stacklevel=3)
    return _module


def available() -> bool:
    """Whether the compiled kernel can be used (builds it on the first call)."""
    return _load() is not None


def native_module() -> Any:
    """The compiled extension (built on the first call), or None where it is unavailable:
    the texture sampler's functions and the shading core's
    (:mod:`invrender.render.native`)."""
    return _load()


def supports(levels: list[torch.Tensor], uv: torch.Tensor) -> bool:
    """Whether the kernel handles these inputs: CPU float32 / float64, ≤ 64 channels."""
    t = levels[0]
    return (t.device.type == "cpu" and uv.device.type == "cpu"
            and t.dtype in (torch.float32, torch.float64) and t.shape[-1] <= 64)


class KernelSample(torch.autograd.Function):
    """``[P, C]`` lookups of ``P`` probes through the kernel (see the module docs).

    Inputs: ``spec = (filter, mip, wrap, lod, per_batch, bias)`` codes, ``uv [P, 2]``,
    ``lod_in`` (``uv_grad [P, 4]``, ``lam [P]`` for ``lod="given"``, or empty), ``bias_t``
    (``[P]`` or empty), ``batch`` (``[P]`` int64 or empty; with ``per_batch > 0`` probe
    ``p`` reads batch ``p // per_batch``), ``border [C]``, then the levels
    ``[B, H_l, W_l, C]`` (contiguous). Only the inputs are saved: the backward recomputes
    every tap from them.
    """

    @staticmethod
    def forward(ctx: Any, spec: tuple[int, int, int, int, int, float], uv: torch.Tensor,
                lod_in: torch.Tensor, bias_t: torch.Tensor, batch: torch.Tensor,
                border: torch.Tensor, *levels: torch.Tensor) -> torch.Tensor:
        ctx.spec = spec
        ctx.save_for_backward(uv, lod_in, bias_t, batch, border, *levels)
        f, m, w, lod, per_batch, bias = spec
        return _module.sample_forward(list(levels), uv, lod_in, bias_t, batch, border,
                                      f, m, w, lod, per_batch, bias)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        uv, lod_in, bias_t, batch, border, *levels = ctx.saved_tensors
        f, m, w, lod, per_batch, bias = ctx.spec
        need = ctx.needs_input_grad
        need_tex = any(need[6:])
        need_lod = need[2] or need[3]
        res = _module.sample_backward(list(levels), uv, lod_in, bias_t, batch, border,
                                      grad_out, f, m, w, lod, per_batch, bias,
                                      need_tex, need[1], need_lod, need[5])
        g_uv, g_lod, g_lam, g_border, *g_levels = res
        g_lod_in = None
        g_bias = None
        if need[2]:
            g_lod_in = g_lam if lod == LOD_CODE["given"] else g_lod
        if need[3]:
            g_bias = g_lam
        if not need_tex:
            g_levels = [None] * len(levels)
        return (None, g_uv if need[1] else None, g_lod_in, g_bias, None,
                g_border if need[5] else None, *g_levels)


def _sample_kernel(levels: list[torch.Tensor], uv: torch.Tensor, lod_in: torch.Tensor | None,
                  bias: torch.Tensor | float, batch: torch.Tensor | None, per_batch: int,
                  border: torch.Tensor | None, *, filter: str, mip: str, wrap: str, lod: str
                  ) -> torch.Tensor:
    """``[P, C]``: the lookups of ``uv [P, 2]`` into ``levels`` (each ``[B, H_l, W_l, C]``)
    with ``lod_in`` = ``uv_grad [P, 4]`` (``lod`` ``"gl"`` / ``"area"``), ``λ [P]``
    (``lod="given"``) or None (level 0), ``bias`` a float or ``[P]`` (not with
    ``"given"``), ``batch [P]`` or None (then ``per_batch``: samples per batch item, 0
    for one), ``border [C]`` or None (zeros)."""
    dtype, dev = levels[0].dtype, levels[0].device
    C = levels[0].shape[-1]
    empty = torch.empty(0, dtype=dtype, device=dev)
    lod_code = LOD_CODE[lod] if lod_in is not None else 0
    bias_t = bias if isinstance(bias, torch.Tensor) else empty
    spec = (FILTER_CODE[filter], MIP_CODE[mip], WRAP_CODE[wrap], lod_code, int(per_batch),
            0.0 if isinstance(bias, torch.Tensor) else float(bias))
    border_t = border if border is not None else torch.zeros(C, dtype=dtype, device=dev)
    levels = [lv.contiguous() for lv in levels]
    return KernelSample.apply(
        spec, uv.contiguous(), lod_in.contiguous() if lod_in is not None else empty,
        bias_t.contiguous(), batch.contiguous() if batch is not None
        else torch.empty(0, dtype=torch.long, device=dev), border_t.contiguous(), *levels)


def box2x2(x: torch.Tensor) -> torch.Tensor | None:
    """The 2×2 mean of ``x [..., 2m, 2n, C]`` as ``[..., m, n, C]`` through the kernel
    (the PyTorch version's order of additions, so the same values); None where the kernel
    does not apply (then the caller computes it)."""
    if (x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64)
            or x.ndim < 3 or not available()):
        return None
    *lead, H, W, C = x.shape
    out = _module.box2x2(x.reshape(-1, H, W, C).contiguous())
    return out.reshape(*lead, H // 2, W // 2, C)
