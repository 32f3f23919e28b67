"""Record manually driven episodes (the paper's gamepad expert, §4.2) into the dataset format.

The controller and the policy that reads it live in ``semi_torchrl.envs.teleop``; this is
the storage side, so that it can use the dataset writer (data sits above envs).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict

from semi_torchrl.data.collection import episode_seed
from semi_torchrl.data.storage import DatasetInfo, DatasetWriter
from semi_torchrl.envs import make_env
from semi_torchrl.envs.teleop import ManualController, ManualPolicy
from semi_torchrl.envs.towns import get_town

__all__ = ["record_teleop"]


def record_teleop(
    out_dir: str | os.PathLike,
    *,
    town: str = "central",
    frames: int = 5000,
    seed: int = 0,
    controller: ManualController | None = None,
    render: Callable[..., Any] | None = None,
    env_options: dict[str, Any] | None = None,
    max_episodes: int | None = None,
) -> DatasetInfo:
    """Drive episodes by hand and commit each finished one to a dataset (same format as
    :func:`semi_torchrl.data.collect`, so ``load_dataset`` and training read it unchanged).

    The label of a frame is the *human* command executed there. Episodes use the collection
    seeds of :func:`semi_torchrl.data.episode_seed` (never an evaluation route); an episode
    ends at a collision, leaving the road, the ego blocked or the cap (``env_options``'
    ``max_steps``, default the town's 2500 frames); Backspace discards it; Esc stops after
    committing nothing more. Re-running with the same ``out_dir`` continues the dataset
    (same config and recording code, as for ``collect``: :class:`DatasetWriter` checks both).
    """
    get_town(town)
    env_options = dict(env_options or {})
    max_len = env_options.get("max_steps") or get_town(town).max_steps
    config = json.loads(json.dumps({"towns": [town], "frames": frames, "seed": seed, "noise": 0.0,
                                    "env_options": env_options, "teleop": True}))
    writer = DatasetWriter(out_dir, config, max_episode_len=max_len)
    controller = controller or ManualController()
    policy = ManualPolicy(controller, render)
    g, driven = writer.next_episode, 0
    while writer.frames < frames and not controller.quit:
        if max_episodes is not None and driven >= max_episodes:
            break
        ep_seed = episode_seed(seed, g)
        env = make_env(town, seed=ep_seed, split="collect", **env_options)
        controller.discard = False
        td = env.rollout(max_len, policy, break_when_any_done=True)
        g, driven = g + 1, driven + 1
        n = td.shape[0]
        if controller.discard or (controller.quit and not bool(td["next", "done"][-1])):
            writer.set_next_episode(g)
            continue  # discarded, or cut short by Esc: never store a partial episode
        nxt = td.get("next")
        rows = TensorDict({
            "pixels": td["pixels"], "speed": td["speed"], "action": td["action"],
            "episode": torch.full((n,), writer.episodes, dtype=torch.long),
            "step": torch.arange(n), "done": nxt["done"], "terminated": nxt["terminated"],
            "truncated": nxt["truncated"], "collision": nxt["collision"],
            "route_heading_error": td["route_heading_error"], "route_lateral_offset": td["route_lateral_offset"],
            "town": torch.zeros(n, dtype=torch.long),
        }, batch_size=[n])  # fmt: skip
        writer.commit_episode(rows, episode_seed=ep_seed, next_episode=g)
    return writer.info
