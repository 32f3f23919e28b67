"""semi_torchrl/utils/config.py: ``--help``'s key listing and the small tools' ``key=value``
parser, through public OmegaConf API only.

Why these pins: ``--help`` must list a required key (``???``) and an interpolation as written,
unresolved, or it would fail exactly when a user asks what to set; and every tool's ``--help``
must print usage, not "bad argument '--help'".
"""

from dataclasses import dataclass, field

import pytest
from omegaconf import OmegaConf

from semi_torchrl.utils.config import describe, key_values


@dataclass
class _Inner:
    steps: int = 3  # optimiser steps
    empty: dict = field(default_factory=dict)


@dataclass
class _Schema:
    dataset_dir: str = "???"  # required: a dataset
    out_dir: str = "${dataset_dir}/out"  # where to write
    inner: _Inner = field(default_factory=_Inner)
    tags: list = field(default_factory=lambda: ["a"])


def test_describe_lists_every_leaf_as_written_with_its_comment():
    lines = describe(OmegaConf.structured(_Schema), _Schema)
    assert lines == [
        "  dataset_dir = '???'   # required: a dataset",
        "  out_dir = '${dataset_dir}/out'   # where to write",
        "  inner.steps = 3   # optimiser steps",
        "  inner.empty = {}",
        "  tags = ['a']",
    ]


def test_key_values_help_prints_usage_and_defaults_and_exits_0(capsys):
    defaults = {"a": "", "n": 3}
    for flag in ("--help", "-h"):
        with pytest.raises(SystemExit) as e:
            key_values(["a=1", flag], defaults, "python tool.py", usage="Tool: does X.\n")
        out = capsys.readouterr().out
        assert e.value.code == 0
        assert out.startswith("Tool: does X.\n\nusage: python tool.py [key=value ...]")
        assert "  a = ''\n  n = 3" in out
    assert key_values(["n=5"], defaults, "tool") == {"a": "", "n": "5"}
    with pytest.raises(SystemExit, match=r"tool: bad argument 'x=1'; keys: a, n"):
        key_values(["x=1"], defaults, "tool")
