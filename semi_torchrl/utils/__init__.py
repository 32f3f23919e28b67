"""Helpers shared by every layer and by the recipes: atomic I/O, config composition and diffs, stages.

A leaf: it imports nothing else of the package.
"""

__version__ = "0.2.0"  # the one source of the package version (pyproject.toml reads it)
