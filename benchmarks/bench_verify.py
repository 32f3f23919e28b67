"""What integrity checking costs the main job: hashing at write, verification at read and reuse.

Every dataset commit records block hashes, every checkpoint a sidecar hash, every stage marker
its outputs' sizes and hashes; every read verifies (``cheap`` by default). The target is at
most 2 % of the main job's wall time. Why this is measured by timing the checks themselves and
not as the difference of two whole runs: on this 2-core host the same run's wall time drifts by
about 10 % within a run (``benchmarks/results/bench_eval.md``), five times the 2 % to resolve.

1. ``smoke``: the main job's smoke preset in this process, with every hashing and verification
   function timed where it is defined and wherever it was imported (outermost call only, so
   nested checks count once); then the same command again, every stage reused and verified.
   Columns: wall time, the seconds spent hashing/verifying, their share.
2. ``default scale``: a column file of the default dataset's pixel size (40211 frames of
   3 × 64 × 64 bytes), hashed block by block as its commits do (250-frame episodes), then
   verified ``cheap`` and ``full``, ``reps`` times each; from these and the committed default
   run's wall time (``benchmarks/results/semi_bc_default/timings.md``) the share at that scale.

    python benchmarks/bench_verify.py            # writes benchmarks/results/bench_verify.{json,md}
    python benchmarks/bench_verify.py reps=1 out=runs/bench
"""

from __future__ import annotations

import functools
import importlib.util
import inspect
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from semi_torchrl.utils.config import key_values  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FRAMES, FRAME_BYTES, EPISODE = 40211, 3 * 64 * 64, 250
DEFAULT_WALL_S = 1413.9  # the committed default run's stages, benchmarks/results/semi_bc_default/timings.md
USAGE = "python benchmarks/bench_verify.py [reps=3] [out=benchmarks/results] [name=bench_verify]"


class Clock:
    """Seconds spent in the timed functions, counting only the outermost timed call."""

    def __init__(self) -> None:
        self.seconds, self.calls, self._depth = 0.0, 0, 0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth:
                return fn(*args, **kwargs)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0
                self.calls += 1
                self._depth -= 1
        return timed


def _targets() -> list[Callable[..., Any]]:
    """The functions that hash or verify (every public one of utils.hashing, and the callers)."""
    from semi_torchrl.data import inspection, storage
    from semi_torchrl.trainers import checkpoint
    from semi_torchrl.utils import hashing, io

    fns = [f for n, f in vars(hashing).items() if inspect.isfunction(f) and f.__module__ == hashing.__name__]
    return fns + [io.size_and_sha256, storage.verify_dataset, checkpoint.verify_checkpoint,
                  inspection.check_finite_columns]


def instrument(clock: Clock) -> None:
    """Replace every target, in every loaded package module that holds it, by its timed twin."""
    import semi_torchrl.pipeline.stages  # noqa: F401  (load the main job's modules first)

    targets = {id(f): clock.wrap(f) for f in _targets()}
    for mod in [m for k, m in sys.modules.items() if k.startswith("semi_torchrl")]:
        for name, value in list(vars(mod).items()):
            if id(value) in targets:
                setattr(mod, name, targets[id(value)])


def bench_smoke(tmp: Path) -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location("semi_bc_recipe", ROOT / "recipes" / "semi_bc.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    clock = Clock()
    instrument(clock)
    rows = {}
    for label in ("first run", "rerun (every stage reused)"):
        clock.seconds = clock.calls = 0
        t0 = time.perf_counter()
        recipe.main(["--config-name", "smoke", f"out_dir={tmp / 'smoke'}", "progress=false"])
        wall = time.perf_counter() - t0
        rows[label] = {"wall_s": wall, "verify_s": clock.seconds, "calls": clock.calls,
                       "share": clock.seconds / wall}
    return rows


def bench_default_scale(tmp: Path, reps: int) -> dict[str, Any]:
    from semi_torchrl.data.storage import BLOCK_BYTES
    from semi_torchrl.utils.hashing import extend_block_hashes, first_mismatch, sample_blocks

    path = tmp / "pixels.memmap"
    size = DEFAULT_FRAMES * FRAME_BYTES
    with open(path, "wb") as f:  # incompressible bytes, as the BEV frames are not
        f.write(os.urandom(size))
    commit, cheap, full = [], [], []
    for _ in range(reps):
        t0, hashes, done = time.perf_counter(), [], 0
        while done < size:  # one commit per episode: the new blocks and the old partial one
            new = min(size, done + EPISODE * FRAME_BYTES)
            hashes = extend_block_hashes(path, hashes, done, new, BLOCK_BYTES)
            done = new
        commit.append(time.perf_counter() - t0)
        n = len(hashes)
        t0 = time.perf_counter()
        assert first_mismatch(path, hashes, size, BLOCK_BYTES, blocks=sample_blocks(n)) is None
        cheap.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        assert first_mismatch(path, hashes, size, BLOCK_BYTES) is None
        full.append(time.perf_counter() - t0)
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    return {"bytes": size, "blocks": n, "commit_hashing_s": med(commit), "cheap_verify_s": med(cheap),
            "full_verify_s": med(full)}


def main(argv: Sequence[str]) -> dict[str, Any]:
    keys = key_values(argv, {"reps": 3, "out": str(ROOT / "benchmarks" / "results"), "name": "bench_verify"},
                      "bench_verify", usage=USAGE)
    with tempfile.TemporaryDirectory(prefix="bench-verify-") as tmp:
        scale = bench_default_scale(Path(tmp), int(keys["reps"]))
        smoke = bench_smoke(Path(tmp))
    # the default job hashes its dataset once at commit and two DAgger datasets of 10k frames
    # each, and verifies cheaply at each of its ~10 dataset reads: an upper bound from the above
    pixels_share = scale["commit_hashing_s"] * (1 + 2 * 10_000 / DEFAULT_FRAMES) + 10 * scale["cheap_verify_s"]
    payload = {"meta": run_meta("benchmarks/bench_verify.py"), "smoke": smoke, "default_scale": scale,
               "default_estimate": {"verify_s": pixels_share, "wall_s": DEFAULT_WALL_S,
                                    "share": pixels_share / DEFAULT_WALL_S}}
    lines = ["# Integrity checking's cost in the main job", "",
             f"Command: `{payload['meta']['command']}`  ", f"Machine: {payload['meta']['machine']}", "",
             "## Smoke preset, in process (every hashing and verifying call timed)", "",
             "| run | wall (s) | hashing + verifying (s) | calls | share |", "|---|---|---|---|---|"]
    lines += [f"| {k} | {v['wall_s']:.1f} | {v['verify_s']:.3f} | {v['calls']} | {v['share']:.2%} |"
              for k, v in smoke.items()]
    lines += ["", "## Default scale (the pixel column of a 40211-frame dataset)", "",
              "| operation | s (median) |", "|---|---|",
              f"| block hashes at commit, 250-frame episodes ({scale['bytes'] / 2**20:.0f} MiB, "
              f"{scale['blocks']} blocks) | {scale['commit_hashing_s']:.3f} |",
              f"| verify cheap (16 blocks) | {scale['cheap_verify_s']:.4f} |",
              f"| verify full | {scale['full_verify_s']:.3f} |", "",
              f"Default main job, from these: about {pixels_share:.1f} s of {DEFAULT_WALL_S:.0f} s "
              f"({payload['default_estimate']['share']:.2%}; the dataset and two DAgger datasets hashed "
              "at commit, ten cheap reads; checkpoints are a few MB each, hashed in milliseconds)."]
    write_results(keys["out"], keys["name"], payload, lines)
    print("\n".join(lines))
    return payload


if __name__ == "__main__":
    main(sys.argv[1:])
