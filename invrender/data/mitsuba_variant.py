"""Pick the Mitsuba 3 variant once: ``llvm_ad_rgb`` when Dr.Jit's LLVM back end
works, else ``scalar_rgb``.

With a libLLVM older than 16, Dr.Jit aborts the whole process while compiling a
kernel (not an exception), so the back end is probed by rendering a tiny scene in
a subprocess. The answer is cached per process and in ``$INVRENDER_CACHE``
(default ``~/.cache/invrender``) keyed by the Mitsuba version.

Run ``python -m invrender.data.mitsuba_variant --probe`` (exit 0 iff LLVM works)
or ``--report``.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

PREFERRED = "llvm_ad_rgb"
FALLBACK = "scalar_rgb"

_PROBE_CODE = """
import mitsuba as mi
mi.set_variant('llvm_ad_rgb')
scene = mi.load_dict({'type': 'scene', 'integrator': {'type': 'direct'},
    'sensor': {'type': 'perspective', 'fov': 40,
               'to_world': mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                          up=[0, 1, 0]),
               'film': {'type': 'hdrfilm', 'width': 8, 'height': 8, 'rfilter': {'type': 'box'}}},
    'shape': {'type': 'rectangle', 'bsdf': {'type': 'roughconductor', 'alpha': 0.3}},
    'light': {'type': 'point', 'position': [0, 0, 2], 'intensity': {'type': 'rgb', 'value': 1.0}}})
img = mi.render(scene, spp=4)
import numpy as np
assert np.isfinite(np.array(img)).all()
print('ok')
"""


def _cache_file() -> Path:
    root = Path(os.environ.get("INVRENDER_CACHE", Path.home() / ".cache" / "invrender"))
    return root / "mitsuba_variant.json"


def _mitsuba_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("mitsuba")
    except Exception:
        return None


def probe_llvm(timeout: float = 120.0) -> bool:
    """Render a tiny scene with ``llvm_ad_rgb`` in a subprocess; True if it worked."""
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE_CODE], capture_output=True,
                           text=True, timeout=timeout)
    except (subprocess.TimeoutExpired, OSError):
        return False
    return r.returncode == 0 and "ok" in r.stdout


@functools.lru_cache(maxsize=1)
def choose_variant() -> str | None:
    """The variant to use, or ``None`` when Mitsuba is not installed."""
    forced = os.environ.get("INVRENDER_MITSUBA_VARIANT")
    if forced:
        return forced
    ver = _mitsuba_version()
    if ver is None:
        return None
    cache = _cache_file()
    try:
        data = json.loads(cache.read_text())
        if data.get("mitsuba") == ver and data.get("python") == sys.executable:
            return data["variant"]
    except (OSError, ValueError, KeyError):
        pass
    variant = PREFERRED if probe_llvm() else FALLBACK
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"mitsuba": ver, "python": sys.executable,
                                     "variant": variant}))
    except OSError:
        pass
    return variant


def load_mitsuba():
    """Import Mitsuba with the chosen variant set; returns the ``mitsuba`` module.

    Raises:
        InvrenderError: Mitsuba 3 is not installed.
    """
    from invrender.errors import InvrenderError

    variant = choose_variant()
    if variant is None:
        raise InvrenderError("Mitsuba 3 is not installed; run `make demo` or "
                             "`pip install mitsuba`")
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--probe" in argv:
        return 0 if probe_llvm() else 1
    ver = _mitsuba_version()
    if ver is None:
        print("[setup] Mitsuba 3 is not installed")
        return 1
    ok = probe_llvm()
    variant = PREFERRED if ok else FALLBACK
    try:  # refresh the cache with the fresh answer
        _cache_file().parent.mkdir(parents=True, exist_ok=True)
        _cache_file().write_text(json.dumps({"mitsuba": ver, "python": sys.executable,
                                             "variant": variant}))
    except OSError:
        pass
    print(f"[setup] Mitsuba {ver}: using variant {variant}"
          + ("" if ok else " (Dr.Jit's LLVM back end is not usable)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
