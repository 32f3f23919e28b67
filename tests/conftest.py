import os

import pytest
import torch

# Tests run on 2 cores: one torch thread avoids oversubscription with env worker processes.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def disk_free(monkeypatch):
    """``disk_free(free_bytes)`` makes ``shutil.disk_usage`` report that much free space and
    returns the list of paths it was asked about (the full-disk checks of ``utils/io.py``)."""
    import shutil
    from collections import namedtuple

    usage, seen = namedtuple("usage", "total used free"), []

    def set_free(free: int) -> list:
        monkeypatch.setattr(shutil, "disk_usage", lambda p: seen.append(p) or usage(0, 0, free))
        return seen

    return set_free


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """The smoke main job run once for the session, ``(out_dir, CompletedProcess)``: what
    test_recipes checks and re-runs, and what test_run_dir_moves copies (it costs ~30 s).
    With the AVX2 kernels the golden file was recorded with (tests/test_recipes.py).

    It logs to wandb offline (``SMOKE_LOGGER``): the acceptance run of that logger, checked
    by test_recipes from the run's own files, without a second smoke job. wandb's settings,
    cache and data go to ``<tmp>/wandb_home`` beside the run (tests/wandb_files.py), so
    nothing reaches the network or the home directory; the logger and the golden summary
    do not interact (the summary reads checkpoints and results.json, no log)."""
    import subprocess
    import sys
    from pathlib import Path

    from wandb_files import SMOKE_LOGGER, offline_env

    root = Path(__file__).resolve().parents[1]
    out = tmp_path_factory.mktemp("smoke") / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2",
           **offline_env(out.parent / "wandb_home")}
    r = subprocess.run([sys.executable, str(root / "recipes" / "semi_bc.py"), "--config-name", "smoke",
                        f"out_dir={out}", *SMOKE_LOGGER], cwd=root, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r
