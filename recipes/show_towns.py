"""Render what each town looks like to the policy: the expert drives, BEV frames are saved.

    python recipes/show_towns.py out_dir=docs/images
    python recipes/show_towns.py --help          # every key, its default and meaning

Writes ``<out_dir>/bev_<town>.png`` (five frames of one route, 4× nearest upscaling) and
``<out_dir>/bev_confounded.png`` (the confounded variant: the brake light behind the ego).
Keys and defaults: ``ShowTownsConfig`` in ``semi_torchrl/pipeline/config.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from semi_torchrl import TOWNS
from semi_torchrl._utils.config import compose_config, run_recipe
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.pipeline.config import ShowTownsConfig

CONFIGS = Path(__file__).resolve().parent / "configs"


def strip(town: str, *, seed: int = 0, frames: int = 5, every: int = 12, confounded: bool = False) -> np.ndarray:
    env = DrivingEnv(town, expert=True, confounded=confounded)
    obs, _ = env.reset(seed=seed)
    shots = []
    for i in range(frames * every):
        if i % every == 0:
            shots.append(obs["pixels"].transpose(1, 2, 0))
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        if term or trunc:
            break
    while len(shots) < frames:
        shots.append(obs["pixels"].transpose(1, 2, 0))
    pad = np.full((shots[0].shape[0], 2, 3), 255, np.uint8)
    row = np.concatenate([x for s in shots for x in (s, pad)][:-1], axis=1)
    return np.kron(row, np.ones((4, 4, 1), np.uint8))


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "show_towns", argv, schema=ShowTownsConfig)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for town in TOWNS:
        iio.imwrite(out / f"bev_{town}.png", strip(town))
        print("wrote", out / f"bev_{town}.png")
    iio.imwrite(out / "bev_confounded.png", strip("roundabout", confounded=True, every=6))
    print("wrote", out / "bev_confounded.png")


if __name__ == "__main__":
    run_recipe(main)
