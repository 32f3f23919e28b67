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
