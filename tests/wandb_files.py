"""Reading wandb's offline run files back, and the environment that keeps wandb offline.

Why a helper module (not a test file): tests/test_loggers.py reads a tiny run's ``.wandb`` file
and tests/test_recipes.py reads the smoke main job's, with the same reader; conftest.py and
the tests that rerun the smoke job give wandb the same offline environment. Only files and
the protobuf classes wandb ships are read: no wandb run, no network.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

# The logger of the session's smoke main job (conftest.py) and of the tests that rerun it.
SMOKE_LOGGER = ("logger=wandb",)


def offline_env(home: Path) -> dict[str, str]:
    """wandb offline and silent, its settings, cache, data and default run dirs under
    ``home``: nothing reaches the network or the home directory (the loggers pass
    ``dir=<stage>/logs`` themselves, so the runs stay inside the run directory)."""
    return {"WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DIR": str(home / "dir"),
            "WANDB_CACHE_DIR": str(home / "cache"), "WANDB_CONFIG_DIR": str(home / "config"),
            "WANDB_DATA_DIR": str(home / "data"), "WANDB_DISABLE_GIT": "true"}


def wandb_records(run_file: Path) -> list:
    """The protobuf records of an offline ``run-<id>.wandb`` file (LevelDB log format: 32 KiB
    blocks of ``crc32 u32, length u16, type u8`` chunks; types 1 full, 2-4 first/middle/last)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, pos, buf, out = run_file.read_bytes(), 7, b"", []  # 7: the ":W&B" file header
    while pos + 7 <= len(data):
        if 32768 - pos % 32768 < 7:  # a block's tail too short for a header is padding
            pos += 32768 - pos % 32768
            continue
        _, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if n == 0 and kind == 0:
            break
        buf, pos = buf + data[pos + 7:pos + 7 + n], pos + 7 + n
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(buf)
            out.append(rec)
            buf = b""
    return out


def run_files(logs: Path) -> list[Path]:
    """The offline runs' ``.wandb`` files under ``logs`` (a logger's ``log_dir``), oldest
    first: the folder names start with the run's start time, and a resumed or redone stage
    adds a run beside the first."""
    return sorted(logs.glob("wandb/offline-run-*/run-*.wandb"))


def wandb_history(logs: Path, run_file: Path | None = None) -> list[dict]:
    """The history rows (name -> value) of ``run_file``, default the only run under ``logs``."""
    if run_file is None:
        (run_file,) = run_files(logs)
    return [{(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in r.history.item}
            for r in wandb_records(run_file) if r.WhichOneof("record_type") == "history"]


def read_wandb(logs: Path, run_file: Path | None = None) -> dict[str, list[tuple[int, float]]]:
    """Each history row's scalars at its group's step (``train/step``: TorchRL's step keys)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for row in wandb_history(logs, run_file):
        for k, v in row.items():
            if not k.startswith("_") and not k.endswith("/step") and isinstance(v, (int, float)):
                out.setdefault(k, []).append((int(row[k.rsplit("/", 1)[0] + "/step"]), float(v)))
    return out
