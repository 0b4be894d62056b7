"""Shared OpenGL context for the GL tests (created once per session, or a skip that
says why), and an X display for the window test (Xvfb where none exists).

GL tests take the ``gl_ctx`` fixture of ``tests/conftest.py`` (built on
:func:`require_gl_context`) and are marked ``@pytest.mark.gl``; the window test takes
``x_display`` (built on :class:`Xvfb`).
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.ops.metrics import psnr


@functools.cache
def gl_context_or_reason():
    """``(ctx, None)`` with a moderngl EGL context, or ``(None, reason)``; tried once."""
    try:
        from invrender.viewer import create_gl_context

        return create_gl_context("egl"), None
    except Exception as e:  # no moderngl, no EGL, or OpenGL < 3.3
        first = str(e).splitlines()[0] if str(e) else repr(e)
        return None, f"no OpenGL 3.3 context through EGL: {first}"


def require_gl_context():
    """The shared moderngl context; skips the calling test where there is none."""
    ctx, reason = gl_context_or_reason()
    if ctx is None:
        pytest.skip(reason)
    return ctx


def psnr_peak(got: np.ndarray, want: np.ndarray) -> float:
    """PSNR in dB with the reference's peak as the signal (no clipping), by
    :func:`invrender.ops.metrics.psnr`."""
    a = torch.as_tensor(np.asarray(got, np.float64))
    b = torch.as_tensor(np.asarray(want, np.float64))
    return psnr(a, b, peak=float(b.abs().max()), clip=False)


# --------------------------------------------------------------------------- X display


# where X servers put their lock files and sockets (an X11 convention, not TMPDIR)
_X_TMP = Path("/tmp")
_X_SOCKETS = _X_TMP / ".X11-unix"


def _free_display_number(start: int = 99, stop: int = 400) -> int:
    """A display number with neither a lock file nor a socket."""
    for n in range(start, stop):
        if not (_X_TMP / f".X{n}-lock").exists() and not (_X_SOCKETS / f"X{n}").exists():
            return n
    raise RuntimeError(f"no free X display number in :{start}..:{stop - 1}")


class Xvfb:
    """A virtual X server ``Xvfb :N -screen 0 1024x768x24``, stopped by :meth:`stop`.

    Raises:
        RuntimeError: it did not come up (its stderr in the message).
    """

    def __init__(self, binary: str, timeout: float = 20.0) -> None:
        error = ""
        for _ in range(5):  # another process may take the number first: try the next
            self.number = _free_display_number()
            self.log = tempfile.TemporaryFile()
            self.proc = subprocess.Popen(
                [binary, f":{self.number}", "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                stdout=subprocess.DEVNULL, stderr=self.log)
            if self._wait(timeout):
                return
            error = self._stderr()
            self.stop()
        raise RuntimeError(f"Xvfb did not start: {error}")

    @property
    def display(self) -> str:
        return f":{self.number}"

    def _wait(self, timeout: float) -> bool:
        """True once the server's socket exists (False if it exits first)."""
        socket = _X_SOCKETS / f"X{self.number}"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            if socket.exists():
                return True
            time.sleep(0.05)
        return False

    def _stderr(self) -> str:
        self.log.seek(0)
        text = self.log.read().decode(errors="replace").strip()
        return text.splitlines()[-1] if text else "(no output)"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


def x_display_or_skip(monkeypatch: pytest.MonkeyPatch):
    """Generator behind the ``x_display`` fixture: the existing display, or an Xvfb
    started for the test (``DISPLAY`` set while it runs, the server stopped after);
    skips when neither a display nor the ``Xvfb`` binary exists."""
    existing = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if existing:
        yield existing
        return
    binary = shutil.which("Xvfb")
    if binary is None:
        pytest.skip("no display (DISPLAY/WAYLAND_DISPLAY unset) and no Xvfb binary to "
                    "start one (Debian: apt-get install xvfb; scripts/setup.sh does it as "
                    "root)")
    server = Xvfb(binary)
    monkeypatch.setenv("DISPLAY", server.display)
    try:
        yield server.display
    finally:
        server.stop()
