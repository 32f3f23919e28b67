"""Keep the process's torch thread count across TorchRL's multi-process collectors.

Why: ``MultiSyncCollector`` / ``MultiAsyncCollector`` (torchrl 0.14, ``_run_processes``) set the
*parent's* intra-op threads to ``max(1, threads - workers)`` when they start their workers and
never set them back. On 2 cores with 2 workers that leaves the main job's parent at 1 thread
for every stage after collection, so its VQ-VAE, encoding and BC ran at 1 thread although
``threads=2`` asked for 2 (found in the main job's timings: a 3000-step VQ-VAE took 586 s there
against ~310 s at 2 threads on the same data). While the workers drive, the parent only
commits episodes, so its thread count does not matter then; afterwards it must be the one the
run asked for.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["keep_torch_threads"]


@contextmanager
def keep_torch_threads() -> Iterator[int]:
    """Restore ``torch.get_num_threads()`` on exit (yields the count kept)."""
    n = torch.get_num_threads()
    try:
        yield n
    finally:
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
