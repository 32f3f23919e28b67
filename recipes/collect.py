"""Collect expert demonstrations into a dataset directory (paper §4.2), resumable.

    python recipes/collect.py                                  # default: 20k frames, central
    python recipes/collect.py --config-name smoke out_dir=runs/smoke
    python recipes/collect.py --config-name paper              # ~100k frames
    python recipes/collect.py frames=5000 noise=0 perturb.prob=0 out_dir=data/central_5k_expert  # the plain expert
    python recipes/collect.py episode_len=2500                 # whole 2500-frame tests per episode
    python recipes/collect.py --help                           # every key, its default and meaning

Interrupt it at any time (Ctrl-C, kill -9): rerunning the same command continues from the
last committed episode and gives the same dataset as an uninterrupted run. A different
config on an existing ``out_dir`` is refused. At the end it prints the dataset summary and
writes ``contact_sheet.png`` into ``out_dir``. Keys and defaults: ``CollectConfig`` in
``semi_torchrl/pipeline/config.py``; presets ``configs/collect/``. Nothing changes directory
or writes an output folder: relative paths are the cwd's.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from semi_torchrl import data as ds
from semi_torchrl.distributed import RayOptions, collect_with
from semi_torchrl.pipeline.config import CollectConfig
from semi_torchrl.utils.config import ConfigError, check_out_dir, compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"


def run(cfg: DictConfig) -> ds.DatasetInfo | None:
    torch.set_num_threads(int(cfg.threads))
    out = check_out_dir(cfg.out_dir)  # an unwritable out_dir: one line before any worker starts
    env_options = OmegaConf.to_container(cfg.env_options, resolve=True) or {}
    before = ds.read_metadata(out)["frames"] if (out / ds.METADATA_FILE).exists() else 0
    t0 = time.perf_counter()
    try:
        info = collect_with(
            str(cfg.backend), out, ray=RayOptions.of(cfg.ray), towns=list(cfg.towns),
            frames=int(cfg.frames), seed=int(cfg.seed),
            num_workers=int(cfg.num_workers), env_options=env_options, noise=float(cfg.noise),
            perturb=OmegaConf.to_container(cfg.perturb, resolve=True),
            episode_len=None if cfg.episode_len is None else int(cfg.episode_len),
            progress=bool(cfg.progress),
        )  # fmt: skip
    except (ValueError, ImportError) as err:  # a refused seed, another config, no ray, ...; damage keeps its kind
        raise (err if isinstance(err, ConfigError) else ConfigError(str(err))) from None
    except KeyboardInterrupt:
        meta = ds.read_metadata(out)
        print(f"\ninterrupted: {meta['frames']} frames ({meta['episodes']} episodes) committed in {out}; "
              "rerun the same command to resume", file=sys.stderr)  # fmt: skip
        raise SystemExit(130) from None
    dt = time.perf_counter() - t0
    if info.frames > before:
        print(f"[collect] {info.frames - before} frames in {dt:.1f} s ({(info.frames - before) / dt:.1f} frames/s, "
              f"{cfg.num_workers} worker(s), including start-up)")  # fmt: skip
    else:
        print(f"[collect] {out} was already complete")
    print(ds.format_summary(ds.summarize(out)))
    if int(cfg.contact_sheet) > 0:
        png = ds.contact_sheet(out, out / "contact_sheet.png", n=int(cfg.contact_sheet), seed=int(cfg.seed))
        print(f"[collect] contact sheet: {png}")
    return info


def main(argv: Sequence[str]) -> ds.DatasetInfo | None:
    cfg = compose_config(CONFIGS, "collect", argv, schema=CollectConfig)
    return run(cfg)


if __name__ == "__main__":
    run_recipe(main)
