"""``ops.texture_kernel``: the fused CPU kernel against ``sample``'s PyTorch lookups on
larger inputs than the reference can take (every filter, mip and wrap mode; 1, 4 and 5
channels; batched; per-sample LOD bias; anisotropic probes; float32 and float64; one
and two threads), the fallback where the kernel does not build, and loading that never
waits on a process killed mid-build."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from invrender.ops import texture, texture_kernel
from invrender.ops.texture import FILTERS, MIPS, WRAPS, build_mips, sample

pytestmark = pytest.mark.skipif(not texture_kernel.available(),
                                reason="texture kernel unavailable")


def _inputs(B: int, n: int, H: int, W: int, C: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lead = (B, n) if B else (n,)
    tex = torch.rand(*((B,) if B else ()), H, W, C, generator=g, dtype=dtype)
    uv = -0.6 + 2.2 * torch.rand(*lead, 2, generator=g, dtype=dtype)
    rho = torch.exp2(-2 + 7 * torch.rand(*lead, 1, generator=g, dtype=dtype))
    jac = torch.randn(*lead, 4, generator=g, dtype=dtype)
    jac = jac / jac.norm(dim=-1, keepdim=True) * math.sqrt(2)
    uv_grad = jac * rho / torch.tensor([W, H, W, H], dtype=dtype)
    bias = 0.5 * torch.randn(*lead, generator=g, dtype=dtype)
    border = torch.rand(C, generator=g, dtype=dtype)
    return tex, uv, uv_grad, bias, border


def _both(monkeypatch, fn):
    """``(kernel result, PyTorch result)`` of ``fn()`` (each a tuple of tensors)."""
    assert texture._USE_KERNEL
    a = fn()
    monkeypatch.setattr(texture, "_USE_KERNEL", False)
    b = fn()
    monkeypatch.setattr(texture, "_USE_KERNEL", True)
    return a, b


def _run(tex, uv, uv_grad, bias, border, cot_seed, **kw):
    ins = [t.clone().requires_grad_(True) for t in (tex, uv, uv_grad, bias, border)]
    out = sample(build_mips(ins[0]), ins[1], ins[2], lod_bias=ins[3], border=ins[4], **kw)
    cot = torch.randn(out.shape, generator=torch.Generator().manual_seed(cot_seed),
                      dtype=out.dtype)
    grads = torch.autograd.grad(out, ins, cot, allow_unused=True)
    return (out, *grads)


def _assert_close(a, b, atol):
    for name, x, y in zip(("out", "tex", "uv", "uv_grad", "bias", "border"), a, b,
                          strict=True):
        if x is None or y is None:
            z = x if x is not None else y
            assert z is None or torch.all(z.abs() <= atol), name
            continue
        assert torch.allclose(x, y, rtol=0, atol=atol), (name, (x - y).abs().max())


@pytest.mark.parametrize("filter,mip,wrap", list(itertools.product(FILTERS, MIPS, WRAPS)))
@pytest.mark.parametrize("C", [4, 5])
def test_kernel_matches_pytorch_lookups(monkeypatch, filter, mip, wrap, C):
    tex, uv, uv_grad, bias, border = _inputs(2, 300, 37, 22, C, 1)
    for aniso, lod in ((1, "gl"), (4, "area")):
        a, b = _both(monkeypatch, lambda aniso=aniso, lod=lod: _run(
            tex, uv, uv_grad, bias, border, 2, filter=filter, mip=mip, wrap=wrap,
            max_anisotropy=aniso, lod=lod))
        _assert_close(a, b, 1e-9)


@pytest.mark.parametrize("filter,wrap", [("linear", "repeat"), ("cubic", "border"),
                                         ("nearest", "mirror"), ("linear", "clamp")])
def test_kernel_float32_one_channel_and_two_threads(monkeypatch, filter, wrap):
    """float32 (C = 1) and the atomic scatter of the backward with two threads."""
    tex, uv, uv_grad, bias, border = _inputs(0, 6000, 64, 48, 1, 3, torch.float32)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            a, b = _both(monkeypatch, lambda: _run(tex, uv, uv_grad, bias, border, 4,
                                                   filter=filter, mip="linear", wrap=wrap))
            # float32: texel coordinates to ~1e-5 texel; a λ may round across an
            # integer, so compare the bulk
            for x, y in zip(a, b, strict=True):
                if x is None or y is None:
                    continue
                err = (x - y).abs()
                scale = y.abs().max().clamp_min(1.0)
                assert (err > 1e-3 * scale).float().mean() < 1e-3
    finally:
        torch.set_num_threads(threads)


def test_pyramid_box_filter_is_the_pytorch_one(monkeypatch):
    tex = torch.rand(2, 64, 32, 3, dtype=torch.float64)
    a, b = _both(monkeypatch, lambda: tuple(build_mips(tex)))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_fallback_where_the_kernel_does_not_build(monkeypatch):
    """With no kernel (no compiler, a failed build) ``sample`` gives the same values
    through the PyTorch lookups."""
    tex, uv, uv_grad, bias, border = _inputs(0, 200, 16, 12, 3, 5)
    want = sample(tex, uv, uv_grad, mip="linear", wrap="repeat")
    monkeypatch.setattr(texture_kernel, "_module", None)
    monkeypatch.setattr(texture_kernel, "_failed", "no compiler")
    assert not texture_kernel.available()
    got = sample(tex, uv, uv_grad, mip="linear", wrap="repeat")
    assert torch.allclose(got, want, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- loading

_REPO = Path(__file__).resolve().parents[1]
_AVAILABLE = "from invrender.ops import texture_kernel as k; print(k.available())"
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc")


def _env(root: Path, **extra: str) -> dict[str, str]:
    """This environment with the kernel cache in ``root``."""
    env = {k: v for k, v in os.environ.items() if k != "INVRENDER_TEXTURE_NATIVE"}
    env.update(TORCH_EXTENSIONS_DIR=str(root), **extra)
    return env


def _start(root: Path, sources: tuple[Path, ...] = (), **extra: str) -> subprocess.Popen:
    """A fresh process calling ``texture_kernel.available()``, in a session of its own
    (building ``sources`` in place of the extension's own where given)."""
    code = _AVAILABLE
    if sources:
        code = (f"from invrender.ops import texture_kernel as k; "
                f"k._SOURCES = {tuple(str(p) for p in sources)!r}; print(k.available())")
    return subprocess.Popen([sys.executable, "-c", code], cwd=_REPO,
                            env=_env(root, **extra), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _session(sid: int) -> list[int]:
    """The live (not zombie) processes of session ``sid``."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(d))
    return pids


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` and everything it started (ninja puts compilers in process groups
    of their own, but they stay in ``proc``'s session)."""
    for _ in range(100):
        pids = _session(proc.pid)
        if not pids:
            break
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.05)
    proc.wait()


def _locks(root: Path) -> list[Path]:
    return list(root.rglob("lock"))


def _wait_for_lock(proc: subprocess.Popen, root: Path, timeout: float) -> None:
    """Until ``proc`` holds a build lock under ``root`` (it started a build)."""
    t0 = time.monotonic()
    while not _locks(root):
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"the building process exited before taking the lock: {err[-2000:]}")
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"no build lock under {root} after {timeout} s")
        time.sleep(0.1)


def _available_within(root: Path, timeout: float, sources: tuple[Path, ...] = ()) -> str:
    """``texture_kernel.available()`` of a fresh process, which must return in time."""
    proc = _start(root, sources)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill(proc)
        pytest.fail(f"texture_kernel.available() did not return within {timeout} s")
    assert proc.returncode == 0, err
    return out.strip()


@needs_proc
def test_a_process_killed_holding_the_build_lock_blocks_no_later_one(tmp_path):
    """A process SIGKILLed mid-build, holding the build lock (its compiler here a stub
    that never returns), must not block later processes: with a finished build in the
    cache a fresh one loads it within seconds (torch's own loader waits on a stale lock
    forever, finished build or not) and removes the dead process's build folder."""
    if texture_kernel._build_dir is None:
        pytest.skip("the kernel was not loaded from a build folder")
    root = tmp_path / "extensions"
    root.mkdir()
    stub = tmp_path / "stub-c++"
    stub.write_text("#!/bin/sh\nexec sleep 600\n")
    stub.chmod(0o755)
    builder = _start(root, CXX=str(stub))
    try:
        _wait_for_lock(builder, root, 60)
    finally:
        _kill(builder)
    assert _locks(root), "the killed build should leave its lock behind"
    build = Path(texture_kernel._build_dir)
    shutil.copytree(build, root / build.name)  # the build of the same source and flags
    assert _available_within(root, 30) == "True"
    assert not _locks(root)
    assert sorted(p.name for p in root.iterdir()) == [build.name]


# the smallest extension whose compile still takes seconds (torch's headers), so that a
# process can be killed in the middle of it
_PROBE_SOURCE = """#include <torch/extension.h>

torch::Tensor twice(const torch::Tensor& x) { return x * 2; }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("twice", &twice); }
"""


@needs_proc
@pytest.mark.slow
def test_a_build_killed_mid_compile_is_redone_by_the_next_process(tmp_path):
    """The same with the real compiler, ninja and torch's loader and an empty cache: a
    process SIGKILLed while it compiles leaves no finished build; the next process builds
    the extension itself instead of waiting on the dead one, and the one after loads it
    in seconds. The extension built is a one-function probe (its compile is mostly
    torch's headers, ~20 s) in place of the kernel's own sources (~100 s on two cores,
    and built by the set-up already); the loader's path is the same."""
    root = tmp_path / "extensions"
    root.mkdir()
    probe = tmp_path / "probe.cpp"
    probe.write_text(_PROBE_SOURCE)
    builder = _start(root, (probe,))
    try:
        _wait_for_lock(builder, root, 60)
        time.sleep(3)  # into the compile
        assert builder.poll() is None, "the probe's build finished before it was killed"
    finally:
        _kill(builder)
    assert all(p.name.startswith(".") for p in root.iterdir())  # nothing finished
    assert _available_within(root, 600, (probe,)) == "True"
    assert _available_within(root, 30, (probe,)) == "True"
    assert not _locks(root)
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == []
    finished = [p for p in root.iterdir() if not p.name.startswith(".")]
    assert len(finished) == 1 and finished[0].name.startswith("invrender_texture_kernel_")


def test_the_build_cache_is_torchs_extension_folder(monkeypatch):
    """The builds live where ``torch.utils.cpp_extension`` puts extensions (found without
    importing it), or in ``$TORCH_EXTENSIONS_DIR``."""
    from torch.utils.cpp_extension import get_default_build_root

    monkeypatch.delenv("TORCH_EXTENSIONS_DIR", raising=False)
    root = texture_kernel._cache_root()
    assert os.path.dirname(root) == get_default_build_root()
    assert os.path.basename(root).startswith(f"py{sys.version_info.major}")
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", "/some/where")
    assert texture_kernel._cache_root() == "/some/where"
