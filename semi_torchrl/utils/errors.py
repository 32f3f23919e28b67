"""The errors a user can fix, each with the exit code `run_recipe` gives it.

Why a module of their own: the loaders (data, checkpoints), the range checks and the recipes
all raise them, and `utils/config.py` (which prints them) imports the range checks, which raise
them too; here they depend on nothing.
"""

from __future__ import annotations

__all__ = ["ConfigError", "DamagedFileError", "OutputError", "EXIT_CODES"]


class ConfigError(ValueError):
    """A user-facing configuration mistake (printed without a traceback by `run_recipe`)."""

    exit_code = 2


class OutputError(ConfigError):
    """An output path the run cannot write (read-only, no permission, a file in the way, a full
    disk): the user fixes the path or the disk, not the code."""

    exit_code = 3


class DamagedFileError(ConfigError):
    """A file the run reads is damaged (truncated, not the format its name says). Raise it with
    one line naming the file and what to do (delete it to redo that part, say): `run_recipe`
    prints that line and exits with 4, so a script can tell it from a typo (2)."""

    exit_code = 4


# The exit codes of `run_recipe` (documented there; tests/test_user_errors.py pins them).
EXIT_CODES = {"bug (traceback)": 1, "config": ConfigError.exit_code, "output": OutputError.exit_code,
              "damaged file": DamagedFileError.exit_code, "interrupted": 130}
