"""DAgger rounds (Ross et al., 2011): the trained policy drives, the expert labels what it sees.

Why (docs/DESIGN.md, "Training and DAgger"): behaviour cloning on the expert's own states leaves
the policy without labels for the states *it* drives into. Our policies stall behind cars that
have moved on and rear-end cars they close in on too fast, states the expert never visits
(benchmarks/results/crash_diagnosis.md), and DART noise or recovery perturbations cover them only
near the expert's path. One round here: the policy drives ``frames`` frames of collection-seed
episodes (never an evaluation route) with its own actions (β = 0), the privileged expert running
in the env labels every frame (``expert_action``, ``expert_state``), and the next policy is
trained on those episodes plus every episode of the source dataset. Measured in ``central`` with
the conv-stem SEMI policy (3 seeds × 10 routes): DS 20.2 without, 45.8 after one round, 64.5 after
two, 63.2 after three. The policy drives on ``num_workers`` TorchRL collector processes, the
collection's own episode schedule and in-order commits (``data/collection.py``), so the dataset
does not depend on the number of workers.

The new dataset is a normal dataset directory (``DatasetWriter``: episode commits, resumable
after an interruption): the policy's episodes first, then the source's episodes in their order,
so the held-out split (the last episodes) is still the source's last expert episodes and the
validation loss stays comparable across rounds. Not the paper's method (pure BC); the
``paper`` preset turns it off.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.data.collection import (  # the collection's own machinery, shared on purpose
    _commit_in_order,
    _episode_frames,
    _local_collector,
    _worker_starts,
    make_collect_env,
)
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import (
    FRAME_KEYS,
    OPTIONAL_FRAME_KEYS,
    DatasetInfo,
    DatasetWriter,
    load_dataset,
    read_metadata,
)
from semi_torchrl.distributed.backend import check_backend
from semi_torchrl.evaluation.rollout import eval_transforms, prepare_policy
from semi_torchrl.methods import WithRegistry
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers.latents import _sha256
from semi_torchrl.utils.threads import keep_torch_threads

__all__ = ["drive_and_label"]


def _dagger_env(towns: Sequence[str], *, method: str, vqvae: VQVAE | None, n_s: int, **options: Any):
    """One worker's env: the collection's episode schedule (``make_collect_env``: episode ``g``
    is collection seed ``episode_seed(seed, g)``) plus the transforms the policy reads."""
    env = TransformedEnv(make_collect_env(towns, **options))
    for t in eval_transforms(method, vqvae, n_s):
        env.append_transform(t)
    return env


def _drive(writer: DatasetWriter, policy: Any, keys: Sequence[str], *, towns: Sequence[str], method: str,
           vqvae: VQVAE | None, n_s: int, frames: int, seed: int, episode_len: int,
           env_options: dict[str, Any], num_workers: int, progress: bool, backend: str = "local",
           ray: Any = None) -> None:
    """Phase 1: the policy drives until ``frames`` are committed, on ``num_workers`` TorchRL
    collector processes (or, ``backend="ray"``, on ``ray.num_workers`` Ray actors each running
    a TorchRL collector), episodes committed in episode order (as ``collect`` does, so the
    dataset depends neither on the number of workers nor on the backend)."""
    opts = {**env_options, "max_steps": episode_len, "single_thread": num_workers > 1 or backend == "ray"}

    def env_fn_of(start: int, stride: int) -> Any:
        # WithRegistry: a worker process also knows the driver's user towns and methods
        return WithRegistry(partial(_dagger_env, towns, method=method, vqvae=vqvae, n_s=n_s, seed=seed,
                                    start=start, stride=stride, **opts))

    with keep_torch_threads():  # a worker's env sets one torch thread; the probe runs here
        probe = env_fn_of(0, 1)()
        actor = prepare_policy(policy, method, probe)  # reads `latent`; shapes checked once
        probe.close()
    if check_backend(backend) == "ray":
        from semi_torchrl.distributed.ray import RayOptions
        from semi_torchrl.distributed.ray_collection import drive_ray

        ray = RayOptions.of(ray)
        drive_ray(writer, env_fn_of, actor, num_workers=ray.num_workers, frames=frames, seed=seed,
                  progress=progress, frames_per_batch=episode_len + 1, options=ray, keys=keys)
        return
    env_fns = [env_fn_of(start, num_workers) for start in _worker_starts(writer.episodes, num_workers)]
    with (_local_collector(env_fns, actor, episode_len + 1) as collector, torch.no_grad(),
          set_exploration_type(ExplorationType.DETERMINISTIC)):
        rows = (_episode_frames(td).select(*keys) for td in collector)
        _commit_in_order(writer, rows, frames=frames, seed=seed, num_workers=num_workers,
                         progress=progress, on_episode=None)


def _source_record(source_dir: str | Path, out_dir: str | Path) -> str:
    """The source dataset as the round's dataset records it: relative to the round's dataset, so
    a run directory copied or moved with both resumes an interrupted round; a round begun before
    that recorded the absolute path, which is kept while it names the same directory."""
    source = Path(source_dir).resolve()
    meta = Path(out_dir) / "dataset.json"
    if meta.is_file():
        stored = (read_metadata(out_dir).get("config") or {}).get("dagger", {}).get("source")
        if stored == str(source):
            return stored
    return os.path.relpath(source, Path(out_dir).resolve())


def drive_and_label(
    source_dir: str | Path,
    out_dir: str | Path,
    policy: Any,
    *,
    method: str,
    policy_checkpoint: str | Path,
    vqvae: VQVAE | None,
    frames: int,
    seed: int,
    episode_len: int = 250,
    n_s: int = 4,
    env_options: dict[str, Any] | None = None,
    num_workers: int = 1,
    progress: bool = True,
    backend: str = "local",
    ray: Any = None,
) -> DatasetInfo:
    """One DAgger round's dataset at ``out_dir``: ≥ ``frames`` policy-driven, expert-labelled
    frames, then every episode of ``source_dir``. Re-running resumes (same arguments; the
    policy is identified by its checkpoint's hash). ``backend="ray"`` drives on Ray actors
    (``ray``: ``RayOptions`` or its config section); the dataset is the local one."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"dagger frames must be a positive int, got {frames!r}")
    for name, v in (("episode_len", episode_len), ("num_workers", num_workers)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"dagger {name} must be a positive int, got {v!r}")
    rb, src = load_dataset(source_dir)
    src_frames, src_meta = frames_view(rb), read_metadata(source_dir)
    keys = [*FRAME_KEYS, *(k for k in OPTIONAL_FRAME_KEYS if k in src_frames.keys())]
    towns, env_options = list(src.towns), dict(env_options or {})
    config = {"towns": towns, "frames": src.frames + frames, "seed": int(seed),
              "dagger": {"source": _source_record(source_dir, out_dir), "source_frames": src.frames,
                         "policy": _sha256(Path(policy_checkpoint))[:16], "method": method, "frames": frames,
                         "episode_len": episode_len, "n_s": n_s, "env_options": env_options}}
    eps = src_frames.get("episode")
    starts = torch.nonzero(torch.diff(eps, prepend=eps[:1] - 1)).flatten().tolist() + [eps.numel()]
    longest = max(b - a for a, b in zip(starts[:-1], starts[1:], strict=True))
    writer = DatasetWriter(out_dir, config, max_episode_len=max(episode_len, longest))
    meta = read_metadata(out_dir)
    n_pol, pol_frames, crashed = (int(meta.get(k, 0)) for k in ("policy_episodes", "policy_frames",
                                                                  "policy_crashed"))
    if "policy_episodes" not in meta:  # phase 1 not finished, or finished but nothing copied yet
        _drive(writer, policy, keys, towns=towns, method=method, vqvae=vqvae, n_s=n_s, frames=frames,
               seed=seed, episode_len=episode_len, env_options=env_options, num_workers=num_workers,
               progress=progress, backend=backend, ray=ray)
        f = frames_view(load_dataset(out_dir)[0])
        n_pol, pol_frames = writer.episodes, writer.frames
        crashed = int((f.get("done") & f.get("collision")).sum())  # episodes ended by a collision
    fields = {"policy_episodes": n_pol, "policy_frames": pol_frames, "policy_crashed": crashed}
    if progress:
        print(f"[dagger] the policy drove {pol_frames} frames ({n_pol} episodes, {crashed} ended by a "
              "collision); copying the source's episodes", flush=True)
    for e in range(writer.episodes - n_pol, len(starts) - 1):  # phase 2: the source episodes
        rows = src_frames[starts[e]:starts[e + 1]].select(*keys).to_tensordict()
        rows.set("episode", torch.full((rows.shape[0],), writer.episodes, dtype=torch.long))
        writer.commit_episode(rows, episode_seed=int(src_meta["episode_seeds"][e]), **fields)
    return writer.info
