"""Start a table2 preset from another preset's finished runs, when the new preset changes only
what comes after training: its tests (e.g. ``confusion_start_test`` over ``confusion_10hz``).

    python benchmarks/table2_reuse.py src=runs/table2/confusion_10hz dst=runs/table2/confusion_start_test suites=confounded
    python benchmarks/table2.py --config-name confusion_start_test methods=[sw,cnn] suites=[confounded]

For each suite it copies every seed's data directory (``data``, ``data_s<seed>``) and every
``<row>_s<seed>`` run directory of ``src`` into ``dst`` and drops, in each run, the stages after
``until`` (default ``policy``: evaluate, report) with the files they wrote. The table2 command
of the new preset then finds collection, VQ-VAE, encoding and training finished and runs the
rest; each reused stage's config is still compared with the new preset's, as every stage's is,
so a preset that changes anything before ``until`` redoes it (and every stage after it). The
suite's reference rows (``baselines.jsonl``) are not copied: they follow the tests.

Why copy at all (not point the new preset at ``src``): a run directory belongs to one preset;
evaluating it under other test settings would overwrite the results its own preset reported.
What it costs: files of 1 MiB or more (datasets, latents, checkpoints) are hard links, so disk
use barely grows; every smaller file (stage markers, logs, JSON) is a copy, because those are
the files a run appends to or rewrites. Nothing under ``src`` is written: a run replaces its
checkpoints atomically (a new file), never in place. The stage markers' paths that name
``src`` are rewritten to ``dst``. A run already in ``dst`` is kept as it is, so running the
command again after more rows or seeds finished in ``src`` copies only those.

    keys: src, dst (required: <out_dir>/<preset> directories), suites (comma-separated; default
          every suite in src), until (policy: the last stage kept in each run)
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from semi_torchrl.utils.config import key_values
from semi_torchrl.utils.io import write_json_atomic

LINK_BYTES = 1 << 20  # files this big or bigger are hard-linked, smaller ones copied


def _stage_order(run: Path) -> list[str]:
    """The run's stages in the order they first finished (its ``stages.jsonl``)."""
    order: list[str] = []
    log = run / "stages.jsonl"
    for line in log.read_text().splitlines() if log.exists() else []:
        if line.strip() and (e := json.loads(line))["status"] in ("done", "reused") and e["stage"] not in order:
            order.append(e["stage"])
    return order


def _copy_tree(src: Path, dst: Path) -> None:
    for path in sorted(src.rglob("*")):
        target = dst / path.relative_to(src)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        if path.stat().st_size >= LINK_BYTES:
            os.link(path, target)
        else:
            shutil.copy2(path, target)


def _retarget(obj, old: str, new: str):
    """``obj`` (a marker's JSON) with every string naming ``old`` naming ``new`` instead."""
    if isinstance(obj, str):
        return obj.replace(old, new)
    if isinstance(obj, list):
        return [_retarget(x, old, new) for x in obj]
    if isinstance(obj, dict):
        return {k: _retarget(v, old, new) for k, v in obj.items()}
    return obj


def reuse_run(src: Path, dst: Path, until: str, names: Sequence[tuple[str, str]]) -> list[str]:
    """Copy run ``src`` to ``dst`` (see the module docstring); ``names`` are (old, new) path
    prefixes to rewrite in its stage markers. Returns the stages dropped."""
    order = _stage_order(src)  # a run that never reached ``until`` is copied whole: table2 resumes it
    _copy_tree(src, dst)
    drop = order[order.index(until) + 1:] if until in order else []
    for marker in sorted((dst / "stages").glob("*.json")):
        body = json.loads(marker.read_text())
        if marker.stem in drop:
            for rel in body.get("files", {}):  # the outputs it recorded, inside the run
                (dst / rel).unlink(missing_ok=True)
            marker.unlink()
            continue
        for old, new in names:
            body = _retarget(body, old, new)
        write_json_atomic(marker, body)
    return drop


def main(argv: Sequence[str]) -> list[Path]:
    keys = key_values(argv, {"src": None, "dst": None, "suites": None, "until": "policy"}, "table2_reuse",
                      usage=__doc__)
    if not keys["src"] or not keys["dst"]:
        raise SystemExit("table2_reuse: src=<out_dir>/<preset> and dst=<out_dir>/<preset> are required")
    src, dst = Path(keys["src"]), Path(keys["dst"])
    if not src.is_dir():
        raise SystemExit(f"table2_reuse: src {str(src)!r} is not a directory (a table2 <out_dir>/<preset>)")
    if src.resolve() == dst.resolve():
        raise SystemExit("table2_reuse: src and dst are the same directory")
    suites = [s for s in (keys["suites"] or "").split(",") if s] or sorted(p.name for p in src.iterdir() if p.is_dir())
    # markers name paths absolute (configs) or relative to the cwd of the run (results)
    names = [(str(src.resolve()) + "/", str(dst.resolve()) + "/"),
             (os.path.relpath(src.resolve()) + "/", os.path.relpath(dst.resolve()) + "/")]
    copied = []
    for suite in suites:
        if not (src / suite).is_dir():
            raise SystemExit(f"table2_reuse: src has no suite {suite!r}; it has "
                             f"{', '.join(sorted(p.name for p in src.iterdir() if p.is_dir()))}")
        runs = sorted(p for p in (src / suite).iterdir() if p.is_dir() and (p / "stages").is_dir())
        for run in runs:
            if (dst / suite / run.name).exists():  # copied before, or run there since: never overwritten
                print(f"[reuse] {suite}/{run.name}: already in {dst / suite}, kept as it is", flush=True)
                continue
            dropped = reuse_run(run, dst / suite / run.name, str(keys["until"]), names)
            print(f"[reuse] {suite}/{run.name}" + (f": dropped {', '.join(dropped)}" if dropped else ""), flush=True)
            copied.append(dst / suite / run.name)
    return copied


if __name__ == "__main__":
    main(sys.argv[1:])
