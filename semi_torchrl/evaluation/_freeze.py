"""Imported last by the worker pool's forkserver (``workers._PRELOAD``): ``gc.freeze()``.

Why: the forkserver imports torch, tensordict, torchrl and highway-env once (``workers``), and
when the driver exits, the server's interpreter tore all of that down with its garbage
collections: 2.5-3.8 s of one core after the user's command had returned
(``benchmarks/results/bench_eval_e2e.md``, "after the exit"). Frozen, the imported objects are
never scanned again, neither at that exit nor by the collections of the workers forked from the
server, whose pages stay shared with it. It is what ``recipes/evaluate.py`` does for its own
exit. Importing this module anywhere else freezes that process's objects too: nothing else
imports it.
"""

import gc

gc.freeze()
