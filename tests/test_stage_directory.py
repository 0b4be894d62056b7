"""Stage folders: a stage works in ``<stage>.partial`` and replaces the stage folder only
when it succeeds; a failed or interrupted stage keeps the earlier outputs and its own
partial outputs for --resume (one atomic-directory helper, ``invrender.io``)."""

from __future__ import annotations

import pytest

from invrender.errors import InvrenderError
from invrender.io import atomic_directory, atomic_path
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


def test_a_resumed_stage_drops_the_temporaries_a_killed_write_left(tmp_path):
    """A process killed inside :func:`atomic_path` (between its temporary file and the
    move into place) leaves that file in the partial directory; the resumed stage
    deletes it instead of publishing it beside its outputs, and keeps everything else
    (hidden files of other names included)."""
    out = tmp_path / "fit"
    partial = partial_directory(out)
    with pytest.raises(KeyboardInterrupt):
        with stage_directory(out, overwrite=False, resume=False) as work:
            (work / "checkpoints").mkdir()
            (work / "checkpoints" / "last.pt").write_text("step 50")
            with atomic_path(work / "maps" / "albedo.png") as tmp:
                tmp.write_bytes(b"half a png")
                left = tmp
                raise KeyboardInterrupt  # atomic_path removes its file on an exception...
    left.write_bytes(b"")  # ...so this stands for the one a SIGKILL leaves behind
    (partial / "maps" / ".keep").write_text("")
    (partial / ".a.tmp.png").write_text("not atomic_path's name")
    assert left.parent == partial / "maps" and left.name.startswith(".albedo.")
    with stage_directory(out, overwrite=False, resume=True) as work:
        assert not left.exists()
        assert (work / "checkpoints" / "last.pt").read_text() == "step 50"
        (work / "maps" / "albedo.png").write_bytes(b"png")
    assert sorted(p.name for p in (out / "maps").iterdir()) == [".keep", "albedo.png"]
    assert (out / ".a.tmp.png").exists()
