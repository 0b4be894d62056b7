#!/usr/bin/env bash
# Set up a fresh machine for invrender: virtual env in .venv, torch first,
# then the package with its dependencies, then a usable Dr.Jit LLVM back end.
# Idempotent: a second run only checks what the first one did.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
TORCH_VERSION=${TORCH_VERSION:-2.13.0}
STAMP="$VENV/.invrender-setup"

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi
PY="$VENV/bin/python"

# The texture sampler's C++ kernel is compiled on first use and cached (about a
# minute the first time); build it here so that no test or demo stage pays for it.
# Without a compiler the PyTorch lookups are used (same results, slower).
build_kernel() {
  "$PY" -c "from invrender.ops import texture_kernel as k; print('[setup] texture kernel:', 'built' if k.available() else 'unavailable, using the PyTorch lookups')" 2>/dev/null || true
}

# The stamp records the hash of the inputs of the last successful set-up.
want=$(cat pyproject.toml scripts/setup.sh | sha1sum | cut -d' ' -f1)
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ]; then
  echo "[setup] $VENV is up to date"
  build_kernel
  exit 0
fi

"$PY" -m pip install -q --upgrade pip >/dev/null
# torch before anything that depends on it: a pre-installed torch is kept,
# otherwise the pinned release (a CPU build where one lies on local disk).
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] installing torch==$TORCH_VERSION"
  "$PY" -m pip install -q "torch==$TORCH_VERSION"
fi
echo "[setup] installing invrender and its dependencies"
"$PY" -m pip install -q -e ".[test]"

# Dr.Jit's LLVM back end needs libLLVM >= 16; with an older one it aborts the
# process, so probe it in a subprocess.
probe() { "$PY" -m invrender.data.mitsuba_variant --probe >/dev/null 2>&1; }
if ! probe; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "[setup] Dr.Jit's LLVM back end is not usable: installing libllvm19 with apt"
    (apt-get install -y -q libllvm19 >/dev/null 2>&1) || \
      (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libllvm19 >/dev/null 2>&1) || \
      echo "[setup] warning: could not install libllvm19; Mitsuba falls back to scalar_rgb"
  else
    echo "[setup] warning: Dr.Jit's LLVM back end is not usable and apt is not available as root;"
    echo "[setup]          install libLLVM >= 16 for speed; Mitsuba falls back to scalar_rgb"
  fi
fi

# The viewer's window needs GLFW (a dependency in pyproject.toml; checked here), and the
# window test a display: where none exists it starts Xvfb (Debian's xvfb).
"$PY" -c "import glfw" >/dev/null 2>&1 || "$PY" -m pip install -q glfw || \
  echo "[setup] warning: could not install glfw; the interactive viewer is unavailable"
if ! command -v Xvfb >/dev/null 2>&1; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "[setup] installing xvfb with apt (a virtual display for the window test)"
    (apt-get install -y -q xvfb >/dev/null 2>&1) || \
      (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q xvfb >/dev/null 2>&1) || \
      echo "[setup] warning: could not install xvfb; the window test is skipped without a display"
  else
    echo "[setup] note: no Xvfb (Debian: apt-get install xvfb); the window test is skipped"
    echo "[setup]       where no display exists"
  fi
fi
"$PY" -m invrender.data.mitsuba_variant --report
build_kernel
echo "$want" > "$STAMP"
