"""Batch-invariant evaluation: the encoder and the policy computed one route at a time inside a
batched step, so a route's floats do not depend on which routes share its batch.

Why (session 29, DESIGN.md): at full model size the CPU kernels that torch picks depend on the
number of rows. The default VQ-VAE encoder gives other floats for 1 row, for 2–15 and for 16
(oneDNN's 3×3 convolution, measured on an AVX2 host), and the policy's linear layers give a row
other floats when it falls in the last, partial block of 4 rows (the GEMM's tail). The closed
loop amplifies a 1e-6 difference into another drive: the trained default SEMI policy drove 4
`central` routes differently at batch 1 than at batch 4 or 8 (another similarity, speed and
distance on every route, one collision a frame earlier). So, batched plainly, evaluation
results depend on ``batch``, on the worker count (it sets the batch width of each shard) and on
which routes are left when an interrupted evaluation resumes. The small models of the test suite do
not show it (their kernels do not change with the row count).

``batch_invariant=True`` (``evaluate_policy``, ``eval.batch_invariant``) keeps the batched
env stepping and computes each row alone, with the shapes one-at-a-time evaluation uses (no
batch dim), so every route's results are one-at-a-time evaluation's, bit for bit, whatever the
batch, the workers or the resume (tested at full size in ``tests/test_batched_eval.py``). Not
covered: the host's kernel ISA and the torch thread count, which choose the kernels too. Cost:
the encoder 1.5×, the policy network 3.6× their batched time at 8 routes: 0.90× the plain
batch's frames/s (``bench_eval``'s ``invariant`` variant, batch 8; 0.85× when the actor got
each row as a tensordict; 0.94–0.95× with the main job's conv-stem net, session 30). The default
since session 30 (``evaluate_policy``, the recipes' ``eval`` section); results committed before
it were computed batched and reproduce with ``batch_invariant=False``.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor

from semi_torchrl.modules.transforms import VQEncode

__all__ = ["RowwiseVQEncode", "RowwiseActor"]


class RowwiseVQEncode(VQEncode):
    """``VQEncode`` that encodes each ``[3, H, W]`` frame of a batch alone (module docstring)."""

    def encode(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        if pixels.ndim <= 3:
            return super().encode(pixels)
        flat = pixels.reshape(-1, *pixels.shape[-3:])
        encode = super().encode
        pairs = [encode(p) for p in flat]
        latent = torch.stack([lat for lat, _ in pairs])
        codes = torch.stack([c for _, c in pairs])
        lead = pixels.shape[:-3]
        return latent.reshape(*lead, *latent.shape[1:]), codes.reshape(*lead, *codes.shape[1:])


class RowwiseActor:
    """Runs ``actor`` on each row of a 1-D batched tensordict alone, with the inputs one-at-a-time
    evaluation gives it (a row without the batch dim), and writes the rows' outputs back.

    A plain ``TensorDictModule`` (our policies) is called on its module directly, row by row:
    the same ``module(*inputs)`` call its ``forward`` makes on an unbatched tensordict, without
    indexing and re-stacking every key of the tensordict (which cost more than the rows'
    network calls). Any other actor gets each row as an unbatched tensordict."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor
        self.direct = isinstance(actor, TensorDictModule) and type(actor).forward is TensorDictModule.forward

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims == 0:
            return self.actor(td)
        if td.batch_dims != 1:
            raise ValueError(f"RowwiseActor needs a 1-D batch, got batch size {tuple(td.batch_size)}")
        n = td.shape[0]
        if not self.direct:
            td.update(torch.stack([self.actor(td[i]) for i in range(n)]))
            return td
        ins = [td.get(k) for k in self.actor.in_keys]
        outs = [self.actor.module(*(x[i] for x in ins)) for i in range(n)]
        outs = [o if isinstance(o, tuple) else (o,) for o in outs]
        for j, key in enumerate(self.actor.out_keys):
            td.set(key, torch.stack([o[j] for o in outs]))
        return td
