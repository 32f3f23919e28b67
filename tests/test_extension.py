"""The extension points, used from outside the package as a user would.

``docs/examples/custom_town.py`` and ``custom_method.py`` register a town and a method from
their own modules; table2's smoke preset then runs with them (``plugins=[...]``) on worker
processes, and the new method must reach the paired statistics. Each run is a subprocess, so
the registrations never leak into this test process.
"""

from __future__ import annotations

import json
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


@pytest.mark.slow
def test_table2_smoke_with_a_user_town_and_method_on_worker_processes(tmp_path):
    r = _run("benchmarks/table2.py", "--config-name", "smoke", "plugins=[custom_town,custom_method]",
             "suites=[clean]", "methods=[semi,semi_last]", "seeds=[0]",
             "job.eval.towns=[central,ladder]", "job.eval.parallel=true", "job.eval.num_workers=2",
             f"out_dir={tmp_path / 'w'}", f"results={tmp_path / 'res'}")
    assert r.returncode == 0, r.stderr[-3000:]
    stats = json.loads((tmp_path / "res" / "table2_smoke_stats.json").read_text())["suites"]["clean"]
    assert "semi_last" in stats["paired"], stats["skipped"]
    assert stats["paired"]["semi_last"]["driving_score"]["n_pairs"] == 2  # 2 towns x 1 route x 1 seed
    assert stats["design"]["semi_last"]["towns"] == ["central", "ladder"]
    assert {r["town"] for r in stats["routes"] if r["method"] == "expert"} == {"central", "ladder"}
    # the new method's run trained with its own mask: its policy stage records the method
    marker = json.loads((tmp_path / "w" / "smoke" / "clean" / "semi_last_s0" / "stages" / "policy.json").read_text())
    assert marker["result"]["method"] == "semi_last"
