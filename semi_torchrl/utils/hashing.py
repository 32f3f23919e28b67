"""Block hashes of files: what a dataset records at each commit and checks when it is read.

Why fixed-size blocks: a dataset grows one episode per commit, and re-hashing a 500 MB column
at every commit would slow collection down; with blocks, a commit hashes again only the blocks
its rows touch (the old last, partial block and the new ones). A reader can then check a
deterministic sample of blocks (milliseconds) or every block, and name the first that differs.

Files are read with plain ``read`` calls, never mapped, so hashing a file cannot change it.
A leaf: it imports nothing of the package.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

__all__ = ["ALGORITHM", "SAMPLE_BLOCKS", "block_count", "check_file", "digest", "extend_block_hashes",
           "file_digest", "file_record", "first_mismatch", "hash_blocks", "human_bytes", "iter_block_hashes",
           "sample_blocks"]

ALGORITHM = "sha256-128"  # recorded beside the hashes, so a reader knows what it compares
SAMPLE_BLOCKS = 16  # blocks a cheap check reads per file: the first, the last and 14 spread between


def _hash(data: bytes | memoryview) -> str:
    """sha256 cut to 128 bits: ample to detect damage, half the JSON. sha256 rather than blake2b
    because CPUs with SHA instructions (most x86 and ARM of today) hash it faster: 940 against
    630 MiB/s on the 2-core AMD EPYC host that measured it."""
    return hashlib.sha256(data).hexdigest()[:32]


def block_count(size: int, block_bytes: int) -> int:
    """Blocks that cover the first ``size`` bytes (the last one may be partial)."""
    return -(-int(size) // int(block_bytes))


def iter_block_hashes(path: str | os.PathLike, size: int, block_bytes: int, *,
                      blocks: Iterable[int] | None = None) -> Iterator[tuple[int, str]]:
    """``(block index, hex hash)`` of the first ``size`` bytes of ``path`` cut into ``block_bytes``
    blocks, in index order, one block in memory at a time.

    ``blocks`` picks which (default: all). Raises ``EOFError`` when the file ends before ``size``.
    """
    n = block_count(size, block_bytes)
    wanted = range(n) if blocks is None else sorted(set(blocks))
    buf = bytearray(min(block_bytes, max(int(size), 1)))
    with open(path, "rb", buffering=0) as f:
        for b in wanted:
            if not 0 <= b < n:
                raise IndexError(f"block {b} outside the {n} blocks of {path}")
            want = min(block_bytes, size - b * block_bytes)
            view = memoryview(buf)[:want]
            f.seek(b * block_bytes)
            got = 0
            while got < want:  # a raw read may return fewer bytes than asked
                k = f.readinto(view[got:])
                if not k:
                    raise EOFError(f"{path} ends at {b * block_bytes + got} bytes, before {size}")
                got += k
            yield b, _hash(view)


def hash_blocks(path: str | os.PathLike, size: int, block_bytes: int, *, blocks: Iterable[int] | None = None
                ) -> dict[int, str]:
    """``{block index: hex hash}`` of :func:`iter_block_hashes`."""
    return dict(iter_block_hashes(path, size, block_bytes, blocks=blocks))


def extend_block_hashes(path: str | os.PathLike, hashes: Sequence[str], old_size: int, new_size: int,
                        block_bytes: int) -> list[str]:
    """The block hashes of ``new_size`` bytes of ``path``, given those of its first ``old_size``.

    Bytes before ``old_size`` are taken as unchanged (a commit only appends rows), so the whole
    blocks among them keep their hashes and only the old partial block and the new ones are read.
    """
    keep = min(int(old_size) // block_bytes, len(hashes)) if new_size >= old_size else 0
    fresh = hash_blocks(path, new_size, block_bytes, blocks=range(keep, block_count(new_size, block_bytes)))
    return [*hashes[:keep], *(fresh[b] for b in sorted(fresh))]


def sample_blocks(n_blocks: int, k: int = SAMPLE_BLOCKS) -> list[int]:
    """A deterministic spread of ``k`` of ``n_blocks`` block indices: the first, the last and
    evenly spaced ones between (all blocks when there are at most ``k``)."""
    if n_blocks <= k:
        return list(range(n_blocks))
    return sorted({round(i * (n_blocks - 1) / (k - 1)) for i in range(k)})


def first_mismatch(path: str | os.PathLike, hashes: Sequence[str], size: int, block_bytes: int,
                   blocks: Iterable[int] | None = None) -> int | None:
    """The first of ``blocks`` (default: all) of ``path`` whose hash is not ``hashes[block]``;
    None when all match. Stops reading at the first difference."""
    for b, h in iter_block_hashes(path, size, block_bytes, blocks=blocks):
        if h != hashes[b]:
            return b
    return None


def digest(hashes: Iterable[str]) -> str:
    """One hash over a file's block hashes (what tells two columns apart at a glance)."""
    return _hash("".join(hashes).encode())


def file_digest(path: str | os.PathLike) -> str:
    """The hash of a whole (small) file's bytes."""
    with open(path, "rb") as f:
        return _hash(f.read())


def human_bytes(n: int) -> str:
    """``n`` bytes in decimal units, e.g. ``1.2 MB`` (what a user compares with ``ls -l``)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} bytes"


def file_record(path: str | os.PathLike, size: int, block_bytes: int, old: dict[str, Any] | None = None
                ) -> dict[str, Any]:
    """``{bytes, digest, blocks}`` of the first ``size`` bytes of ``path``, re-reading only what
    changed since ``old`` (the record of a prefix of the same file; None: hash it all)."""
    old = old or {"bytes": 0, "blocks": []}
    blocks = extend_block_hashes(path, old["blocks"], old["bytes"], size, block_bytes)
    return {"bytes": int(size), "digest": digest(blocks), "blocks": blocks}


def check_file(path: str | os.PathLike, size: int, record: dict[str, Any] | None, block_bytes: int,
               mode: str, *, needed_by: str = "the recorded content") -> str | None:
    """What is wrong with ``path`` against its :func:`file_record` (None: nothing).

    Every mode checks that the file exists and holds ``size`` bytes; ``"cheap"`` also compares
    :func:`sample_blocks`, ``"full"`` every block, ``"none"`` no block (nor does a missing
    ``record``). The answer reads after the file's name: ``is truncated: ...``.
    """
    if not os.path.isfile(path):
        return "is missing"
    have = os.path.getsize(path)
    if have < size:
        return f"is truncated: {human_bytes(have)}, {needed_by} need {human_bytes(size)}"
    if record is None or mode == "none":
        return None
    try:
        blocks, recorded, n = list(record["blocks"]), int(record["bytes"]), block_count(size, block_bytes)
        consistent = recorded == size and len(blocks) == n and digest(blocks) == record["digest"]
    except (KeyError, TypeError, ValueError):  # a record edited by hand, say
        return "has a malformed record in the metadata"
    if not consistent:
        return f"has an inconsistent record: {recorded} bytes in {len(blocks)} blocks, but {needed_by} are {size} bytes"
    bad = first_mismatch(path, blocks, size, block_bytes, None if mode == "full" else sample_blocks(n))
    if bad is not None:
        return (f"is damaged (block {bad + 1} of {n}, bytes {bad * block_bytes}-"
                f"{min(size, (bad + 1) * block_bytes) - 1}, differs from its hash at commit)")
    return None
