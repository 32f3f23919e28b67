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
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from semi_torchrl.utils.config import ConfigError, config_diff
from semi_torchrl.utils.io import write_json_atomic  # re-exported (stage markers use it)

__all__ = ["StageConfigError", "Stages", "write_json_atomic"]


class StageConfigError(ConfigError):
    """A finished stage of this run directory was made with a different config."""


def _plain(x: Any) -> Any:
    return json.loads(json.dumps(x))


class Stages:
    """Runs named stages of the run in ``out_dir``, reusing the finished ones."""

    def __init__(self, out_dir: str | os.PathLike, *, echo: bool = True) -> None:
        self.dir = Path(out_dir)
        self.marker_dir = self.dir / "stages"
        self.log_path = self.dir / "stages.jsonl"
        self.echo = echo
        self.timings: list[dict[str, Any]] = []  # this invocation: name, status, wall_s

    def marker(self, name: str) -> Path:
        return self.marker_dir / f"{name}.json"

    def done(self, name: str) -> dict[str, Any] | None:
        """The marker of a finished stage, or None."""
        path = self.marker(name)
        return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None

    def _log(self, name: str, status: str, **extra: Any) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        entry = {"stage": name, "status": status, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry, default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if status != "started":
            self.timings.append({"stage": name, "status": status, "wall_s": extra.get("wall_s", 0.0),
                                 "first_wall_s": extra.get("first_wall_s")})
        if self.echo:
            wall = f" in {extra['wall_s']:.1f} s" if "wall_s" in extra and status != "reused" else ""
            print(f"[stage] {name}: {status}{wall}", flush=True)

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
        """``fn()``'s JSON-able result, from the marker if this stage already finished."""
        config = _plain(config)
        m = self.check(name, config)
        if m is not None:
            self._log(name, "reused", wall_s=0.0, first_wall_s=m.get("wall_s"))
            return m["result"]
        self._log(name, "started")
        t0 = time.perf_counter()
        try:
            result = _plain(fn())
        except BaseException as err:
            status = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
            self._log(name, status, wall_s=time.perf_counter() - t0, error=f"{type(err).__name__}: {err}"[:500])
            raise
        wall = time.perf_counter() - t0
        write_json_atomic(self.marker(name), {"stage": name, "config": config, "result": result,
                                              "wall_s": wall, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})
        self._log(name, "done", wall_s=wall)
        return result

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
