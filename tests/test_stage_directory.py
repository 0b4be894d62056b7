"""Stage folders: a stage works in ``<stage>.partial`` and replaces the stage folder only
when it succeeds; a failed or interrupted stage keeps the earlier outputs and its own
partial outputs for --resume (one atomic-directory helper, ``invrender.io``)."""

from __future__ import annotations

import pytest

from invrender.errors import InvrenderError
from invrender.io import atomic_directory
from invrender.pipeline import partial_directory, stage_directory


def test_interrupted_stage_keeps_earlier_outputs_and_its_partial_work(tmp_path):
    out = tmp_path / "fit"
    with stage_directory(out, overwrite=False, resume=False) as work:
        (work / "metrics.json").write_text("first")
    assert (out / "metrics.json").read_text() == "first"
    assert not partial_directory(out).exists()
    # an overwrite interrupted half way: the first outputs stay, the partial ones too
    with pytest.raises(KeyboardInterrupt):
        with stage_directory(out, overwrite=True, resume=False) as work:
            (work / "checkpoint").write_text("step 50")
            raise KeyboardInterrupt
    assert (out / "metrics.json").read_text() == "first"
    assert (partial_directory(out) / "checkpoint").read_text() == "step 50"
    # --resume continues the partial work and swaps it in at the end
    with stage_directory(out, overwrite=False, resume=True) as work:
        assert (work / "checkpoint").read_text() == "step 50"
        (work / "metrics.json").write_text("second")
    assert (out / "metrics.json").read_text() == "second"
    assert not partial_directory(out).exists()
    # without --overwrite or --resume an existing stage is refused
    with pytest.raises(InvrenderError, match="--overwrite"):
        with stage_directory(out, overwrite=False, resume=False):
            pass


def test_resume_of_a_finished_stage_starts_from_its_outputs(tmp_path):
    out = tmp_path / "export"
    with stage_directory(out, False, False) as work:
        (work / "a").write_text("1")
    with stage_directory(out, False, True) as work:
        assert (work / "a").read_text() == "1"
        (work / "b").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["a", "b"]


def test_atomic_directory_without_partial_removes_its_staging_on_error(tmp_path):
    out = tmp_path / "pkg"
    with atomic_directory(out) as stage:
        (stage / "x").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_directory(out) as stage:
            (stage / "x").write_text("new")
            raise RuntimeError("boom")
    assert (out / "x").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pkg"]
