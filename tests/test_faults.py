"""Fault injection: processes killed with SIGKILL at random points of the stages (the
fit's set-up, its steps and its checkpoint writes; the export; the viewer), a full disk
in the atomic writer, two runs on one run directory, a damaged checkpoint and a lock
left by a killed process. After each: nothing partial is presented as finished, the
earlier outputs are intact, and ``--resume`` reaches the uninterrupted result (the fit
bit for bit)."""

from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import invrender.io as io_mod
from invrender.cli import main
from invrender.errors import InvrenderError
from invrender.pipeline import DONE, stage_directory

ROOT = Path(__file__).resolve().parents[1]
STEPS = 30


def _cli(args: list, capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _fit_args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["fit", "configs/demo.yaml", "--dataset", str(dataset), "--out", str(out),
            f"fit.stop.max_steps={STEPS}", "fit.stop.time_budget_s=0", "fit.compile=false",
            "fit.eval_every=1", "fit.checkpoint_every=1", *extra]


def _spawn(args: list[str], env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "invrender.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() - t0 < timeout, f"{path} did not appear"
        time.sleep(0.05)


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)


def _fit_result(fit_dir: Path) -> dict:
    """What a resumed fit must reproduce exactly: every map's bytes and the metrics
    that do not measure time."""
    metrics = json.loads((fit_dir / "metrics.json").read_text())
    timeless = {k: v for k, v in metrics.items()
                if "second" not in k and "time" not in k and k not in ("stop_reason",)}
    maps = {p.name: p.read_bytes() for p in sorted((fit_dir / "maps").iterdir())}
    return {"metrics": timeless, "maps": maps}


@pytest.fixture(scope="module")
def uninterrupted(_synthetic_datasets, tmp_path_factory) -> tuple[Path, dict]:
    dataset = _synthetic_datasets(16)
    out = tmp_path_factory.mktemp("faults") / "reference"
    assert main(_fit_args(dataset, out)) == 0
    return dataset, _fit_result(out)


@pytest.mark.slow
def test_a_fit_killed_at_random_points_resumes_to_the_uninterrupted_result(
        uninterrupted, tmp_path, capsys):
    """SIGKILL before the first step (during the set-up) and between or during steps:
    at start-up, at a random moment once the stage has begun (its set-up or first
    step), then twice at a random moment after the first checkpoint."""
    dataset, want = uninterrupted
    rng = random.Random(7)
    interrupted = []
    for trial in range(4):
        out = tmp_path / f"fit{trial}"
        ckpt = out.with_name(out.name + ".partial") / "checkpoints" / "last.pt"
        proc = _spawn(_fit_args(dataset, out))
        if trial == 0:
            time.sleep(0.3)
        elif trial == 1:
            _wait_for(out.with_name(out.name + ".lock"), proc)
            time.sleep(rng.uniform(0.2, 3.0))
        else:
            _wait_for(ckpt, proc)
            time.sleep(rng.uniform(0.0, 0.4))
        _kill(proc)
        if (out / DONE).exists():  # it finished before the signal: still the same result
            assert _fit_result(out) == want
            continue
        interrupted.append("in the steps" if ckpt.exists() else "in the set-up")
        assert not out.exists() or not any(out.iterdir()), "a killed fit left a stage dir"
        code, _, err = _cli(_fit_args(dataset, out, "--resume"), capsys)
        assert code == 0, err
        assert _fit_result(out) == want, f"trial {trial}"
    print(f"fit killed: {interrupted}")
    assert "in the set-up" in interrupted and "in the steps" in interrupted, interrupted


_KILL_IN_CHECKPOINT = """
import os, signal, sys, torch
import invrender.fit.loop as loop
calls = {"n": 0}
real_save = torch.save
def dying_save(obj, path, *a, **k):
    calls["n"] += 1
    if calls["n"] == 4:  # half of the fourth checkpoint reaches the disk, then the end
        real_save(obj, path, *a, **k)
        data = open(path, "rb").read()
        open(path, "wb").write(data[: len(data) // 2])
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, path, *a, **k)
loop.torch.save = dying_save
from invrender.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_a_fit_killed_inside_a_checkpoint_write_resumes_bit_for_bit(uninterrupted, tmp_path,
                                                                   capsys):
    dataset, want = uninterrupted
    out = tmp_path / "fit"
    proc = subprocess.run([sys.executable, "-c", _KILL_IN_CHECKPOINT,
                           *_fit_args(dataset, out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    partial = out.with_name(out.name + ".partial")
    ckpt = partial / "checkpoints" / "last.pt"
    assert ckpt.is_file() and not out.exists()
    import torch

    assert torch.load(ckpt, weights_only=True)["step"] == 3  # the complete third one
    code, out_text, err = _cli(_fit_args(dataset, out, "--resume"), capsys)
    assert code == 0, err
    assert "resumed at step 3" in out_text
    assert _fit_result(out) == want


def test_a_damaged_checkpoint_is_a_one_line_error_offering_overwrite(uninterrupted, tmp_path,
                                                                    capsys):
    dataset, _ = uninterrupted
    out = tmp_path / "fit"
    partial = out.with_name(out.name + ".partial")
    (partial / "checkpoints").mkdir(parents=True)
    (partial / "checkpoints" / "last.pt").write_bytes(b"PK\x03\x04 not a checkpoint")
    code, _, err = _cli(_fit_args(dataset, out, "--resume", "fit.stop.max_steps=2"), capsys)
    line = _error_line(err)
    assert code == 2 and "damaged" in line and "--overwrite" in line
    code, _, err = _cli(_fit_args(dataset, out, "--overwrite", "fit.stop.max_steps=2"), capsys)
    assert code == 0, err


@pytest.mark.slow
def test_a_second_run_on_a_busy_stage_is_refused_naming_the_first(uninterrupted, tmp_path,
                                                                   capsys):
    dataset, want = uninterrupted
    out = tmp_path / "fit"
    first = _spawn(_fit_args(dataset, out))
    try:
        _wait_for(out.with_name(out.name + ".lock"), first)
        code, _, err = _cli(_fit_args(dataset, out, "--overwrite"), capsys)
        line = _error_line(err)
        assert code == 2 and f"process {first.pid}" in line and "in use" in line
    finally:
        _kill(first)
    # the first was killed holding the lock: the next run breaks it and resumes
    t0 = time.monotonic()
    code, out_text, err = _cli(_fit_args(dataset, out, "--resume"), capsys)
    assert code == 0, err
    assert "no longer runs; taking it over" in out_text or not (out.with_name(
        out.name + ".lock")).exists()
    assert _fit_result(out) == want
    assert time.monotonic() - t0 < 120


_HOLD_LOCK = """
import sys, time
from invrender.io import directory_lock
with directory_lock(sys.argv[1], "a test"):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_lock_of_a_killed_process_frees_the_stage_within_seconds(tmp_path, capsys):
    stage = tmp_path / "export"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(stage)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(InvrenderError, match=f"in use by a stage of process {holder.pid}"):
            with stage_directory(stage, False, False):
                pass
    finally:
        _kill(holder)
    t0 = time.monotonic()
    with stage_directory(stage, False, False) as work:
        (work / "a").write_text("1")
    assert time.monotonic() - t0 < 5.0
    assert (stage / "a").read_text() == "1"
    assert not stage.with_name("export.lock").exists()
    assert "no longer runs" in capsys.readouterr().out


@pytest.fixture(scope="module")
def fitted(uninterrupted, tmp_path_factory) -> tuple[Path, Path]:
    dataset, _ = uninterrupted
    out = tmp_path_factory.mktemp("fitted") / "fit"
    assert main(_fit_args(dataset, out, "fit.stop.max_steps=2")) == 0
    return dataset, out


def _export_args(dataset: Path, fit: Path, out: Path, *extra: str) -> list[str]:
    return ["export", "configs/demo.yaml", "--dataset", str(dataset), "--fit", str(fit),
            "--out", str(out), *extra]


def test_a_full_disk_during_export_keeps_the_earlier_package(fitted, tmp_path, capsys,
                                                            monkeypatch):
    dataset, fit = fitted
    out = tmp_path / "pkg"
    code, _, err = _cli(_export_args(dataset, fit, out), capsys)
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_replace = os.replace
    calls = {"n": 0}

    def full_disk(src, dst):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(io_mod.os, "replace", full_disk)
    code, _, err = _cli(_export_args(dataset, fit, out, "--overwrite"), capsys)
    line = _error_line(err)
    assert code == 2 and "No space left on device" in line and "--resume" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    monkeypatch.setattr(io_mod.os, "replace", real_replace)
    code, _, err = _cli(_export_args(dataset, fit, out, "--overwrite"), capsys)
    assert code == 0, err


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["export", "view"])
def test_killed_export_and_view_leave_no_half_stage_and_rerun(fitted, tmp_path, capsys,
                                                             stage, gl_or_skip):
    dataset, fit = fitted
    pkg = tmp_path / "pkg"
    assert main(_export_args(dataset, fit, pkg)) == 0
    capsys.readouterr()
    out = tmp_path / stage
    args = (_export_args(dataset, fit, out) if stage == "export" else
            ["view", "configs/demo.yaml", "--dataset", str(dataset), "--package", str(pkg),
             "--out", str(out), "view.render.supersample=1"])
    rng = random.Random(11)
    outcomes = []
    for delay in (rng.uniform(0.5, 2.0), rng.uniform(2.0, 6.0), rng.uniform(6.0, 12.0)):
        proc = _spawn(args + ["--overwrite"])
        time.sleep(delay)
        outcomes.append("finished" if proc.poll() is not None else "killed")
        _kill(proc)
        # finished (with its marker) or not there at all: never a half-written stage
        assert (out / DONE).exists() or not out.exists(), sorted(os.listdir(out))
    print(f"{stage}: {outcomes}")
    assert "killed" in outcomes
    code, _, err = _cli(args + ["--resume"], capsys)
    assert code == 0, err
    assert (out / DONE).exists()
    if stage == "export":
        assert json.loads((out / "manifest.json").read_text()) == \
            json.loads((pkg / "manifest.json").read_text())


@pytest.mark.slow
@pytest.mark.mitsuba
def test_a_killed_render_leaves_no_half_dataset_and_reruns(tmp_path, capsys, tiny_overrides,
                                                           mitsuba_or_skip):
    out = tmp_path / "dataset"
    args = ["render", "configs/demo.yaml", "--out", str(out), *tiny_overrides]
    outcomes = []
    for delay in (1.0, 5.0):
        proc = _spawn(args + ["--overwrite"])
        time.sleep(delay)
        outcomes.append("finished" if proc.poll() is not None else "killed")
        _kill(proc)
        assert (out / DONE).exists() or not out.exists(), sorted(os.listdir(out))
    assert "killed" in outcomes
    code, _, err = _cli(args + ["--resume"], capsys)
    assert code == 0, err
    assert (out / DONE).exists() and (out / "transforms.json").is_file()


_HOLD_COMPILE_LOCK = """
import sys, time
from torch.utils._filelock import FileLock
with FileLock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def test_torch_compiles_cache_lock_dies_with_its_process(tmp_path):
    """torch.compile's caches lock with ``FileLock`` (``flock``): the kernel drops a
    killed holder's lock, so the next compile waits for nobody."""
    from torch.utils._filelock import FileLock

    lock = tmp_path / "inductor.lock"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_COMPILE_LOCK, str(lock)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        from filelock import Timeout

        with pytest.raises(Timeout):
            FileLock(str(lock), timeout=0.2).acquire()
    finally:
        _kill(holder)
    t0 = time.monotonic()
    with FileLock(str(lock), timeout=5.0):
        pass
    assert time.monotonic() - t0 < 5.0
