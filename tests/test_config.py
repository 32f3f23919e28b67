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


def test_eval_first_route_key_range_stage_identity_and_backend():
    """eval.first_route (the main job) / first_route (recipes/evaluate.py): 0 by default and
    left out of the evaluate stage's identity there (finished runs stay reusable); a negative
    value, routes past the last evaluation route and the Ray backend past 0 are refused."""
    from pathlib import Path

    from semi_torchrl.envs.towns import MAX_EVAL_ROUTES
    from semi_torchrl.pipeline import stages as st
    from semi_torchrl.pipeline.config import EvaluateConfig, SemiBCConfig
    from semi_torchrl.utils.config import ConfigError, compose_config

    root = Path(__file__).resolve().parents[1] / "recipes" / "configs"
    assert SemiBCConfig().eval.first_route == 0 and EvaluateConfig().first_route == 0

    def cfg(*over):
        return compose_config(root, "semi_bc", list(over), schema=SemiBCConfig)

    default, later = st.stage_configs(cfg()), st.stage_configs(cfg("eval.first_route=50", "eval.num_routes=50"))
    assert "first_route" not in default["evaluate"]["eval"] and later["evaluate"]["eval"]["first_route"] == 50
    assert later["select"] == default["select"]  # validation routes are collection seeds: not moved
    with pytest.raises(ConfigError, match="first_route"):
        cfg("eval.first_route=-1")
    assert st.check_first_route(MAX_EVAL_ROUTES - 10, 10, "local") == MAX_EVAL_ROUTES - 10
    with pytest.raises(ConfigError, match="evaluation routes"):
        st.check_first_route(MAX_EVAL_ROUTES - 9, 10, "local")
    with pytest.raises(ConfigError, match="backend=ray"):
        st.check_first_route(50, 10, "ray")
    assert st.check_first_route(0, 10, "ray") == 0
    with pytest.raises(ConfigError, match="first_route"):
        compose_config(root, "evaluate", ["first_route=-2"], schema=EvaluateConfig)
