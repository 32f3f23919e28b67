"""Which policy of a DAgger run is evaluated: each round's policy drives the same collection episodes.

Why (DESIGN.md, sessions 13–14): the last DAgger round is not always the best driver. Two
fresh-clone main jobs on one dataset went BC 29.3 → 51.5 → 66.8 and 38.5 → 41.2 → **22.1** in
``central``: a round can make the policy timid (its labels near crashes mostly say brake), and
the held-out loss, measured on expert episodes, cannot tell a crawler from a driver. So with
``dagger.select=drive`` every candidate (the BC policy and each round's) drives the *same*
``frames`` frames of collection-seed episodes in the training town(s) (``dagger.select_seed``;
never an evaluation route, never a round's own episodes), and the evaluated policy is the one
that drives best there:

    score = mean over episodes of (distance driven in m) × 0.6 if the episode ended in a collision

the driving score's idea (distance, the Leaderboard's 0.60 collision factor; ``evaluation/
driving_score.py``) on episodes that have no route of their own. A stopped car scores 0; a
car that crashes early drives little and pays the factor. Ties go to the later round.

Each candidate's drive is a normal dataset directory (``DatasetWriter``: resumable after an
interruption) under ``<out_dir>/select/<candidate>/``, so a reader can replay what decided.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import FRAME_KEYS, DatasetWriter, load_dataset
from semi_torchrl.evaluation.driving_score import VEHICLE_COLLISION_PENALTY
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.pipeline.dagger import _drive
from semi_torchrl.trainers.latents import _sha256

__all__ = ["SELECT_MODES", "selects", "drive_record", "select_by_driving"]

SELECT_MODES = ("last", "drive")  # the last round's policy | the best driver on selection episodes


def selects(mode: str, *, rounds: int, round_seed: int, select_seed: int, collect_seed: int) -> bool:
    """Whether ``dagger.select=mode`` adds a selection (``drive`` with ≥ 1 round); a bad mode, or
    a selection seed some round or the collection already drives, is a ``ValueError``."""
    if mode not in SELECT_MODES:
        raise ValueError(f"dagger.select must be one of {', '.join(SELECT_MODES)}, got {mode!r}")
    if mode != "drive" or not rounds:
        return False
    taken = {round_seed + r: f"dagger round {r}" for r in range(1, rounds + 1)}
    taken.setdefault(collect_seed, "collect.seed")
    if select_seed in taken:
        raise ValueError(f"dagger.select_seed={select_seed} is the collection seed of {taken[select_seed]}; "
                         "choose a seed that no round and no collection drives")
    return True


def drive_record(dataset_dir: str | Path, *, policy_frequency: float = 5.0) -> dict[str, float]:
    """Closed-loop record of a policy-driven dataset: per-episode distance (speed × dt summed),
    collisions (an episode that ended with ``collision``), and the selection score."""
    f = frames_view(load_dataset(dataset_dir)[0])
    ep, speed = f.get("episode").reshape(-1), f.get("speed").reshape(-1).double()
    crash_end = (f.get("done").reshape(-1) & f.get("collision").reshape(-1))
    eps = ep.unique()
    dist = torch.stack([speed[ep == e].sum() / policy_frequency for e in eps])
    crashed = torch.stack([crash_end[ep == e].any() for e in eps]).double()
    score = dist * VEHICLE_COLLISION_PENALTY ** crashed
    return {"episodes": int(eps.numel()), "frames": int(ep.numel()), "crashed": int(crashed.sum()),
            "crash_rate": float(crashed.mean()), "mean_speed_kmh": float(speed.mean() * 3.6),
            "distance_m": float(dist.mean()), "score": float(score.mean())}


def select_by_driving(
    candidates: Mapping[str, tuple[Any, str | Path, VQVAE | None]],
    out_dir: str | Path,
    *,
    towns: Sequence[str],
    method: str,
    n_s: int,
    frames: int,
    seed: int,
    episode_len: int,
    env_options: Mapping[str, Any],
    num_workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Drive each candidate ``name -> (policy, checkpoint, vqvae)`` on the same ``frames``
    frames of collection seed ``seed`` (whole episodes of ≤ ``episode_len``), in the given
    order; return ``{"chosen": name, "candidates": {name: drive_record}, ...}``. A finished
    drive is reused (its dataset config names the checkpoint's hash)."""
    if not candidates:
        raise ValueError("select_by_driving needs at least one candidate policy")
    for name, v in (("frames", frames), ("episode_len", episode_len), ("num_workers", num_workers)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"dagger select {name} must be a positive int, got {v!r}")
    out, env_options = Path(out_dir), dict(env_options)
    freq = float(env_options.get("policy_frequency", 5))
    records: dict[str, dict[str, float]] = {}
    for name, (policy, checkpoint, vqvae) in candidates.items():
        d = out / name.replace("/", "_")
        config = {"towns": list(towns), "frames": frames, "seed": int(seed),
                  "select": {"policy": _sha256(Path(checkpoint))[:16], "method": method, "n_s": n_s,
                             "episode_len": episode_len, "env_options": env_options}}
        writer = DatasetWriter(d, config, max_episode_len=episode_len)
        if writer.frames < frames:
            if progress:
                print(f"[select] {name} drives {frames} frames of collection seed {seed}", flush=True)
            _drive(writer, policy, list(FRAME_KEYS), towns=list(towns), method=method, vqvae=vqvae,
                   n_s=n_s, frames=frames, seed=int(seed), episode_len=episode_len,
                   env_options=env_options, num_workers=num_workers, progress=progress)
        records[name] = drive_record(d, policy_frequency=freq)
        if progress:
            r = records[name]
            print(f"[select] {name}: score {r['score']:.1f} ({r['episodes']} episodes, "
                  f"{r['crashed']} crashed, {r['mean_speed_kmh']:.1f} km/h)", flush=True)
    names = list(candidates)
    chosen = max(names, key=lambda n: (records[n]["score"], names.index(n)))  # ties: the later round
    return {"chosen": chosen, "candidates": records, "frames": frames, "seed": int(seed)}
