"""Closed-loop evaluation (paper §5.1): every method drives every route of every town once.

Why this shape:

* The policy sees exactly what it saw in training, built by TorchRL transforms on the env,
  never by ad-hoc state in a loop: ``cnn`` reads ``pixels``; latent methods get
  :class:`~semi_torchrl.transforms.VQEncode` (``latent [D, h, w]``); sequence methods
  (``sw``/``semi``/``dropout``) also get ``UnsqueezeTransform(-4)`` + ``CatFrames(N=n_s,
  dim=-4, padding="same")``, so ``latent`` is ``[n_s, D, h, w]`` = the last n_s frames,
  oldest first, with frame 0 repeated at an episode start (the training padding of
  :mod:`semi_torchrl.data.sequences`). Masking is training-only: no mask transform is built here.
* One test = ``env.rollout(max_steps, policy, break_when_any_done=True)`` on a fresh env of
  the route's seed, under ``torch.no_grad()`` and deterministic exploration.
* A route on which the policy (or the env, e.g. ``ValueError`` on NaN actions) raises becomes
  ``RouteResult.failure(reason=...)`` and the evaluation goes on: one bad route must not
  lose hours of finished ones. ``KeyboardInterrupt`` still stops it.
* Each finished route is appended to a JSONL file at once (fsync); a re-run skips the
  routes already there (key: town, route, seed, method), so an interrupted evaluation resumes.
* ``BASELINES``: ``expert`` (upper bound, privileged; its distances are the route-completion
  reference, ``reference_results``), ``zero`` (always ``[0, 0, 0]``, the floor a trained
  policy must clearly beat) and ``stop`` (always full brake ``[0, 1, 0]``: it never crashes
  and survives every frame, so it shows what the paper's metrics reward and the driving score
  does not) are rows like any other.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import MappingProxyType
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import CatFrames, ParallelEnv, TransformedEnv, UnsqueezeTransform
from torchrl.envs.transforms import Compose, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl._utils.io import atomic_write
from semi_torchrl.envs import make_env
from semi_torchrl.envs.expert import make_expert
from semi_torchrl.envs.towns import eval_route_seeds, get_town
from semi_torchrl.evaluation.metrics import RouteResult, route_metrics
from semi_torchrl.evaluation.report import append_route_result, load_results
from semi_torchrl.methods import DEFAULT_N_S, METHODS, Method, get_method
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE

__all__ = [
    "Baseline", "BASELINES", "EVAL_METHODS", "eval_transforms", "make_eval_env", "zero_policy",
    "stop_policy", "constant_policy", "reference_results", "policy_n_s", "evaluate_policy",
]


class _Constant(nn.Module):
    def __init__(self, action: Sequence[float]):
        super().__init__()
        self.register_buffer("action", torch.as_tensor(action, dtype=torch.float32).reshape(3))

    def forward(self, speed: torch.Tensor) -> torch.Tensor:
        return self.action.to(speed.device).expand(*speed.shape[:-1], 3).clone()


def constant_policy(action: Sequence[float]) -> TensorDictModule:
    """Always the same ``[throttle, brake, steer]``, whatever it sees."""
    return TensorDictModule(_Constant(action), in_keys=["speed"], out_keys=["action"])


def zero_policy() -> TensorDictModule:
    """Always ``[throttle, brake, steer] = [0, 0, 0]`` (the ego coasts straight on)."""
    return constant_policy((0.0, 0.0, 0.0))


def stop_policy() -> TensorDictModule:
    """Always full brake ``[0, 1, 0]``: the ego stops and stays put."""
    return constant_policy((0.0, 1.0, 0.0))


@dataclass(frozen=True)
class Baseline:
    """A reference row that is not trained: its policy is built from the env."""

    name: str
    description: str
    make: Callable[[TransformedEnv], TensorDictModule]
    env_options: Mapping[str, Any] = field(default_factory=dict)
    reference: bool = False  # its distance_m is every route's completion denominator


BASELINES: Mapping[str, Baseline] = MappingProxyType({
    "expert": Baseline("expert", "the privileged scripted expert (upper bound)", make_expert,
                       {"expert": True}, reference=True),
    "zero": Baseline("zero", "always [0, 0, 0]: the floor a policy must clearly beat",
                     lambda env: zero_policy()),
    "stop": Baseline("stop", "always full brake [0, 1, 0]: never crashes, never arrives",
                     lambda env: stop_policy()),
})
EVAL_METHODS = (*METHODS, *BASELINES)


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


def eval_transforms(method: str, vqvae: VQVAE | None = None, n_s: int = DEFAULT_N_S) -> list[Transform]:
    """The observation transforms ``method`` needs on top of ``make_env`` (no masking)."""
    if not _reads_latent(method):
        return []
    if not isinstance(vqvae, VQVAE):
        raise ValueError(f"method {method!r} reads VQ-VAE latents: pass vqvae=<a trained VQVAE>")
    ts: list[Transform] = [VQEncode(vqvae.eval(), finetune=False)]  # frozen at test time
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
    **env_options: Any,
) -> TransformedEnv:
    """``make_env(town, seed=seed, split="eval")`` plus the transforms ``method`` reads.

    ``seed`` must be an evaluation route seed (see ``eval_route_seeds``); ``method="expert"``
    turns on the env's privileged expert (``expert=True``).
    """
    row = _row(method)
    transforms = eval_transforms(method, vqvae, n_s)
    if isinstance(row, Baseline):
        env_options = {**env_options, **row.env_options}
    env = make_env(town, seed=seed, split="eval", **env_options)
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


def _prepare_policy(policy: Any, method: str, env: TransformedEnv) -> Any:
    """The module to roll out: baselines are built here; latent methods read ``latent``."""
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
        got = tuple(spec["latent"].shape[env.batch_dims:])  # a ParallelEnv spec has a batch dim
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


def _frames_done(env: Any) -> int:
    """Steps the underlying DrivingEnv took (for a failure record); 0 if unknown."""
    try:
        return int(env.base_env._env.steps)
    except AttributeError:
        return 0


def _failure(town: str, route: int, seed: int, label: str, err: BaseException, frames: int) -> RouteResult:
    reason = f"{type(err).__name__}: {err}".strip()
    return RouteResult.failure(town=town, route=route, seed=seed, method=label,
                               reason=reason[:500], frames=frames)


def _run_route(
    policy: Any, *, method: str, label: str, town: str, route: int, route_seed: int,
    seed: int, max_steps: int, vqvae: VQVAE | None, n_s: int, env_options: dict,
) -> RouteResult:
    """One test; any exception of the policy, env or metrics becomes a recorded failure."""
    env = make_eval_env(town, route_seed, method=method, vqvae=vqvae, n_s=n_s,
                        max_steps=max_steps, **env_options)
    try:
        actor = _prepare_policy(policy, method, env)
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                td = env.rollout(max_steps, actor, break_when_any_done=True)
            return route_metrics(td, town=town, route=route, method=label, seed=seed,
                                 route_seed=route_seed, max_steps=max_steps)
        except Exception as err:  # noqa: BLE001  (any policy bug is a failed route)
            return _failure(town, route, seed, label, err, _frames_done(env))
    finally:
        env.close()


def _run_parallel(
    policy: Any, *, method: str, label: str, town: str, routes: Sequence[tuple[int, int]],
    seed: int, max_steps: int, vqvae: VQVAE | None, n_s: int, env_options: dict,
) -> list[RouteResult] | None:
    """Several routes of a town in one ``ParallelEnv`` (workers simulate, the parent runs the
    policy batched). Returns None when the batch raised: the caller re-runs its routes one by
    one so each failure is attributed to its own route."""
    row = _row(method)
    opts = {**env_options, "max_steps": max_steps,
            **(row.env_options if isinstance(row, Baseline) else {})}
    fns = [partial(make_env, town, seed=s, split="eval", **opts) for _, s in routes]
    penv = ParallelEnv(len(fns), fns)
    env = TransformedEnv(penv, Compose(*eval_transforms(method, vqvae, n_s)))
    try:
        actor = _prepare_policy(policy, method, env)
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                # Partial steps: a finished route stops stepping while the others go on.
                td = env.rollout(max_steps, actor, break_when_any_done=False, break_when_all_done=True)
            return [route_metrics(td[k], town=town, route=i, method=label, seed=seed,
                                  route_seed=rs, max_steps=max_steps)
                    for k, (i, rs) in enumerate(routes)]
        except Exception:  # noqa: BLE001
            return None
    finally:
        env.close(raise_if_closed=False)  # workers start lazily: may never have started


def _repair_jsonl(path: Path) -> None:
    """Drop a torn last line (interrupted write) so appending keeps the file valid JSONL."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data[: data.rfind(b"\n") + 1]
        warnings.warn(f"{path}: dropping a truncated last line", stacklevel=3)
        atomic_write(path, keep)


def evaluate_policy(
    policy: Any,
    *,
    method: str,
    towns: Sequence[str],
    num_routes: int = 10,
    max_steps: int | None = None,
    vqvae: VQVAE | None = None,
    n_s: int | None = None,
    seeds: Sequence[int] = (0,),
    env_options: dict | None = None,
    jsonl_path: str | os.PathLike | None = None,
    parallel: bool = False,
    num_workers: int = 2,
    label: str | None = None,
    retry_failed: bool = False,
) -> list[RouteResult]:
    """Evaluate one method on ``num_routes`` routes of each town; one ``RouteResult`` per test.

    Args:
        policy: a TensorDict policy (``make_policy``/``load_policy``), or a sequence of them,
            one per entry of ``seeds`` (training seeds). Ignored for the ``BASELINES``.
        method: one of ``EVAL_METHODS``; decides the env transforms.
        max_steps: episode cap (None: each town's own ``max_steps``).
        n_s: frames per sequence (None: the policy's own n_s, else 4).
        seeds: training seeds of the policies, recorded as ``RouteResult.seed`` (the
            method-seed dimension of the CIs).
        env_options: more ``make_env`` options (``bev_size``, ``confounded``, ``density``...).
        jsonl_path: stream results here; routes already in it are skipped (resume) and
            returned as loaded. ``retry_failed`` re-runs recorded failures.
        parallel: run up to ``num_workers`` routes of a town at once in a ``ParallelEnv``.
        label: the name in the results (default ``method``).
    """
    _row(method)  # a clear error for an unknown method, before any env is built
    label = label or method
    env_options = dict(env_options or {})
    if "max_steps" in env_options:
        raise ValueError("pass max_steps as an argument, not in env_options")
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds) or not seeds:
        raise ValueError(f"seeds must be distinct training seeds, got {seeds}")
    if method in BASELINES:
        policies: list[Any] = [None] * len(seeds)
    elif isinstance(policy, (list, tuple)):
        policies = list(policy)
    else:
        policies = [policy]
    if len(policies) != len(seeds):
        raise ValueError(f"got {len(policies)} policies for {len(seeds)} seeds; give one per seed")
    towns = list(towns)
    for t in towns:
        get_town(t)
    path = Path(jsonl_path) if jsonl_path is not None else None
    done: dict[tuple, RouteResult] = {}
    if path is not None and path.exists():
        _repair_jsonl(path)
        done = {r.key: r for r in load_results(path) if not (retry_failed and r.failed)}

    results: list[RouteResult] = []

    def finish(r: RouteResult) -> None:
        if path is not None:
            append_route_result(path, r)
        results.append(r)

    for town in towns:
        cap = max_steps if max_steps is not None else get_town(town).max_steps
        route_seeds = eval_route_seeds(town, num_routes)
        for seed, pol in zip(seeds, policies, strict=True):
            k_ns = _resolve_n_s(pol, method, n_s) if _is_sequence(method) else DEFAULT_N_S
            kw = dict(method=method, label=label, town=town, seed=seed, max_steps=cap,
                      vqvae=vqvae, n_s=k_ns, env_options=env_options)
            todo = []
            for i, rs in enumerate(route_seeds):
                key = (town, i, seed, label)
                if key in done:
                    results.append(done[key])
                else:
                    todo.append((i, rs))
            with _eval_mode(pol):
                if parallel and len(todo) > 1:
                    for b in range(0, len(todo), max(1, num_workers)):
                        batch = todo[b : b + max(1, num_workers)]
                        out = _run_parallel(pol, routes=batch, **kw) if len(batch) > 1 else None
                        if out is None:
                            out = [_run_route(pol, route=i, route_seed=rs, **kw) for i, rs in batch]
                        for r in out:
                            finish(r)
                else:
                    for i, rs in todo:
                        finish(_run_route(pol, route=i, route_seed=rs, **kw))
    return results
