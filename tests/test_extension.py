"""The extension points, used from outside the package as a user would.

``docs/examples/custom_town.py`` and ``custom_method.py`` register a town and a method from
their own modules; each example runs as a subprocess, so the registrations never leak into this
test process. table2's smoke preset with both (``plugins=[...]``, worker processes, the new
method in the paired statistics) is ``tests/test_table2.py``'s smoke test, which shares its run.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"


def _run(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("*.py")))
def test_every_example_runs(example):
    r = _run(str(EXAMPLES / example), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]


def test_examples_are_the_three_the_docs_promise():
    assert {p.stem for p in EXAMPLES.glob("*.py")} == {"mask_in_your_pipeline", "custom_town", "custom_method"}


def test_registration_errors_are_one_line_and_name_the_value():
    # in this process: every call fails before it registers anything, so nothing leaks
    import semi_torchrl as s
    from semi_torchrl.envs import MapSpec, Node, Road
    from semi_torchrl.envs.town_map import map_spec

    stub = MapSpec("stub", (Node("A", 0, 0, "bend"), Node("B", 50, 0, "bend")), (Road("A", "B"),))
    cases = [
        ("traffic", lambda: s.register_town(map_spec("village"), traffic=-1)),
        ("already registered", lambda: s.register_town(MapSpec("village", (Node("A", 0, 0, "bend"),), ()), traffic=1)),
        ("dead end", lambda: s.register_town(stub, traffic=1)),
        ("already registered", lambda: s.register_method(s.Method("semi", "x", "x", "latent", True))),
        ("reference row", lambda: s.register_method(s.Method("stop", "x", "x", "latent", True))),
        ("input_key", lambda: s.register_method(s.Method("mine", "x", "x", "rgb", True))),
    ]
    before = (dict(s.TOWNS), dict(s.METHODS))
    for needle, call in cases:
        with pytest.raises(ValueError) as err:
            call()
        assert needle in str(err.value) and "\n" not in str(err.value), (needle, err.value)
    assert (dict(s.TOWNS), dict(s.METHODS)) == before


def test_a_bad_plugin_is_a_one_line_config_error():
    from semi_torchrl.utils.config import ConfigError, import_plugins

    with pytest.raises(ConfigError, match="plugins: importing 'no_such_module' failed"):
        import_plugins(["no_such_module"])
    with pytest.raises(ConfigError, match="not a module name"):
        import_plugins(["my_towns.py"])
