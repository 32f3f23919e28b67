"""Resumable stages of one run directory (collect → train → ... → report).

Why: the main job runs for half an hour to days; a crash or Ctrl-C must not cost the stages
that already finished, and a re-run must not silently reuse results made with other
settings. So:

* A finished stage writes ``<run>/stages/<name>.json`` (atomically, see
  ``semi_torchrl.utils.io``) holding the config it ran with, its JSON result and its
  wall time.
  A re-run with the same config reuses the result without calling the stage; with a
  different config it stops with the differing keys (reusing would mix settings).
* An unfinished stage has no marker and simply runs again. The stage functions are
  written to restart cleanly: collection and training resume by themselves (dataset
  metadata, checkpoints), encoding rewrites its cache, evaluation skips finished routes.
* Every start, finish, reuse and failure is appended to ``<run>/stages.jsonl`` with a
  timestamp and the wall time: the stage timing log of the run across all invocations.
* A marker holds the paths of its result *relative to the run directory* (``paths`` lists
  where they are) and every reader resolves them against the directory it opened, so a run
  copied or moved elsewhere (``cp -a runs/x runs/y``) resumes from its own files. Paths
  outside the run directory (``dataset_dir=``, ``vqvae_checkpoint=``) are kept as given.
  A marker written before this (no ``format``) is read as it is, its paths used as recorded
  (right for a run that did not move), and rewritten in this form on that reuse; one whose
  paths point into another directory (a run copied before the upgrade) keeps pointing there:
  delete the copy's ``stages/`` markers of the stages to redo.
* A marker also records the files its result names (``files``: size, and sha256 for files up
  to ``HASH_LIMIT``: checkpoints, reports, route logs; dataset and latent memmaps by size).
  A reuse checks them first; a missing or damaged one *redoes* the stage (``redo`` in the log,
  the reason printed), its old outputs moved to ``stages/replaced/<name>/`` so the stage cannot
  resume from them, and every later stage that had finished is redone after it: its inputs
  are new. A stage is never reported ``reused`` on outputs that are not what it wrote.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from semi_torchrl.utils.config import ConfigError, DamagedFileError, config_diff
from semi_torchrl.utils.io import (  # write_json_atomic: re-exported
    size_and_sha256,
    write_json_atomic,
)

__all__ = ["HASH_LIMIT", "MARKER_FORMAT", "StageConfigError", "Stages", "register_dir_check", "write_json_atomic"]

MARKER_FORMAT = 2  # result paths relative to the run directory; output files recorded
# Files up to this size are hashed on every reuse (checkpoints are a few MB: milliseconds);
# larger ones (dataset and latent memmaps, GBs at paper scale) are checked by size only.
HASH_LIMIT = 64 << 20
Key = tuple[str | int, ...]
# A directory output holding one of these files is also checked by its own reader on reuse
# (a dataset by the hashes its commits recorded): registered by the layer that owns the format,
# since this leaf module imports nothing of the package.
_DIR_CHECKS: dict[str, Callable[[Path], None]] = {}


def register_dir_check(marker_file: str, check: Callable[[Path], None]) -> None:
    """On reuse, a stage output directory holding ``marker_file`` is also passed to
    ``check(dir)``, which raises ``DamagedFileError`` (one line) when the directory is damaged."""
    _DIR_CHECKS[marker_file] = check


class StageConfigError(ConfigError):
    """A finished stage of this run directory was made with a different config."""


def _plain(x: Any) -> Any:
    return json.loads(json.dumps(x))


def _strings(obj: Any, key: Key = ()) -> Iterator[tuple[Key, str]]:
    """Every string of a JSON value with where it sits (dict keys / list indices)."""
    if isinstance(obj, str):
        yield key, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _strings(v, (*key, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _strings(v, (*key, i))


def _get(obj: Any, key: Key) -> Any:
    for k in key:
        obj = obj[k]
    return obj


def _put(obj: Any, key: Key, value: str) -> None:
    for k in key[:-1]:
        obj = obj[k]
    obj[key[-1]] = value


def _files(root: Path) -> list[Path]:
    """``root`` itself, or the files under it (no temporaries of an atomic write)."""
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and not p.name.endswith(".tmp"))


def _record(path: Path) -> dict[str, Any]:
    size = path.stat().st_size
    return {"size": size, "sha256": size_and_sha256(path)[1]} if size <= HASH_LIMIT else {"size": size}


class Stages:
    """Runs named stages of the run in ``out_dir``, reusing the finished ones."""

    def __init__(self, out_dir: str | os.PathLike, *, echo: bool = True) -> None:
        self.dir = Path(out_dir)
        self.marker_dir = self.dir / "stages"
        self.log_path = self.dir / "stages.jsonl"
        self.echo = echo
        self.timings: list[dict[str, Any]] = []  # this invocation: name, status, wall_s
        self._redone: str | None = None  # the first stage this invocation redid: later ones follow
        self._claimed: set[Path] = set()  # run-relative outputs of the stages already passed

    def marker(self, name: str) -> Path:
        return self.marker_dir / f"{name}.json"

    def done(self, name: str) -> dict[str, Any] | None:
        """The marker of a finished stage, or None (its ``result`` as stored: run-relative paths;
        ``result(name)`` resolves them)."""
        path = self.marker(name)
        return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None

    def result(self, name: str) -> Any:
        """The result of a finished stage with its paths in this run directory, or None."""
        m = self.done(name)
        return None if m is None else self._resolved(m)

    def results(self) -> dict[str, Any]:
        """Every finished stage's result (``result``), by stage name."""
        return {p.stem: self.result(p.stem) for p in sorted(self.marker_dir.glob("*.json"))}

    def _resolved(self, m: dict[str, Any]) -> Any:
        result = _plain(m["result"])
        if m.get("format", 1) < 2:
            return result  # an older marker: its paths are used as recorded
        for key in m.get("paths", []):
            if not key:
                return str(self.dir / result)
            _put(result, tuple(key), str(self.dir / _get(result, tuple(key))))
        return result

    def _relative(self, result: Any) -> tuple[Any, list[Key]]:
        """``result`` with each string that names an existing path inside the run directory
        made relative to it, and where those strings are."""
        root = self.dir.resolve()
        stored, keys = _plain(result), []
        for key, value in list(_strings(stored)):
            try:
                p = Path(value)
                if not value or "\n" in value or not p.exists():
                    continue
                rel = p.resolve().relative_to(root)
            except (OSError, ValueError):  # not a path, or one outside the run directory
                continue
            if rel.parts:
                keys.append(key)
                if key:
                    _put(stored, key, rel.as_posix())
                else:
                    stored = rel.as_posix()
        return stored, keys

    def _problem(self, name: str, m: dict[str, Any]) -> str | None:
        """Why the finished stage ``name`` cannot be reused (None: it can)."""
        if self._redone is not None:
            return f"{self._redone} was redone before it"
        for rel, rec in (m.get("files") or {}).items():
            p = self.dir / rel
            if not p.is_file():
                return f"{rel} missing"
            size = p.stat().st_size
            if size != rec["size"]:
                return f"{rel} damaged (size {size} B, {rec['size']} B when the stage finished)"
            if "sha256" in rec and size_and_sha256(p)[1] != rec["sha256"]:
                return f"{rel} damaged (sha256 differs from when the stage finished)"
        for key in m.get("paths", []) if m.get("format", 1) >= 2 else []:
            d = self.dir / _get(m["result"], tuple(key))
            for marker_file, check in _DIR_CHECKS.items():
                if d.is_dir() and (d / marker_file).is_file():
                    try:
                        check(d)
                    except DamagedFileError as err:  # other errors (a format this code cannot read) stop the run
                        return str(err)
        return None

    def _set_aside(self, name: str, m: dict[str, Any]) -> list[str]:
        """Move the outputs of stage ``name`` (its result's run-relative paths that no earlier
        stage of this invocation claimed, each with a checkpoint's sidecar) to
        ``stages/replaced/<name>/``, so the redo cannot resume from them."""
        aside = self.marker_dir / "replaced" / name
        shutil.rmtree(aside, ignore_errors=True)
        moved = []
        for key in m.get("paths", []) if m.get("format", 1) >= 2 else []:
            rel = Path(_get(m["result"], tuple(key)))
            if any(rel == c or c in rel.parents for c in self._claimed):
                continue  # e.g. a retrained candidate names its round's dataset: not its own
            for src in (self.dir / rel, self.dir / rel.with_name(rel.name + ".json")):
                if src.exists():
                    dest = aside / src.relative_to(self.dir)
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(src, dest)
                    moved.append(src.relative_to(self.dir).as_posix())
        return moved

    def _claim(self, m: dict[str, Any]) -> None:
        if m.get("format", 1) >= 2:
            self._claimed |= {Path(_get(m["result"], tuple(k))) for k in m.get("paths", [])}

    def forget_outputs(self, paths: list[Path]) -> None:
        """Stop verifying the files under ``paths`` (deleted on purpose, e.g. a finished run's
        DAgger round data): the markers that recorded them no longer expect them."""
        rels = [Path(p).resolve().relative_to(self.dir.resolve()) for p in paths]
        for marker in sorted(self.marker_dir.glob("*.json")):
            m = json.loads(marker.read_text(encoding="utf-8"))
            files = m.get("files") if isinstance(m, dict) else None
            if not files:
                continue
            kept = {f: r for f, r in files.items() if not any(Path(f) == d or d in Path(f).parents for d in rels)}
            if kept != files:
                write_json_atomic(marker, m | {"files": kept})

    def _log(self, name: str, status: str, **extra: Any) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        entry = {"stage": name, "status": status, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry, default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if status not in ("started", "redo"):
            self.timings.append({"stage": name, "status": status, "wall_s": extra.get("wall_s", 0.0),
                                 "first_wall_s": extra.get("first_wall_s")})
        if self.echo:
            wall = f" in {extra['wall_s']:.1f} s" if "wall_s" in extra and status != "reused" else ""
            why = f": {extra['reason']}" if status == "redo" else ""
            print(f"[stage] {name}: {status}{why}{wall}", flush=True)

    def check(self, name: str, config: dict[str, Any]) -> dict[str, Any] | None:
        """The marker if ``name`` finished with ``config``; None if unfinished; else raise."""
        m = self.done(name)
        if m is not None and m.get("config") != _plain(config):
            diff = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in config_diff(m.get("config"), _plain(config)))
            raise StageConfigError(
                f"stage {name!r} of {self.dir} already finished with a different config "
                f"({diff}). Use a new out_dir, or delete {self.marker(name)} (and the markers "
                "of the later stages) to redo it."
            )
        return m

    def run(self, name: str, fn: Callable[[], Any], *, config: dict[str, Any]) -> Any:
        """``fn()``'s JSON-able result, from the marker if this stage already finished and its
        output files are as it wrote them; otherwise ``fn()`` runs (again)."""
        config = _plain(config)
        m = self.check(name, config)
        if m is not None:
            problem = self._problem(name, m)
            if problem is None:
                if m.get("format", 1) < 2:  # upgraded in place: from now on it is verified and can move
                    m = self._write_marker(name, config, m["result"], m.get("wall_s", 0.0), m.get("finished"))
                self._claim(m)
                self._log(name, "reused", wall_s=0.0, first_wall_s=m.get("wall_s"))
                return self._resolved(m)
            moved = self._set_aside(name, m)
            self.marker(name).unlink()  # from here on an unfinished stage (a crash now: it runs again)
            self._log(name, "redo", reason=problem, set_aside=moved)
            self._redone = self._redone or name
        self._log(name, "started")
        t0 = time.perf_counter()
        try:
            result = _plain(fn())
        except BaseException as err:
            status = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
            self._log(name, status, wall_s=time.perf_counter() - t0, error=f"{type(err).__name__}: {err}"[:500])
            raise
        wall = time.perf_counter() - t0
        self._claim(self._write_marker(name, config, result, wall))
        self._log(name, "done", wall_s=wall)
        return result

    def _write_marker(self, name: str, config: dict[str, Any], result: Any, wall: float,
                      finished: str | None = None) -> dict[str, Any]:
        """The marker of a finished stage: its result with run-relative paths and the files they name."""
        stored, keys = self._relative(result)
        files = {f.relative_to(self.dir).as_posix(): _record(f)
                 for key in keys for f in _files(self.dir / (_get(stored, key) if key else stored))}
        marker = {"format": MARKER_FORMAT, "stage": name, "config": config, "result": stored,
                  "paths": [list(k) for k in keys], "files": files, "wall_s": wall,
                  "finished": finished or time.strftime("%Y-%m-%dT%H:%M:%S")}
        write_json_atomic(self.marker(name), marker)
        return marker

    def timing_table(self) -> str:
        """Markdown table of this invocation's stages (reused ones show their first wall time)."""
        rows = ["| stage | status | wall (s) | when it ran (s) |", "|---|---|---|---|"]
        total = 0.0
        for t in self.timings:
            first = t.get("first_wall_s")
            rows.append(f"| {t['stage']} | {t['status']} | {t['wall_s']:.1f} | "
                        f"{'' if first is None else f'{first:.1f}'} |")
            total += t["wall_s"]
        rows.append(f"| total | | {total:.1f} | |")
        return "\n".join(rows)
