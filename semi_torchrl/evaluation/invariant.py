"""Batch-invariant evaluation: the encoder and the policy computed one route at a time inside a
batched step, so a route's floats do not depend on which routes share its batch.

Why (benchmarks/results/evidence_batch_invariant.md): at full model size the CPU kernels that
torch picks depend on the number of rows. The default VQ-VAE encoder gives other floats for 1 row,
for 2–15 and for 16 (oneDNN's 3×3 convolution, measured on an AVX2 host), and the policy's linear
layers give a row other floats when it falls in the last, partial block of 4 rows (the GEMM's
tail). The closed loop amplifies a 1e-6 difference into another drive: the trained default SEMI
policy drove 4 `central` routes differently at batch 1 than at batch 4 or 8 (another similarity,
speed and distance on every route, one collision a frame earlier). So, batched plainly, evaluation
results depend on ``batch``, on the worker count (it sets the batch width of each shard) and on
which routes are left when an interrupted evaluation resumes. The small models of the test suite
do not show it (their kernels do not change with the row count).

``batch_invariant=True`` (``evaluate_policy``, ``eval.batch_invariant``) keeps the batched
env stepping and computes each row alone, with the shapes one-at-a-time evaluation uses (no
batch dim), so every route's results are one-at-a-time evaluation's, bit for bit, whatever the
batch, the workers or the resume (tested at full size in ``tests/test_batched_eval.py``). Not
covered: the host's kernel ISA and the torch thread count, which choose the kernels too. Cost:
the encoder 1.5×, the policy network 3.6× their batched time at 8 routes: 0.90× the plain
batch's frames/s (``bench_eval``'s ``invariant`` variant, batch 8; 0.85× when the actor got
each row as a tensordict; 0.94–0.95× with the main job's conv-stem net,
benchmarks/results/bench_eval_recipes_net.md). The default (``evaluate_policy``, the recipes'
``eval`` section); results committed before it became so were computed batched and reproduce with
``batch_invariant=False``.

**Only the stepped rows are computed.** Once no route is pending, the batched loop
masks ended slots out of the step with TorchRL's ``"_step"`` mask, but the transforms and the
actor still get every row; batched plainly, one conv or GEMM call covers them anyway (and
dropping rows there would change the live rows' floats). Row by row, each dead row costs a
whole encoder and network call: at the tail of a shard whose last route drives on alone, 7 of
8 rows were such calls. Both classes read the mask (TorchRL leaves it in the step's input
tensordict) and skip the rows it masks out, writing zeros there (SerialEnv steps nothing
there and the loop records nothing); each stepped row's floats are unchanged, as it is computed
alone either way (tested: the same results, fewer calls). An actor that is not a plain
``TensorDictModule`` still runs on every row (which keys it writes is not known here).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor

from semi_torchrl.modules.transforms import VQEncode

__all__ = ["RowwiseVQEncode", "RowwiseActor"]


def live_rows(mask: Tensor | None, n: int) -> list[int]:
    """The rows of an ``n``-row batch that a partial step (TorchRL's ``"_step"`` mask) steps:
    all of them without a mask, with a mask of another size, or with one that steps none."""
    if mask is None or mask.numel() != n:
        return list(range(n))
    rows = mask.reshape(n).nonzero().flatten().tolist()
    return rows or list(range(n))


def _stack_rows(outs: dict[int, Tensor], n: int) -> Tensor:
    """``outs`` (row -> tensor) as an ``[n, ...]`` stack, zeros in the rows not computed."""
    if len(outs) == n:
        return torch.stack([outs[i] for i in range(n)])
    zero = torch.zeros_like(next(iter(outs.values())))
    return torch.stack([outs.get(i, zero) for i in range(n)])


class RowwiseVQEncode(VQEncode):
    """``VQEncode`` that encodes each ``[3, H, W]`` frame of a batch alone, the stepped rows
    only (module docstring)."""

    _live: Tensor | None = None  # the current step's "_step" mask, set by _step

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._live = tensordict.get("_step", None)
        try:
            return super()._step(tensordict, next_tensordict)
        finally:
            self._live = None

    def encode(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        if pixels.ndim <= 3:
            return super().encode(pixels)
        flat = pixels.reshape(-1, *pixels.shape[-3:])
        n, encode = flat.shape[0], super().encode
        pairs = {i: encode(flat[i]) for i in live_rows(self._live, n)}
        latent = _stack_rows({i: lat for i, (lat, _) in pairs.items()}, n)
        codes = _stack_rows({i: c for i, (_, c) in pairs.items()}, n)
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
        if not self.direct:  # every row: which keys such an actor writes is not known here
            td.update(torch.stack([self.actor(td[i]) for i in range(n)]))
            return td
        rows = live_rows(td.get("_step", None), n)  # our policies: the stepped rows only
        ins = [td.get(k) for k in self.actor.in_keys]
        outs = {i: self.actor.module(*(x[i] for x in ins)) for i in rows}
        outs = {i: o if isinstance(o, tuple) else (o,) for i, o in outs.items()}
        for j, key in enumerate(self.actor.out_keys):
            td.set(key, _stack_rows({i: o[j] for i, o in outs.items()}, n))
        return td
