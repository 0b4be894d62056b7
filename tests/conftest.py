"""Shared fixtures: small scenes built from the library's own pieces."""

from __future__ import annotations

import os

import pytest

# Keep Inductor's compile cache inside the test session's temp area and tests eager:
# compiled shading is exercised by the demo and the benchmarks, not the unit tests.
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(
    os.environ.get("TMPDIR", "/tmp"), "invrender-inductor-cache"))


@pytest.fixture
def tiny_overrides() -> list[str]:
    """Overrides that shrink configs/demo.yaml to a seconds-long run."""
    return ["render.views=3", "render.test_views=1", "render.width=32", "render.height=32",
            "render.spp=4", "scene.map_resolution=16", "fit.stop.max_steps=2",
            "fit.stop.time_budget_s=0", "fit.compile=false", "fit.eval_every=1",
            "fit.checkpoint_every=1", "view.render.supersample=1"]


@pytest.fixture
def gl_or_skip():
    """Skips (with the reason) where no OpenGL 3.3 context can be created through EGL."""
    from tests import gl_utils

    return gl_utils.require_gl_context()


@pytest.fixture(scope="session")
def gl_ctx():
    """The shared moderngl EGL context (the test is skipped, saying why, without one)."""
    from tests import gl_utils

    return gl_utils.require_gl_context()


@pytest.fixture
def x_display(monkeypatch):
    """An X display for a window test: the existing ``DISPLAY``, else an ``Xvfb :N``
    started for the test and stopped after it (skipped, saying why, without Xvfb)."""
    from tests import gl_utils

    yield from gl_utils.x_display_or_skip(monkeypatch)


@pytest.fixture
def mitsuba_or_skip():
    """Skips (with the reason) where Mitsuba 3 cannot be imported."""
    try:
        from invrender.data.mitsuba_variant import load_mitsuba

        return load_mitsuba()
    except Exception as e:
        pytest.skip(f"Mitsuba 3 unavailable: {e}")


@pytest.fixture(scope="session")
def _synthetic_datasets(tmp_path_factory):
    from tests.synthetic import write_torch_dataset

    cache: dict[int, object] = {}

    def get(map_res: int):
        if map_res not in cache:
            root = tmp_path_factory.mktemp(f"synthetic{map_res}") / "ds"
            cache[map_res] = write_torch_dataset(root, map_res=map_res)
        return cache[map_res]

    return get


@pytest.fixture
def synthetic_dataset(_synthetic_datasets, tmp_path):
    """A fresh copy (free to edit) of a small dataset written by the PyTorch forward
    model: 3 cameras x 3 lights of 32x32, 16x16 true maps."""
    import shutil
    from pathlib import Path

    return Path(shutil.copytree(_synthetic_datasets(16), tmp_path / "ds"))
