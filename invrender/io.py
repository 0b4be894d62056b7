"""File I/O shared by every stage: atomic writes, EXR, PNG, JSON.

Every writer goes through :func:`atomic_path`, so an interrupted run never
leaves a half-written file in place of a good earlier one; a directory written as a
whole (an export package, a stage's output) goes through :func:`atomic_directory`.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from invrender.errors import InvrenderError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it over ``path`` on success.

    The temporary file keeps ``path``'s extension (writers pick the format from it).
    On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = suffix if suffix is not None else path.suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # mkstemp creates 0600; give the file the usual umask mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux ``renameat2`` with
    ``RENAME_EXCHANGE``); False where the system cannot."""
    libc_name = ctypes.util.find_library("c")
    try:
        renameat2 = ctypes.CDLL(libc_name, use_errno=True).renameat2 if libc_name else None
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EPERM):
        return False  # no RENAME_EXCHANGE on this kernel or file system
    raise OSError(err, os.strerror(err), str(b))


def _swap_directory(stage: Path, path: Path) -> None:
    """Put ``stage`` in place of ``path``; the old directory ends up at ``stage``'s name
    (removed by the caller). ``path`` is never a partial directory: in one atomic swap
    where the system has one, else two renames (restored if the second fails; between
    them ``path`` is briefly absent, never incomplete)."""
    if not path.exists():
        os.replace(stage, path)
        return
    if _exchange(stage, path):
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    old.rmdir()
    os.replace(path, old)
    try:
        os.replace(stage, path)
    except BaseException:
        os.replace(old, path)
        raise
    os.replace(old, stage)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (True where that cannot be told)."""
    if os.name == "nt":  # os.kill would terminate it
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return True


def _lock_owner(lock: Path) -> tuple[int, str] | None:
    """``(pid, host)`` written in ``lock`` (None: unreadable or half written)."""
    try:
        d = json.loads(lock.read_text())
        return int(d["pid"]), str(d["host"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


@contextlib.contextmanager
def directory_lock(path: str | os.PathLike, what: str = "a run") -> Iterator[Path]:
    """Hold ``<path>.lock`` (this process's pid and host, made with ``O_EXCL``) while the
    block runs, so that two processes never work on ``path`` at once.

    A lock whose process no longer runs on this host (killed, out of memory) is broken
    and taken, with a printed note; a half-written one older than a minute too. A live
    owner's lock is a one-line error naming its pid.
    """
    import socket
    import time

    path = Path(path)
    lock = path.with_name(path.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    host = socket.gethostname()
    me = json.dumps({"pid": os.getpid(), "host": host, "started": time.time()})
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(lock)
            if owner is None:
                try:
                    young = time.time() - lock.stat().st_mtime < 60.0
                except FileNotFoundError:
                    continue
                if young:
                    raise InvrenderError(f"{path} is being started by another process "
                                         f"({lock} is new); wait a moment and retry") from None
            elif owner[1] != host or pid_alive(owner[0]):
                where = "" if owner[1] == host else f" on {owner[1]}"
                raise InvrenderError(f"{path} is in use by {what} of process {owner[0]}{where}"
                                     f" ({lock}); wait for it to finish or stop it") from None
            print(f"note: {lock} was left by process "
                  f"{owner[0] if owner else '?'}, which no longer runs; taking it over")
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        break
    else:
        raise InvrenderError(f"could not take {lock}; remove it if no run uses {path}")
    try:
        yield lock
    finally:
        if _lock_owner(lock) == (os.getpid(), host):
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()


#: :func:`atomic_path`'s temporary names: ``.<stem>.<random>.tmp<suffix>``.
_TEMPORARY = re.compile(r"\.[^/]*\.[^./]+\.tmp(\.[^./]+)?")


def _remove_temporaries(folder: Path) -> None:
    """Delete the temporary files that :func:`atomic_path` left in ``folder``'s tree when
    its process was killed between creating one and moving it into place (a resumed
    stage would otherwise publish them beside its outputs)."""
    for tmp in folder.rglob(".*.tmp*"):
        if tmp.is_file() and _TEMPORARY.fullmatch(tmp.name):
            tmp.unlink()


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, partial: str | os.PathLike | None = None
                     ) -> Iterator[Path]:
    """Yield a staging directory beside ``path``; on success it replaces ``path``.

    Write everything into the yielded directory. When the block ends without an
    exception the staging directory is swapped into place (:func:`_swap_directory`) and
    the old ``path``, if any, is removed afterwards; it is kept until the new one is in
    place. The new directory gets the old one's mode (else the usual ``0o777 & ~umask``).

    Args:
        partial: a fixed staging directory for work that can be resumed (a pipeline
            stage): an existing one is reused as it is (the stage continues its own
            outputs, e.g. checkpoints), and on an exception it is kept for a later
            resume. Without it, a fresh directory is staged and removed on an exception.
            Either way ``path`` is untouched until the block succeeds.
    Raises:
        InvrenderError: ``path`` exists and is not a directory.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InvrenderError(f"{path} is a file, not a directory; pass a directory path")
    path.parent.mkdir(parents=True, exist_ok=True)
    if partial is None:
        stage = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".staging",
                                      dir=path.parent))
    else:
        stage = Path(partial)
        stage.mkdir(parents=True, exist_ok=True)
        _remove_temporaries(stage)
    done = False
    try:
        yield stage
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(stage, (path.stat().st_mode & 0o7777) if path.is_dir() else 0o777 & ~umask)
        _swap_directory(stage, path)
        done = True
    finally:
        if stage.exists() and (partial is None or done):
            shutil.rmtree(stage, ignore_errors=True)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented JSON atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing or malformed file is an :class:`InvrenderError`."""
    path = Path(path)
    if not path.is_file():
        raise InvrenderError(f"file not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InvrenderError(f"{path} is not valid JSON (line {e.lineno}: {e.msg})") from None


_CHANNELS = {1: "Y", 2: "RG", 3: "RGB", 4: "RGBA"}


class _YamlLoader(yaml.SafeLoader):
    """YAML as PyYAML's safe loader reads it, except that ``1e-3`` (an exponent without a
    dot) is a number, as in YAML 1.2: YAML 1.1 reads it as a string."""


_YamlLoader.add_implicit_resolver("tag:yaml.org,2002:float",
                                  re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$"),
                                  list("-+.0123456789"))


def read_yaml(text: str) -> Any:
    """The plain data in YAML ``text`` (safe: no objects are built)."""
    return yaml.load(text, Loader=_YamlLoader)


def read_yaml_mapping(path: str | os.PathLike, what: str, hint: str) -> dict:
    """The mapping in the YAML file ``path`` (an empty file: ``{}``); one-line errors
    name a missing file (``<what> file not found``), the line of malformed YAML, and a
    file that is not a mapping (``<path> <hint>``)."""
    path = Path(path)
    if not path.is_file():
        raise InvrenderError(f"{what} file not found: {path}")
    try:
        data = read_yaml(path.read_text()) or {}
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark else ""
        raise InvrenderError(f"{path} is not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise InvrenderError(f"{path} {hint}")
    return data


def write_exr(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a linear float32 EXR atomically.

    Args:
        image: ``[H, W]`` or ``[H, W, C]`` with C in 1..4 (Y, RG, RGB, RGBA).
    """
    import OpenEXR

    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[-1] not in _CHANNELS:
        raise ValueError(f"write_exr expects [H, W] or [H, W, 1..4], got {image.shape}")
    name = _CHANNELS[image.shape[-1]]
    if image.shape[-1] in (1, 2):  # one array per channel (OpenEXR 3.5 interleaves 3 or 4 only)
        channels = {c: np.ascontiguousarray(image[..., k]) for k, c in enumerate(name)}
    else:
        channels = {name: np.ascontiguousarray(image)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        OpenEXR.File(header, channels).write(str(tmp))


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Read an EXR into float32 ``[H, W, C]`` (C = 1, 2, 3 or 4).

    Raises:
        InvrenderError: the file is missing or is not a readable EXR.
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InvrenderError(f"image not found: {path}")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises bare RuntimeErrors / OSErrors
        raise InvrenderError(f"cannot read EXR {path}: {e}") from None
    for order in ("RGBA", "RGB", "RG", "Y"):
        if all(c in channels for c in order):
            return np.stack([channels[c] for c in order], axis=-1).astype(np.float32)
    if len(channels) == 1:
        return next(iter(channels.values()))[..., None].astype(np.float32)
    raise InvrenderError(f"EXR {path} has channels {sorted(channels)}; expected RGB(A), RG or Y")


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on linear values clipped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`linear_to_srgb`."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def write_png(path: str | os.PathLike, image: np.ndarray, srgb: bool = True,
              bits: int = 8) -> None:
    """Write ``[H, W]`` or ``[H, W, 1|3|4]`` values in [0, 1] as a PNG, atomically.

    Args:
        srgb: apply the sRGB transfer function first (for linear radiance/colour).
        bits: 8 or 16 (16-bit only for single-channel images).
    """
    from PIL import Image

    image = np.asarray(image, dtype=np.float64)
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    image = linear_to_srgb(image) if srgb else np.clip(image, 0.0, 1.0)
    if bits == 16:
        if image.ndim != 2:
            raise ValueError(f"16-bit PNG needs a single channel, got {image.shape}")
        pil = Image.fromarray(np.round(image * 65535).astype(np.uint16))
    elif bits == 8:
        pil = Image.fromarray(np.round(image * 255).astype(np.uint8))
    else:
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    with atomic_path(path) as tmp:
        pil.save(tmp, format="PNG")


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG into float32 in [0, 1], ``[H, W, C]``; no transfer function applied."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise InvrenderError(f"image not found: {path}")
    with Image.open(path) as im:
        arr = np.asarray(im)
    scale = 65535.0 if arr.dtype == np.uint16 or arr.dtype == np.int32 else 255.0
    arr = arr.astype(np.float32) / scale
    return arr[..., None] if arr.ndim == 2 else arr
