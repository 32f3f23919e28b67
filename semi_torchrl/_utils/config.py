"""Hydra configs for the recipes: presets by ``--config-name``, ``key=value`` overrides.

Why the compose API in a plain ``main(argv)`` rather than ``@hydra.main``: the recipes'
presets live in one folder per recipe (``recipes/configs/<recipe>/<preset>.yaml``) and share
config groups (``recipes/configs/vqvae/``, ``recipes/configs/policy/``), which
``@hydra.main`` can only reach through a search-path setting; compose also never changes
the working directory or writes an output folder, and ``main(argv)`` can be called from a
test. Config errors (unknown preset, unknown key, wrong type, a bad path) are
``ConfigError`` (a ``ValueError``) naming the offending key, and ``run_recipe`` prints them
as one line without a traceback; any other exception keeps its traceback (it is a bug or
a runtime failure, not a typo).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["ConfigError", "compose_config", "to_dataclass", "to_plain", "run_recipe"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A user-facing configuration mistake (printed without a traceback by `run_recipe`)."""

USAGE = """usage: python {script} [--config-name PRESET] [key=value ...] [--cfg] [--help]

  --config-name, -cn PRESET   one of: {presets} (default: {default})
  key=value                   hydra override, e.g. out_dir=runs/x policy.train.steps=100
  --cfg                       print the composed config and exit
"""


def _presets(config_dir: Path, recipe: str) -> list[str]:
    return sorted(p.stem for p in (config_dir / recipe).glob("*.yaml"))


def compose_config(
    config_dir: str | Path, recipe: str, argv: Sequence[str], default: str = "default"
) -> tuple[DictConfig, bool]:
    """``(config, print_only)`` from command-line arguments; ConfigError on any config error."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException

    config_dir = Path(config_dir).resolve()
    name, overrides, print_only = default, [], False
    it = iter(argv)
    for arg in it:
        if arg in ("--config-name", "-cn"):
            name = next(it, None)
            if name is None:
                raise ConfigError("--config-name needs a preset name")
        elif arg.startswith("--config-name="):
            name = arg.split("=", 1)[1]
        elif arg == "--cfg":
            print_only = True
        elif arg in ("-h", "--help"):
            presets = ", ".join(_presets(config_dir, recipe))
            print(USAGE.format(script=sys.argv[0], presets=presets, default=default))
            raise SystemExit(0)
        elif arg.startswith("-"):
            raise ConfigError(f"unknown option {arg!r} (see --help)")
        else:
            overrides.append(arg)
    presets = _presets(config_dir, recipe)
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r} for {recipe}; presets: {', '.join(presets)}")
    try:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            cfg = compose(config_name=f"{recipe}/{name}", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(f"config error: {err}") from None
    return cfg, print_only


def to_plain(node: Any) -> Any:
    """A DictConfig/ListConfig as plain dicts/lists (resolved); anything else unchanged."""
    if OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True)
    return node


def to_dataclass(cls: type[T], node: Any, where: str) -> T:
    """Type-checked ``cls`` from a config node: ``where.key`` named in every error."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(cls), to_plain(node) or {})
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        msg = str(err).splitlines()[0]
        raise ConfigError(f"{where}{'.' + key if key else ''}: {msg}") from None
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from None


def run_recipe(main: Callable[[Sequence[str]], Any], argv: Sequence[str] | None = None) -> None:
    """``main(argv)``, printing a ``ConfigError`` as one ``error:`` line and exiting with 2."""
    try:
        main(list(sys.argv[1:] if argv is None else argv))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
