"""Export a demonstration dataset as a Minari dataset (https://minari.farama.org), or import one.

    python recipes/export.py dataset_dir=data/central_20k dataset_id=semi/central-20k-v0
    python recipes/export.py dataset_dir=data/central_20k dataset_id=semi/central-20k-v0 root=minari_datasets
    python recipes/export.py direction=import dataset_id=semi/central-20k-v0 out_dir=data/from_minari
    python recipes/export.py direction=import dataset_id=minari_datasets/semi/central-20k-v0 out_dir=data/from_minari
    python recipes/train_vqvae.py dataset_dir=data/from_minari     # an imported dataset trains as any other
    python recipes/export.py --help          # every key, its default and meaning

Export writes ``<root>/<dataset_id>/data/`` (Minari's HDF5 layout; ``root`` defaults to
``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``), readable by ``minari.load_dataset``
and TorchRL's ``MinariExperienceReplay(dataset_id, load_from_local_minari=True)``; an existing
id is refused unless ``overwrite=true``. Import writes a project dataset directory from a Minari
dataset whose spaces are the project's (the BEV ``pixels``, ``speed``, the ``[throttle, brake,
steer]`` action); other spaces are refused naming the key. Why import rather than a
``minari:<id>`` dataset path in the train recipes: every stage reads the project's memmap
layout (sequences, undersampling, latents cache), so one conversion serves them all unchanged.
The layout: ``semi_torchrl/data/minari_io.py``. Keys and defaults: ``ExportConfig`` in
``semi_torchrl/pipeline/recipe_configs.py``; presets ``configs/export/``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from semi_torchrl.data.minari_io import export_minari, load_minari, minari_root
from semi_torchrl.pipeline.recipe_configs import ExportConfig
from semi_torchrl.pipeline.training import require
from semi_torchrl.utils.config import ConfigError, check_out_dir, compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"
DIRECTIONS = ("export", "import")
VERIFY = ("cheap", "full", "none")


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "export", argv, schema=ExportConfig)
    direction = str(cfg.direction)
    if direction not in DIRECTIONS:
        raise ConfigError(f"direction={direction}: unknown; allowed: {', '.join(DIRECTIONS)}")
    require(cfg, "dataset_id", "dataset_dir" if direction == "export" else "out_dir")
    if str(cfg.verify) not in VERIFY:
        raise ConfigError(f"verify={cfg.verify}: unknown; allowed: {', '.join(VERIFY)}")
    root = None if cfg.root is None else str(cfg.root)
    try:
        if direction == "export":
            check_out_dir(minari_root(root), key="root")  # an unwritable root: one line before reading
            path = export_minari(str(cfg.dataset_dir), root, dataset_id=str(cfg.dataset_id),
                                 overwrite=bool(cfg.overwrite), author=cfg.author, author_email=cfg.author_email,
                                 code_permalink=cfg.code_permalink, description=cfg.description,
                                 verify=str(cfg.verify))  # fmt: skip
            result = {"direction": direction, "dataset_id": str(cfg.dataset_id), "path": str(path)}
        else:
            check_out_dir(Path(str(cfg.out_dir)).parent, key="out_dir")
            _, info = load_minari(str(cfg.dataset_id), str(cfg.out_dir), root=root, overwrite=bool(cfg.overwrite))
            result = {"direction": direction, "dataset_id": str(cfg.dataset_id), "path": str(info.path),
                      "frames": info.frames, "episodes": info.episodes, "towns": list(info.towns)}
    except (ValueError, ImportError) as err:  # a bad id, a refused space, an existing target; damage keeps its kind
        raise (err if isinstance(err, ConfigError) else ConfigError(str(err))) from None
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    run_recipe(main)
