"""Helpers shared by every layer and by the recipes: atomic I/O, config composition and diffs, stages.

A leaf: it imports nothing else of the package.
"""

__version__ = "0.1.0"  # the package version (pyproject.toml); here so every layer can read it
