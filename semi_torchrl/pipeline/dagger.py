"""DAgger rounds (Ross et al., 2011): the trained policy drives, the expert labels what it sees.

Why (DESIGN.md, session 11): behaviour cloning on the expert's own states leaves the policy
without labels for the states *it* drives into. Our policies stall behind cars that have moved
on and rear-end cars they close in on too fast, states the expert never visits (sessions 8–9),
and DART noise or recovery perturbations cover them only near the expert's path. One round
here: the policy drives ``frames`` frames of collection-seed episodes (never an evaluation
route) with its own actions (β = 0), the privileged expert running in the env labels every
frame (``expert_action``, ``expert_state``), and the next policy is trained on those episodes
plus every episode of the source dataset. Measured in ``central`` with the conv-stem SEMI
policy (3 seeds × 10 routes): DS 20.2 without, 45.8 after one round, 64.5 after two, 63.2
after three. The policy drives in this process, one episode at a time (~70 frames/s here).

The new dataset is a normal dataset directory (``DatasetWriter``: episode commits, resumable
after an interruption): the policy's episodes first, then the source's episodes in their order,
so the held-out split (the last episodes) is still the source's last expert episodes and the
validation loss stays comparable across rounds. Not the paper's method (pure BC); the
``paper`` preset turns it off.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.data.collection import episode_seed
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import (
    FRAME_KEYS,
    OPTIONAL_FRAME_KEYS,
    DatasetInfo,
    DatasetWriter,
    load_dataset,
    read_metadata,
)
from semi_torchrl.envs import make_env
from semi_torchrl.evaluation.rollout import eval_transforms, prepare_policy
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers.latents import _sha256

__all__ = ["drive_and_label"]


def _policy_rows(td: TensorDictBase, keys: Sequence[str], episode: int, town: int) -> TensorDict:
    """One rollout (``[T]``) → dataset rows labelled by the expert (the executed action is the
    policy's; the label of a frame is what the expert would have done there)."""
    nxt, n = td.get("next"), td.shape[0]
    cols = {"pixels": td.get("pixels"), "speed": td.get("speed"), "action": td.get("expert_action"),
            "episode": torch.full((n,), episode, dtype=torch.long), "step": torch.arange(n),
            "done": nxt.get("done"), "terminated": nxt.get("terminated"), "truncated": nxt.get("truncated"),
            "collision": nxt.get("collision"), "route_heading_error": td.get("route_heading_error"),
            "route_lateral_offset": td.get("route_lateral_offset"), "town": torch.full((n,), town, dtype=torch.long),
            "expert_state": td.get("expert_state")}  # fmt: skip
    return TensorDict({k: cols[k] for k in keys}, batch_size=[n]).clone()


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
    progress: bool = True,
) -> DatasetInfo:
    """One DAgger round's dataset at ``out_dir``: ≥ ``frames`` policy-driven, expert-labelled
    frames, then every episode of ``source_dir``. Re-running resumes (same arguments; the
    policy is identified by its checkpoint's hash)."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"dagger frames must be a positive int, got {frames!r}")
    if isinstance(episode_len, bool) or not isinstance(episode_len, int) or episode_len < 1:
        raise ValueError(f"dagger episode_len must be a positive int, got {episode_len!r}")
    rb, src = load_dataset(source_dir)
    src_frames, src_meta = frames_view(rb), read_metadata(source_dir)
    keys = [*FRAME_KEYS, *(k for k in OPTIONAL_FRAME_KEYS if k in src_frames.keys())]
    towns, env_options = list(src.towns), dict(env_options or {})
    config = {"towns": towns, "frames": src.frames + frames, "seed": int(seed),
              "dagger": {"source": str(Path(source_dir).resolve()), "source_frames": src.frames,
                         "policy": _sha256(Path(policy_checkpoint))[:16], "method": method, "frames": frames,
                         "episode_len": episode_len, "n_s": n_s, "env_options": env_options}}
    eps = src_frames.get("episode")
    starts = torch.nonzero(torch.diff(eps, prepend=eps[:1] - 1)).flatten().tolist() + [eps.numel()]
    longest = max(b - a for a, b in zip(starts[:-1], starts[1:], strict=True))
    writer = DatasetWriter(out_dir, config, max_episode_len=max(episode_len, longest))
    meta = read_metadata(out_dir)
    n_pol, pol_frames = int(meta.get("policy_episodes", 0)), int(meta.get("policy_frames", 0))
    crashed = int(meta.get("policy_crashed", 0))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while pol_frames < frames and writer.episodes == n_pol:  # phase 1: the policy drives
            k = n_pol
            town_i = k % len(towns)
            s = episode_seed(seed, k)
            env = TransformedEnv(make_env(towns[town_i], seed=s, split="collect", expert=True,
                                          max_steps=episode_len, **env_options))
            for t in eval_transforms(method, vqvae, n_s):
                env.append_transform(t)
            td = env.rollout(episode_len, prepare_policy(policy, method, env), break_when_any_done=True)
            env.close()
            rows = _policy_rows(td, keys, writer.episodes, town_i)
            n_pol, pol_frames = n_pol + 1, pol_frames + rows.shape[0]
            crashed += int(rows.get("collision")[-1].item())
            writer.commit_episode(rows, episode_seed=s, policy_episodes=n_pol, policy_frames=pol_frames,
                                  policy_crashed=crashed)
            if progress:
                print(f"[dagger] policy episode {n_pol}: {rows.shape[0]} frames ({pol_frames}/{frames}), "
                      f"{crashed} ended by a collision", flush=True)
        for e in range(writer.episodes - n_pol, len(starts) - 1):  # phase 2: the source episodes
            rows = src_frames[starts[e]:starts[e + 1]].select(*keys).to_tensordict()
            rows.set("episode", torch.full((rows.shape[0],), writer.episodes, dtype=torch.long))
            writer.commit_episode(rows, episode_seed=int(src_meta["episode_seeds"][e]))
    return writer.info
