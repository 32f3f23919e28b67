"""Atomic, durable file writes: a reader (or a restarted run) sees the old file or the new one.

Why one helper: the package resumes from what it finds on disk (dataset metadata, stage
markers, checkpoints, reports), so a file torn by a crash or a power cut would be read as
truth. Every such file is written the same way:

1. into a temporary file in the *same directory* (so the rename below stays on one
   filesystem and is atomic), created with ``O_EXCL`` and the usual umask permissions;
2. flushed and ``fsync``'d, so the bytes are on disk before the name points at them;
3. ``os.replace``'d over the target (atomic on POSIX and Windows);
4. the directory ``fsync``'d, so the rename itself survives a power cut.

If anything fails before the rename, the temporary file is removed and the old file is
left untouched. Appending (e.g. a JSONL log) is not a replace and does not belong here.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["FREE_SPACE_MARGIN", "atomic_write", "atomic_write_with", "ensure_free_space", "fsync_dir",
           "fsync_tree", "repair_jsonl", "size_and_sha256", "write_json_atomic"]

# What a write into a memmap must leave free: the page cache flushes it later, and other files
# (checkpoints, logs) share the disk.
FREE_SPACE_MARGIN = 64 << 20


def ensure_free_space(path: str | os.PathLike, need_bytes: int, *, what: str,
                      margin: int = FREE_SPACE_MARGIN) -> None:
    """Raise ``OSError(ENOSPC)`` naming ``what`` unless ``need_bytes`` (+ ``margin``) fit on
    the filesystem that holds ``path`` (or its nearest existing parent).

    Why: datasets and latents are memmap files, laid out sparse at their full capacity and
    filled by page writes. On a full disk such a write does not raise: the kernel sends
    SIGBUS and the process dies with no traceback (a table2 run was lost that way). Checking
    before each write turns that into an error that says what to free, and the rows already
    committed stay valid, so the run resumes once there is room.
    """
    probe = Path(path)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < int(need_bytes) + int(margin):
        raise OSError(errno.ENOSPC, (
            f"no space left for {what}: it needs {int(need_bytes) / 2**20:.1f} MiB "
            f"(+{int(margin) / 2**20:.0f} MiB margin) but {free / 2**20:.1f} MiB are free on the "
            f"filesystem of {str(probe)!r}; free some space and re-run: what is committed is kept"),
            str(probe))


def size_and_sha256(path: str | os.PathLike) -> tuple[int, str]:
    """(size in bytes, sha256 hex) of ``path``, read in 1 MiB blocks (read only: never opens
    it for writing, so a failed check leaves the file as it was)."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()


def fsync_dir(path: str | os.PathLike) -> None:
    """Make the entries of directory ``path`` (a rename, a new file) durable.

    Best effort: some platforms and filesystems (Windows, some FUSE or network mounts)
    cannot fsync a directory; there the file contents are still fsync'd by the callers.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(root: str | os.PathLike) -> None:
    """fsync every file under ``root`` and the directories themselves.

    For data written in place (memmap files) that a metadata file written next will
    declare valid: the data must reach the disk before the metadata that points at it.
    """
    root = Path(root)
    for p in sorted(root.rglob("*")):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for d in [root, *(p for p in root.rglob("*") if p.is_dir())]:
        fsync_dir(d)


def atomic_write_with(path: str | os.PathLike, write: Callable[[IO[Any]], object], *, binary: bool = True,
                      before_replace: Callable[[Path], object] | None = None) -> Path:
    """Create or replace ``path`` atomically with what ``write(fileobj)`` writes.

    For writers that want a file object: ``torch.save(obj, f)``, ``fig.savefig(f, format=...)``,
    ``json.dump(obj, f)``. ``binary=False`` opens the temporary file as UTF-8 text. An
    exception raised by ``write`` leaves the old ``path`` (if any) intact and no temporary file.
    ``before_replace(tmp)`` runs once the new bytes are durable in ``tmp`` and before the rename:
    a checkpoint records its hash there, so a crash at any point leaves a record that names
    whichever file ``path`` then holds (``trainers/checkpoint.py``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    # O_EXCL: never write into another writer's temporary; 0o666 lets the umask decide the
    # final permissions, as a plain open() would (mkstemp would force 0600).
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if before_replace is not None:
            before_replace(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write(path: str | os.PathLike, data: bytes | str) -> Path:
    """Create or replace ``path`` atomically with ``data`` (``str`` is written as UTF-8)."""
    if isinstance(data, str):
        return atomic_write_with(path, lambda f: f.write(data), binary=False)
    if isinstance(data, bytes | bytearray | memoryview):
        return atomic_write_with(path, lambda f: f.write(data))
    raise TypeError(f"data must be bytes or str, got {type(data).__name__}")


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 1) -> Path:
    """``obj`` as strict JSON (no NaN/inf: other readers reject them) to ``path``, atomically.

    The text is built before the file is touched, so an object that cannot be encoded
    raises without creating or changing anything.
    """
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False) + "\n"
    except ValueError:  # json names no key: find the value, so the bug is one line away from its source
        where = _non_finite(obj)
        if where is None:
            raise
        raise ValueError(f"{path}: {where[0]}={where[1]} is not finite: strict JSON cannot hold it "
                         "(write null, with a note saying why)") from None
    return atomic_write(path, text)


def _non_finite(obj: Any, key: str = "") -> tuple[str, float] | None:
    """``(key path, value)`` of the first NaN or infinity in a JSON-like object, else None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return key or "<value>", obj
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list | tuple) else ()
    for k, v in items:
        if (found := _non_finite(v, f"{key}[{k}]" if isinstance(k, int) else f"{key}.{k}" if key else str(k))):
            return found
    return None


def repair_jsonl(path: str | os.PathLike) -> bool:
    """Drop a torn last line (an append interrupted mid-write), so appending keeps the file
    valid JSONL and a resume reads every complete record; True when a line was dropped."""
    path = Path(path)
    if not path.exists():
        return False
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    atomic_write(path, data[: data.rfind(b"\n") + 1])
    return True
