"""Closed-loop evaluation (paper §5.1): every method drives every route of every town once.

Why this shape:

* The policy sees exactly what it saw in training, built by TorchRL transforms on the env,
  never by ad-hoc state in a loop: ``cnn`` reads ``pixels``; latent methods get
  :class:`~semi_torchrl.transforms.VQEncode` (``latent [D, h, w]``); sequence methods
  (``sw``/``semi``/``dropout``) also get ``UnsqueezeTransform(-4)`` + ``CatFrames(N=n_s,
  dim=-4, padding="same")``, so ``latent`` is ``[n_s, D, h, w]`` = the last n_s frames,
  oldest first, with frame 0 repeated at an episode start (the training padding of
  :mod:`semi_torchrl.data.sequences`). Masking is training-only: no mask transform is built here.
* One test = one route seed driven from its reset until done or ``max_steps``, under
  ``torch.no_grad()`` and deterministic exploration. By default ``batch`` routes of a town run
  together in one ``SerialEnv`` (:mod:`semi_torchrl.evaluation.batched`: one encoder and policy
  call per step; an ended route's slot takes the next one), with the same per-route results as
  ``batch=1`` (``env.rollout(max_steps, policy, break_when_any_done=True)`` on a fresh env);
  ``parallel=True`` shards the routes over worker processes
  (:mod:`semi_torchrl.evaluation.workers`).
* A route on which the policy (or the env, e.g. ``ValueError`` on NaN actions) raises becomes
  ``RouteResult.failure(reason=...)`` and the evaluation goes on: one bad route must not
  lose hours of finished ones. ``KeyboardInterrupt`` still stops it.
* Each finished route is appended to a JSONL file at once (fsync); a re-run skips the
  routes already there (key: town, route, seed, method), so an interrupted evaluation resumes.
* ``BASELINES`` (:mod:`semi_torchrl.evaluation.baselines`: expert, zero, stop) are rows like
  any other.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import CatFrames, TransformedEnv, UnsqueezeTransform
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import step_mdp

from semi_torchrl.envs import make_env
from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW
from semi_torchrl.evaluation.baselines import (
    BASELINES,
    Baseline,
    constant_policy,
    stop_policy,
    zero_policy,
)
from semi_torchrl.evaluation.invariant import RowwiseVQEncode
from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.methods import DEFAULT_N_S, METHODS, Method, get_method
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE

__all__ = [
    "Baseline", "BASELINES", "EVAL_METHODS", "eval_transforms", "make_eval_env", "zero_policy",
    "stop_policy", "constant_policy", "reference_results", "policy_n_s", "prepare_policy",
    "expert_step",
]


EVAL_METHODS = (*METHODS, *BASELINES)
DEFAULT_BATCH = 8  # routes stepped together (benchmarks/results/bench_eval.md)
# each route encoded and acted on alone inside the batch (evaluation/invariant.py;
# benchmarks/results/evidence_batch_invariant.md)
DEFAULT_BATCH_INVARIANT = True


def reference_results(results: Sequence[RouteResult]) -> list[RouteResult] | None:
    """The expert's rows among ``results`` (``reference=`` of the report); None if absent."""
    ref = [r for r in results if r.method in BASELINES and BASELINES[r.method].reference]
    return ref or None


def _row(method: str) -> Method | Baseline:
    """The registry record of a learned method, or a baseline row."""
    if method in BASELINES:
        return BASELINES[method]
    if method in METHODS:
        return get_method(method)
    raise ValueError(f"unknown method {method!r}; valid: {', '.join(EVAL_METHODS)}")


def _reads_latent(method: str) -> bool:
    return isinstance(r := _row(method), Method) and r.needs_vqvae


def _is_sequence(method: str) -> bool:
    return isinstance(r := _row(method), Method) and r.needs_vqvae and r.sequence


def eval_transforms(method: str, vqvae: VQVAE | None = None, n_s: int = DEFAULT_N_S, *,
                    rowwise: bool = False, device: torch.device | None = None) -> list[Transform]:
    """The observation transforms ``method`` needs on top of ``make_env`` (no masking);
    ``rowwise``: each frame of a batch encoded alone (``evaluation.invariant``); ``device``: the
    encoder pinned there, its outputs back on the CPU (``evaluation.device``; None or the CPU:
    the transform as before)."""
    if not _reads_latent(method):
        return []
    if not isinstance(vqvae, VQVAE):
        raise ValueError(f"method {method!r} reads VQ-VAE latents: pass vqvae=<a trained VQVAE>")
    encode = RowwiseVQEncode if rowwise else VQEncode
    pin = device if device is not None and device.type != "cpu" else None
    ts: list[Transform] = [encode(vqvae.eval(), finetune=False, device=pin)]  # frozen at test time
    if _is_sequence(method):
        if isinstance(n_s, bool) or not isinstance(n_s, int) or n_s < 1:
            raise ValueError(f"n_s must be an int >= 1, got {n_s!r}")
        # CatFrames concatenates along an existing dim: add the time dim first so the result
        # is [n_s, D, h, w] rather than [n_s * D, h, w].
        ts += [
            UnsqueezeTransform(-4, in_keys=["latent"]),
            CatFrames(N=n_s, dim=-4, in_keys=["latent"], padding="same"),
        ]
    return ts


def make_eval_env(
    town: str,
    seed: int,
    *,
    method: str,
    vqvae: VQVAE | None = None,
    n_s: int = DEFAULT_N_S,
    split: str = "eval",
    device: torch.device | None = None,
    **env_options: Any,
) -> TransformedEnv:
    """``make_env(town, seed=seed, split="eval")`` plus the transforms ``method`` reads.

    ``seed`` must be an evaluation route seed (see ``eval_route_seeds``); ``method="expert"``
    turns on the env's privileged expert (``expert=True``). ``split="collect"``: a validation
    route instead, a collection seed of the training town (``evaluate_policy(route_seeds=)``).
    ``device``: where the encoder runs (``eval_transforms``).
    """
    row = _row(method)
    transforms = eval_transforms(method, vqvae, n_s, device=device)
    if isinstance(row, Baseline):
        env_options = {**env_options, **row.env_options}
    env = make_env(town, seed=seed, split=split, **env_options)
    env = TransformedEnv(env)
    for t in transforms:
        env.append_transform(t)
    return env


def _net(policy: Any) -> Any:
    return getattr(policy, "module", policy)


def policy_n_s(policy: Any) -> int | None:
    """The n_s a ``SEMIPolicy`` was built with (None: single frame or not a SEMIPolicy)."""
    shape = getattr(_net(policy), "in_shape", None)
    return int(shape[0]) if shape is not None and len(shape) == 4 else None


def _resolve_n_s(policy: Any, method: str, n_s: int | None) -> int:
    built = policy_n_s(policy) if _is_sequence(method) else None
    if n_s is None:
        return built or DEFAULT_N_S
    if built is not None and built != n_s:
        raise ValueError(f"the policy was built for n_s={built} frames, but n_s={n_s} was asked")
    return n_s


def prepare_policy(policy: Any, method: str, env: TransformedEnv) -> Any:
    """The module to roll out on ``env`` (``make_eval_env``'s): a baseline row is built here,
    a latent method's policy is switched to read ``latent``, and its input shape is checked
    against the env's (a mismatch is a ValueError naming both, not 50 failed routes)."""
    row = _row(method)
    if isinstance(row, Baseline):
        return row.make(env)
    if policy is None:
        raise ValueError(f"method {method!r} needs a policy")
    if row.needs_vqvae and hasattr(policy, "with_latent_key"):
        policy = policy.with_latent_key("latent")
    _check_shapes(policy, method, env)
    return policy


def _check_shapes(policy: Any, method: str, env: TransformedEnv) -> None:
    """A policy/env size mismatch is a configuration error, not 50 failed routes."""
    net = _net(policy)
    spec = env.observation_spec
    if not _reads_latent(method) and hasattr(net, "image_size"):
        got = tuple(spec["pixels"].shape[-2:])
        if got != tuple(net.image_size):
            raise ValueError(f"the cnn policy expects {net.image_size} images, the env gives {got}: "
                             "set bev_size to the training size")
    elif _reads_latent(method) and hasattr(net, "in_shape"):
        want = tuple(net.in_shape)
        got = tuple(spec["latent"].shape[env.batch_dims:])  # a batched (SerialEnv) spec has a batch dim
        if got != want:
            raise ValueError(f"the {method} policy expects latent {want}, the env gives {got}: "
                             "check bev_size, the VQ-VAE and n_s")


@contextlib.contextmanager
def _eval_mode(module: Any) -> Iterator[None]:
    """Eval mode during the rollout, the caller's train/eval flag restored afterwards."""
    was = getattr(module, "training", None)
    if isinstance(module, nn.Module):
        module.eval()
    try:
        yield
    finally:
        if isinstance(module, nn.Module) and was:
            module.train()


def expert_step(td: TensorDictBase, env: TransformedEnv, rng: np.random.Generator,
                noise: float) -> TensorDictBase | None:
    """Step ``env`` with the expert's action plus DART noise of std ``noise`` (clipped to the
    action box); the next step's tensordict, or None once the episode is done.

    The open-loop copycat probe (``semi_torchrl/evaluation/copycat.py``) lets
    the expert drive, so every policy beside it is asked on the states of the collection
    recipe, and whatever ``td["action"]`` a policy wrote is replaced by what was executed.
    """
    act = td["expert_action"].numpy() + rng.normal(0.0, noise, 3)
    td["action"] = torch.as_tensor(np.clip(act, ACTION_LOW, ACTION_HIGH).astype(np.float32))
    td = env.step(td)
    return None if td["next", "done"].item() else step_mdp(td)
