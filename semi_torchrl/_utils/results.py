"""What every diagnosis script under ``benchmarks/`` writes: the command and machine beside
its numbers, as JSON plus a short Markdown table, each file replaced atomically.

Atomic, so an interrupted re-run never leaves a half-written results file where a good one was
(the project's rule: nothing already written is lost by a failure).
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from semi_torchrl._utils.io import atomic_write

__all__ = ["run_meta", "write_results"]


def run_meta(script: str, **extra: Any) -> dict[str, Any]:
    """``command`` (as a user would type it again) and ``machine``, plus ``extra`` entries."""
    return {"command": f"python {script} " + " ".join(sys.argv[1:]),
            "machine": f"{platform.platform()} | {os.cpu_count()} CPUs"} | extra


def write_results(out: str | os.PathLike, name: str, payload: dict[str, Any], lines: Sequence[str]) -> Path:
    """``<out>/<name>.json`` (``payload``) and ``<out>/<name>.md`` (``lines``); returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{name}.json", json.dumps(payload, indent=2) + "\n")
    atomic_write(out / f"{name}.md", "\n".join(lines) + "\n")
    return out
