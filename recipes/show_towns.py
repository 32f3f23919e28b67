"""Show the towns: whole maps with their evaluation routes, and what the policy sees.

    python recipes/show_towns.py out_dir=docs/images
    python recipes/show_towns.py out_dir=runs/towns towns=[village] num_routes=3
    python recipes/show_towns.py --help          # every key, its default and meaning

Writes, per town, ``<out_dir>/map_<town>.png`` (every lane centreline in grey, the first
``route_m`` metres of each of the ``num_routes`` evaluation routes in colour, a dot at each
start: the route a reset with the evaluation seed plans) and ``<out_dir>/bev_<town>.png`` (the
expert drives evaluation route 0: ``frames`` BEV frames ``every`` steps apart, 4× nearest
upscaling); plus ``<out_dir>/bev_confounded.png``, the confounded variant of the training town
around the expert's first brake (the brake light behind the ego). Keys and defaults:
``ShowTownsConfig`` in ``semi_torchrl/pipeline/config.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from semi_torchrl.envs.bev import COLOURS
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.town_map import get_map
from semi_torchrl.envs.towns import eval_route_seeds, eval_towns, get_town, train_towns
from semi_torchrl.pipeline.config import ShowTownsConfig
from semi_torchrl.utils.config import check_out_dir, compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"


def _row(shots: list[np.ndarray]) -> np.ndarray:
    pad = np.full((shots[0].shape[0], 2, 3), 255, np.uint8)
    row = np.concatenate([x for s in shots for x in (s, pad)][:-1], axis=1)
    return np.kron(row, np.ones((4, 4, 1), np.uint8))


def drive(town: str, seed: int, steps: int, confounded: bool = False) -> list[np.ndarray]:
    """BEV frames (``[H, W, 3]``) of the expert driving route ``seed``, until ``steps`` or the end."""
    env = DrivingEnv(town, expert=True, confounded=confounded)
    obs, _ = env.reset(seed=seed)
    frames = [obs["pixels"].transpose(1, 2, 0)]
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        frames.append(obs["pixels"].transpose(1, 2, 0))
        if term or trunc:
            break
    return frames


def strip(town: str, *, seed: int, frames: int = 5, every: int = 12) -> np.ndarray:
    shots = drive(town, seed, frames * every)[::every][:frames]
    return _row(shots + [shots[-1]] * (frames - len(shots)))


def confounded_strip(town: str, *, seed: int, frames: int = 5, every: int = 3, steps: int = 400) -> np.ndarray:
    """Frames around the expert's first brake, where the confounder (the brake light) shows."""
    video = drive(town, seed, steps, confounded=True)
    lit = [(f == COLOURS["brake_light"]).all(-1).any() for f in video]
    first = lit.index(True) if any(lit) else 0
    start = max(0, first - 2 * every)
    shots = video[start::every][:frames]
    return _row(shots + [shots[-1]] * (frames - len(shots)))


def draw_map(town: str, path: Path, *, num_routes: int, route_m: float) -> Path:
    """Every lane of the map and the first ``route_m`` m of each evaluation route (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tmap = get_map(town)
    fig, ax = plt.subplots(figsize=(8, 8))
    for lane in tmap.lanes:
        s = np.linspace(0.0, float(lane.length), max(2, int(lane.length / 2.0) + 1))
        p = np.array([lane.position(x, 0.0) for x in s])
        ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.8, zorder=1)
    env = DrivingEnv(town, bev_size=16)
    cmap = plt.get_cmap("tab10")
    for i, seed in enumerate(eval_route_seeds(town, num_routes)):
        env.reset(seed=seed)
        pts = []
        for lane, s0 in zip(env.route_lanes, env.route_start_s, strict=True):
            if s0 - env.route_start_s[0] > route_m:
                break
            s = np.linspace(0.0, float(lane.length), max(2, int(lane.length / 2.0) + 1))
            pts.append(np.array([lane.position(x, 0.0) for x in s]))
        p = np.concatenate(pts)
        c = cmap(i % 10)
        ax.plot(p[:, 0], p[:, 1], color=c, lw=2.0, alpha=0.8, zorder=2, label=f"route {i}")
        ego = env.ego.position
        ax.plot(ego[0], ego[1], "o", color=c, ms=7, mec="k", zorder=3)
    ax.set_aspect("equal")
    ax.invert_yaxis()  # highway-env's y axis points down (screen coordinates)
    t = get_town(town)
    split = "train + eval" if t.train else "eval"
    ax.set_title(f"{town} ({split}): {t.description}", fontsize=9, wrap=True)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "show_towns", argv, schema=ShowTownsConfig)
    out = check_out_dir(cfg.out_dir)
    towns = list(cfg.towns) if cfg.towns else eval_towns()
    for town in towns:
        get_town(town)
    seed0 = eval_route_seeds(towns[0], 1)[0]
    for town in towns:
        if cfg.maps:
            print("wrote", draw_map(town, out / f"map_{town}.png", num_routes=int(cfg.num_routes),
                                    route_m=float(cfg.route_m)))
        iio.imwrite(out / f"bev_{town}.png", strip(town, seed=seed0, frames=int(cfg.frames),
                                                   every=int(cfg.every)))
        print("wrote", out / f"bev_{town}.png")
    iio.imwrite(out / "bev_confounded.png", confounded_strip(train_towns()[0], seed=seed0,
                                                              frames=int(cfg.frames)))
    print("wrote", out / "bev_confounded.png")


if __name__ == "__main__":
    run_recipe(main)
