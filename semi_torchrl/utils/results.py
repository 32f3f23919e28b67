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

from semi_torchrl.utils.io import atomic_write

__all__ = ["machine", "run_meta", "write_results"]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """The machine a number was measured on: OS, CPU model, CPU count and the instruction set
    torch's CPU kernels use. Why the last: the same run gives other floats on a host whose CPU
    has another vector ISA (AVX512 vs AVX2 kernels), so a later run can only reproduce a
    committed one bit for bit on the same capability (``ATEN_CPU_CAPABILITY=avx2`` forces the
    AVX2 kernels on an AVX512 host; docs/DESIGN.md, "Reproducibility")."""
    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    return f"{platform.platform()} | {_cpu_model()} | {os.cpu_count()} CPUs | torch CPU kernels {cap}"


def run_meta(script: str, **extra: Any) -> dict[str, Any]:
    """``command`` (as a user would type it again) and ``machine``, plus ``extra`` entries."""
    return {"command": f"python {script} " + " ".join(sys.argv[1:]), "machine": machine()} | extra


def write_results(out: str | os.PathLike, name: str, payload: dict[str, Any], lines: Sequence[str]) -> Path:
    """``<out>/<name>.json`` (``payload``) and ``<out>/<name>.md`` (``lines``); returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{name}.json", json.dumps(payload, indent=2) + "\n")
    atomic_write(out / f"{name}.md", "\n".join(lines) + "\n")
    return out
