"""Hydra configs for the recipes: presets by ``--config-name``, ``key=value`` overrides.

Why the compose API in a plain ``main(argv)`` rather than ``@hydra.main``: the recipes'
presets live in one folder per recipe (``recipes/configs/<recipe>/<preset>.yaml``) and start
from a dataclass schema stored in hydra's ConfigStore at call time (``schema=``), so one
``compose_config`` serves every recipe and benchmark with its own folder; compose also never
changes the working directory or writes an output folder, and ``main(argv)`` can be called
from a test. Config errors (unknown preset, unknown key, wrong type, a value out of its
range, a bad path) are ``ConfigError`` (a ``ValueError``) naming the offending key, and
``run_recipe`` prints them as one line without a traceback; so does it a damaged file
(``DamagedFileError``), an output folder it cannot write (``OutputError``) and Ctrl-C. Any
other exception keeps its traceback: it is a bug, not something the user can fix.
"""

from __future__ import annotations

import errno
import os
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from semi_torchrl.utils.errors import EXIT_CODES, ConfigError, DamagedFileError, OutputError
from semi_torchrl.utils.ranges import check_ranges

__all__ = ["ConfigError", "DamagedFileError", "OutputError", "EXIT_CODES", "compose_config", "config_diff",
           "check_out_dir", "require_file", "describe", "key_values", "to_dataclass",
           "to_plain", "run_recipe"]

T = TypeVar("T")


USAGE = """usage: python {script} [--config-name PRESET] [key=value ...] [--cfg] [--help]

  --config-name, -cn PRESET   one of: {presets} (default: {default})
  key=value                   hydra override, e.g. out_dir=runs/x
  --cfg                       print the composed config and exit
  debug=true                  print the traceback of every error, not just its one line
"""


def _presets(config_dir: Path, recipe: str) -> list[str]:
    return sorted(p.stem for p in (config_dir / recipe).glob("*.yaml"))


def _field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` from the ``name: type = default  # comment`` lines of a dataclass."""
    import inspect
    import re

    out: dict[str, str] = {}
    for klass in reversed(getattr(cls, "__mro__", (cls,))):
        try:
            src = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        for m in re.finditer(r"^\s+(\w+): [^\n]*?#\s*(.+)$", src, re.M):
            out[m.group(1)] = m.group(2).strip()
    return out


def describe(cfg: DictConfig | dict[str, Any], schema: type | None = None, prefix: str = "") -> list[str]:
    """One ``key = default  # comment`` line per leaf key of ``cfg`` (comments from ``schema``).

    Values are shown as written, unresolved: a required key as ``'???'``, an interpolation as
    its ``'${...}'`` text (``--help`` must not fail on a key the user has not set yet), which
    ``OmegaConf.to_container(resolve=False)`` gives with public API only.
    """
    from dataclasses import MISSING, is_dataclass

    raw = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else cfg
    notes = _field_comments(schema) if schema is not None else {}
    sections = getattr(schema, "__dataclass_fields__", {})
    lines: list[str] = []
    for key, value in raw.items():
        if isinstance(value, dict) and value:
            factory = getattr(sections.get(key), "default_factory", MISSING)
            child = type(factory()) if factory is not MISSING else None
            lines += describe(value, child if is_dataclass(child) else None, f"{prefix}{key}.")
            continue
        note = notes.get(key, "")
        lines.append(f"  {prefix}{key} = {value!r}" + (f"   # {note}" if note else ""))
    return lines


def _config_error(err: BaseException) -> str:
    """``key: what is wrong`` from hydra's error (the typed schema's check is its cause)."""
    cause = err.__cause__ or err.__context__
    if isinstance(cause, OmegaConfBaseException) and getattr(cause, "full_key", None):
        msg = f"{cause.full_key}: {str(cause).splitlines()[0]}"
        kind = getattr(cause, "object_type", None)
        if "not in" in msg and hasattr(kind, "__dataclass_fields__"):
            msg += f"; allowed: {', '.join(kind.__dataclass_fields__)}"
        elif "not in struct" in msg:  # a new key of an open dict such as env_options
            msg += f"; to add a key to this dict, write +{cause.full_key}=..."
        return msg
    return f"config error: {str(err).splitlines()[0] if str(err) else type(err).__name__}"


def compose_config(
    config_dir: str | Path, recipe: str, argv: Sequence[str], default: str = "default",
    schema: type | None = None,
) -> DictConfig:
    """The composed config of the command line; ConfigError on any config error.

    ``--help`` (usage, presets, every key) and ``--cfg`` (the composed config as YAML) print
    and exit here, so every recipe handles them the same way.

    ``schema`` (a dataclass) is stored as ``schema/<recipe>`` in hydra's ConfigStore; the
    presets start from it (``defaults: [/schema/<recipe>@_global_, _self_]``), so it is the
    one source of the defaults and of the allowed keys and their types.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from hydra.errors import HydraException

    config_dir = Path(config_dir).resolve()
    if schema is not None:
        ConfigStore.instance().store(group="schema", name=recipe, node=schema)
    name, overrides, print_only, want_help = default, [], False, False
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
            want_help = True
        elif arg.startswith("-"):
            raise ConfigError(f"unknown option {arg!r} (see --help)")
        elif arg.lstrip("+").partition("=")[0] == "debug":
            continue  # run_recipe's switch, read from argv: not a key of any schema or stage
        else:
            overrides.append(arg)
    presets = _presets(config_dir, recipe)
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r} for {recipe}; presets: {', '.join(presets)}")
    try:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            cfg = compose(config_name=f"{recipe}/{name}", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(_config_error(err)) from None
    if want_help:
        print(USAGE.format(script=sys.argv[0], presets=", ".join(presets), default=default))
        print(f"keys (preset {name!r}{' with your overrides' if overrides else ''}):")
        print("\n".join(describe(cfg, schema)))
        raise SystemExit(0)
    if print_only:
        print(OmegaConf.to_yaml(cfg))
        raise SystemExit(0)
    if cfg.get("plugins"):  # before anything validates a town or method name they register
        import_plugins(cfg.plugins)
    ranges = getattr(schema, "RANGES", None)
    if ranges:
        check_ranges(cfg, ranges)
    return cfg


def require_file(key: str, path: Any) -> Path:
    """``path`` if it is a file, else a one-line ConfigError naming ``key``: the one wording of
    a missing checkpoint in every recipe."""
    if path is None or not Path(str(path)).is_file():
        raise ConfigError(f"{key}={path}: no such file")
    return Path(str(path))


_OS_CAUSES = {errno.EACCES: "permission denied", errno.EPERM: "permission denied",
              errno.EROFS: "read-only file system", errno.ENOSPC: "no space left on the device",
              errno.EDQUOT: "disk quota exceeded", errno.ENOTDIR: "a part of the path is a file, not a folder",
              errno.EEXIST: "a file is in the way (a folder is needed)",
              errno.EISDIR: "a folder is in the way (a file is needed)"}


def _os_cause(err: OSError) -> str | None:
    """The user-fixable cause of an OSError on a path, in words; None for anything else."""
    cause = _OS_CAUSES.get(err.errno)
    if cause is None:
        return None
    where = err.filename if err.filename is not None else "?"
    return f"{cause} ({where})"


def check_out_dir(path: Any, key: str = "out_dir") -> Path:
    """Create ``path`` and prove it writable (a temporary file written and removed), before any
    stage spends time; a one-line OutputError naming ``key``, the path and the cause otherwise."""
    out = Path(str(path))
    try:
        if out.exists() and not out.is_dir():
            raise FileExistsError(errno.EEXIST, "exists", str(out))
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".write-check-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise OutputError(f"{key}={path}: cannot write there: {_os_cause(err) or err}") from None
    return out


def import_plugins(modules: Iterable[str]) -> list[Any]:
    """Import the user's modules named by ``plugins=[...]``, for the towns and methods they
    register (``register_town``, ``register_method``); ConfigError naming one that fails.

    The working directory is put on ``sys.path`` (last), so ``plugins=[my_towns]`` finds
    ``./my_towns.py`` when a recipe runs from ``recipes/``; worker processes inherit the path.
    """
    import importlib

    if str(Path.cwd()) not in sys.path:
        sys.path.append(str(Path.cwd()))
    out = []
    for name in modules:
        if not isinstance(name, str) or not name or name.endswith(".py") or "/" in name:
            raise ConfigError(f"plugins: {name!r} is not a module name; give a dotted module name "
                              "like my_towns or my_pkg.methods (a file ./my_towns.py is my_towns)")
        try:
            out.append(importlib.import_module(name))
        except Exception as err:  # the user's module: any error it raises is theirs to fix
            raise ConfigError(f"plugins: importing {name!r} failed: {type(err).__name__}: {err}") from None
    return out


def config_diff(stored: Any, current: Any, *, ignore: Iterable[str] = (),
                prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted key, stored, current)`` for every leaf where two JSON-like configs differ.

    The one comparison behind every "made with other settings" refusal (finished stages,
    checkpoints, datasets). ``ignore``: top-level keys allowed to differ (e.g. ``steps``).
    """
    if isinstance(stored, dict) and isinstance(current, dict):
        out: list[tuple[str, Any, Any]] = []
        skip = set(ignore)
        for k in sorted(set(stored) | set(current), key=str):
            if k not in skip:
                out += config_diff(stored.get(k), current.get(k), prefix=f"{prefix}{k}.")
        return out
    return [] if stored == current else [(prefix[:-1] or "<config>", stored, current)]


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


def key_values(argv: Sequence[str], defaults: dict[str, Any], prog: str,
               usage: str | None = None) -> dict[str, Any]:
    """``key=value`` arguments over ``defaults`` for the small result tools (``pair_runs``,
    ``table2_stats``). Why not hydra: these tools take file paths and a few flags, have no
    schema or presets, and must accept comma-separated path lists that hydra would parse as
    lists. An unknown key or an argument without ``=`` exits naming it and the keys allowed.

    ``-h`` / ``--help`` prints ``usage`` (the tool's docstring, say) and every key with its
    default, and exits 0, as the hydra recipes' ``--help`` does."""
    if any(a in ("-h", "--help") for a in argv):
        print((usage.strip() + "\n\n") if usage else "", end="")
        print(f"usage: {prog} [key=value ...]\n\nkeys (defaults):")
        print("\n".join(f"  {k} = {v!r}" for k, v in defaults.items()))
        raise SystemExit(0)
    out = dict(defaults)
    for a in argv:
        k, sep, v = a.partition("=")
        if not sep or k not in defaults:
            raise SystemExit(f"{prog}: bad argument {a!r}; keys: {', '.join(defaults)} (key=value)")
        out[k] = v
    return out


def _debug(argv: Sequence[str]) -> bool:
    return any(a.lstrip("+").lower() in ("debug=true", "debug=1", "debug=yes") for a in argv)


def run_recipe(main: Callable[[Sequence[str]], Any], argv: Sequence[str] | None = None) -> None:
    """``main(argv)`` with every user fault as one ``error:`` line on stderr and an exit code:

    * 2: a config error (``ConfigError``: a key, a value, a path, a preset);
    * 3: an output path the run cannot write (``OutputError``, or an ``OSError`` such as
      permission denied, read-only, a file in the way, a full disk);
    * 4: a damaged file the run reads (``DamagedFileError``);
    * 130: Ctrl-C (``interrupted: rerun the same command to resume``: every stage resumes);
    * 1: anything else, with its traceback: a bug.

    ``debug=true`` on the command line prints the traceback in every case (same exit code).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = _debug(args)
    seen: list[bool] = []

    def on_sigint(signum: int, frame: Any) -> None:  # Python's own handler, remembered: a Ctrl-C
        seen.append(True)  # inside C code (seen: matplotlib's resample) can surface as another error
        signal.default_int_handler(signum, frame)

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main_thread else None
    try:
        main(args)
    except KeyboardInterrupt:
        _fail("interrupted: rerun the same command to resume", 130, debug)
    except ConfigError as err:
        _fail(f"error: {err}", err.exit_code, debug)
    except OSError as err:
        cause = _os_cause(err)
        if cause is None:
            raise
        _fail(f"error: {cause}", OutputError.exit_code, debug)  # the path is in the cause
    except Exception as err:
        # Ctrl-C inside a library's context manager can surface as another error raised while
        # handling it (seen: tensordict's to_module exit in BC training raises RuntimeError)
        if not (_interrupted(err) or seen):
            raise
        _fail("interrupted: rerun the same command to resume", 130, debug)
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)


def _interrupted(err: BaseException) -> bool:
    """Whether ``err`` was raised while a KeyboardInterrupt was being handled."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return True
        seen.add(id(err))
        err = err.__context__ or err.__cause__
    return False


def _fail(line: str, code: int, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    print(line, file=sys.stderr)
    raise SystemExit(code) from None
