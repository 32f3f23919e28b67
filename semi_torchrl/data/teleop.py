"""Record manually driven episodes (the paper's gamepad expert, §4.2) into the dataset format.

The controller and the policy that reads it live in ``semi_torchrl.envs.teleop``; this is
the storage side, so that it can use the dataset writer (data sits above envs).
"""

from __future__ import annotations

import torch

from semi_torchrl.envs.teleop import ManualController, ManualPolicy


def record_teleop(
    out_dir,
    *,
    town: str = "roundabout",
    frames: int = 5000,
    seed: int = 0,
    controller: ManualController | None = None,
    render=None,
    env_options: dict | None = None,
    max_episodes: int | None = None,
):
    """Drive episodes by hand and commit each finished one to a dataset (same format as
    :func:`semi_torchrl.dataset.collect`, so ``load_dataset`` and training read it unchanged).

    The label of a frame is the *human* command executed there. Episodes use the collection
    seeds of :func:`semi_torchrl.dataset.episode_seed` (never an evaluation route); an episode
    ends at a collision, the cap or route completion; Backspace discards it; Esc stops after
    committing nothing more. Re-running with the same ``out_dir`` continues the dataset.
    """
    import json
    from pathlib import Path

    from tensordict import TensorDict

    from semi_torchrl import __version__
    from semi_torchrl.data import storage as ds
    from semi_torchrl.envs import make_env
    from semi_torchrl.envs.towns import get_town

    get_town(town)
    env_options = dict(env_options or {})
    max_len = env_options.get("max_steps") or get_town(town).max_steps
    config = json.loads(json.dumps({"towns": [town], "frames": frames, "seed": seed, "noise": 0.0,
                                    "env_options": env_options, "teleop": True}))
    path = Path(out_dir)
    if (path / ds.METADATA_FILE).exists():
        meta = ds.read_metadata(path)
        ds._check_config(path, meta, config)
    elif path.exists() and any(path.iterdir()):
        raise ValueError(f"{path} exists, is not empty and is not a dataset; refusing to write into it")
    else:
        path.mkdir(parents=True, exist_ok=True)
        meta = {"format": ds.FORMAT, "format_version": ds.FORMAT_VERSION, "package_version": __version__,
                "code": ds.code_fingerprint(), "towns": [town], "seed": seed, "config": config,
                "capacity": frames + max_len - 1, "frames": 0, "episodes": 0, "complete": False,
                "episode_seeds": [], "resume": {"next_episode": 0}}
        ds._write_json_atomic(path / ds.METADATA_FILE, meta)
    rb = ds._open_buffer(path / ds.STORAGE_DIR, meta["capacity"], meta["frames"], clear_beyond=max_len)
    controller = controller or ManualController()
    policy = ManualPolicy(controller, render)
    g, driven = meta["resume"]["next_episode"], 0
    while meta["frames"] < frames and not controller.quit:
        if max_episodes is not None and driven >= max_episodes:
            break
        ep_seed = ds.episode_seed(seed, g)
        env = make_env(town, seed=ep_seed, split="collect", **env_options)
        controller.discard = False
        td = env.rollout(max_len, policy, break_when_any_done=True)
        g, driven = g + 1, driven + 1
        meta["resume"]["next_episode"] = g
        n = td.shape[0]
        if controller.discard or (controller.quit and not bool(td["next", "done"][-1])):
            ds._write_json_atomic(path / ds.METADATA_FILE, meta)
            continue  # discarded, or cut short by Esc: never store a partial episode
        nxt = td.get("next")
        rows = TensorDict({
            "pixels": td["pixels"], "speed": td["speed"], "action": td["action"],
            "episode": torch.full((n,), meta["episodes"], dtype=torch.long),
            "step": torch.arange(n), "done": nxt["done"], "terminated": nxt["terminated"],
            "truncated": nxt["truncated"], "collision": nxt["collision"],
            "route_heading_error": td["route_heading_error"], "route_lateral_offset": td["route_lateral_offset"],
            "town": torch.zeros(n, dtype=torch.long),
        }, batch_size=[n])  # fmt: skip
        rows = rows[: meta["capacity"] - meta["frames"]]
        rb.extend(rows)
        ds._fsync_tree(path / ds.STORAGE_DIR)
        meta["frames"] += rows.shape[0]
        meta["episodes"] += 1
        meta["episode_seeds"].append(ep_seed)
        meta["complete"] = meta["frames"] >= frames
        ds._write_json_atomic(path / ds.METADATA_FILE, meta)
    return ds._info(path, meta)
