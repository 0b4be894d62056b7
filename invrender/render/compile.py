"""The shading kernel compiled with Inductor, without waiting for the compiler.

``torch.compile`` fuses the per-sample shading (:func:`~invrender.render.core.shade_texels`)
into a few loops — about twice as fast per step on the CPU — but its first call compiles
for tens of seconds on a cold cache. :class:`BackgroundKernel` starts that compilation in
a thread on the first call's shapes and shades eagerly until it is done, then switches:
the first step starts at once and the compiled kernel takes over when ready. The step at
which it took over is recorded (:attr:`BackgroundKernel.compiled_from`); eager and
compiled kernels agree to floating-point rounding, so runs with the kernel are
reproducible to that precision, not bit for bit (a fit resumed after the switch compiles
before its first step, so it repeats the uninterrupted run's numerics from there).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import torch

from invrender.render.core import _shade_kernel

__all__ = ["compiled_kernel", "BackgroundKernel", "compile_plan"]

Kernel = Callable[..., torch.Tensor]


def compiled_kernel() -> Kernel | None:
    """The shading kernel compiled with Inductor (the first call compiles; a failing
    toolchain falls back to eager with a note), or None where torch.compile is
    unavailable."""
    try:
        compiled = torch.compile(_shade_kernel, dynamic=False)
    except Exception:  # no compiler back end on this platform
        return None
    state = {"fn": compiled}

    def call(*args):
        try:
            return state["fn"](*args)
        except Exception as e:  # a failing C++ toolchain surfaces at the first call
            if state["fn"] is _shade_kernel:
                raise
            print(f"[render] torch.compile failed ({type(e).__name__}); shading eagerly")
            state["fn"] = _shade_kernel
            return _shade_kernel(*args)

    return call


def compile_plan(cfg, setup_seconds: float, refining: bool, switched: bool,
                 native: bool = False) -> str:
    """``"compiled"``, or why a fit with ``FitConfig`` ``cfg`` does not compile
    (``metrics.json`` ``compile_plan``): the native kernel shades it (``native``), or a
    cold compile stalls about 20 s of a 2-core machine, so a budget with less than
    ``fit.compile_min_seconds`` left after the set-up is better spent on eager steps.
    ``switched``: a resumed fit that had switched (it compiles, to repeat the run's
    numerics)."""
    if native:
        return "native: the fused CPU shading kernel, nothing to compile"
    if not cfg.compile:
        return "eager: fit.compile is off"
    if refining:
        return "eager: the geometry is refined (the shapes change every step)"
    left = cfg.stop.time_budget_s - setup_seconds
    if cfg.stop.time_budget_s > 0 and not switched and left < cfg.compile_min_seconds:
        return (f"eager: {max(left, 0.0):.0f} s of the budget are left after the set-up, "
                f"under fit.compile_min_seconds ({cfg.compile_min_seconds:g})")
    return "compiled"


def _detached(x):
    if isinstance(x, torch.Tensor):
        y = x.detach().clone()
        return y.requires_grad_(x.requires_grad)
    return x


class BackgroundKernel:
    """A kernel that compiles in the background and shades eagerly meanwhile.

    Args:
        blocking: compile on the first call and wait (what a resumed fit does after the
            switch point, to repeat the run's numerics).
    """

    def __init__(self, blocking: bool = False):
        self._compiled = compiled_kernel()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._failed = self._compiled is None
        self._blocking = blocking
        self.calls = 0
        self.compiled_from: int | None = None  # the call that first used the compiled one

    @property
    def available(self) -> bool:
        return not self._failed

    def _warm(self, args: tuple) -> None:
        try:
            with torch.enable_grad():
                out = self._compiled(*args)
                if out.requires_grad:
                    out.sum().backward()
        except Exception:
            self._failed = True
        finally:
            self._ready.set()

    def close(self) -> None:
        """Wait for the background compilation to end. A process that exits while it
        runs can abort in the compiler's native threads ("terminate called without an
        active exception", exit status 134) after the fit's outputs are written."""
        if self._thread is not None:
            self._thread.join()

    def __call__(self, *args) -> torch.Tensor:
        self.calls += 1
        if self._failed:
            return _shade_kernel(*args)
        ready = self._ready.is_set()  # read before the start: the first call is eager
        if self._thread is None:
            self._thread = threading.Thread(target=self._warm,
                                            args=(tuple(_detached(a) for a in args),),
                                            daemon=True, name="invrender-compile")
            self._thread.start()
            if self._blocking:
                self._thread.join()
                ready = True
        if ready and not self._failed:
            if self.compiled_from is None:
                self.compiled_from = self.calls
            return self._compiled(*args)
        return _shade_kernel(*args)
