"""Print the summary of a demonstration dataset (frames, towns, collisions, action histograms).

    python recipes/summarize.py dataset_dir=data/central_20k
    python recipes/summarize.py dataset_dir=data/central_20k json=true
    python recipes/summarize.py dataset_dir=data/central_20k contact_sheet=sheet.png n=16
    python recipes/summarize.py dataset_dir=data/central_20k verify=none   # look at a damaged one
    python recipes/summarize.py --help          # every key, its default and meaning

Keys and defaults: ``SummarizeConfig`` in ``semi_torchrl/pipeline/config.py``; presets
``configs/summarize/``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from semi_torchrl import data as ds
from semi_torchrl.pipeline.config import SummarizeConfig
from semi_torchrl.pipeline.training import require
from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "summarize", argv, schema=SummarizeConfig)
    require(cfg, "dataset_dir")
    path = str(cfg.dataset_dir)
    try:
        s = ds.summarize(path, brake_threshold=float(cfg.brake_threshold),
                         steer_threshold=float(cfg.steer_threshold), verify=str(cfg.verify))
        if cfg.contact_sheet:  # already verified above: its own read need not hash again
            ds.contact_sheet(path, str(cfg.contact_sheet), n=int(cfg.n), verify="none")
    except ValueError as err:  # not a dataset, an empty one, a bad verify, ...; damage keeps its kind
        raise (err if isinstance(err, ConfigError) else ConfigError(str(err))) from None
    print(json.dumps(s, indent=1) if cfg.json else ds.format_summary(s))
    return s


if __name__ == "__main__":
    run_recipe(main)
