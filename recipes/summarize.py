"""Print the summary of a demonstration dataset (frames, towns, collisions, action histograms,
and how strongly the confounded suite's brake light predicts the brake label).

    python recipes/summarize.py dataset_dir=data/central_20k
    python recipes/summarize.py dataset_dir=data/central_20k json=true
    python recipes/summarize.py dataset_dir=data/central_20k contact_sheet=sheet.png n=16
    python recipes/summarize.py dataset_dir=data/central_20k verify=none   # look at a damaged one
    python recipes/summarize.py --help          # every key, its default and meaning

The brake-light block (``confounder`` in the JSON; ``semi_torchrl.data.confounder_strength``,
"brake" meaning brake > ``brake_threshold``) is there for every dataset: on a clean one the
light is never lit (a lit frame there is a bug) and the label's autocorrelation, the shortcut a
copycat policy takes, is worth knowing for any dataset; it costs one pass over the pixels, less
than the full hash check before it.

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
        if s["frames"]:  # already verified above
            s["confounder"] = ds.confounder_strength(path, brake_threshold=float(cfg.brake_threshold),
                                                     verify="none")
        if cfg.contact_sheet:  # already verified above: its own read need not hash again
            ds.contact_sheet(path, str(cfg.contact_sheet), n=int(cfg.n), verify="none")
    except ValueError as err:  # not a dataset, an empty one, a bad verify, ...; damage keeps its kind
        raise (err if isinstance(err, ConfigError) else ConfigError(str(err))) from None
    print(json.dumps(s, indent=1) if cfg.json else ds.format_summary(s))
    return s


if __name__ == "__main__":
    run_recipe(main)
