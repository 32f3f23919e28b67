"""The run loggers (semi_torchrl/utils/loggers.py): every backend gets the scalars csv gets.

One tiny BC run per backend (csv, tensorboard, mlflow, wandb offline), each read back from the
backend's own files, must hold the same names, steps and values as the CSV files: no backend
path drops or renames a scalar. wandb runs offline (no network) and its files stay inside
the run's log directory.
"""

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from wandb_files import read_wandb  # the wandb offline-file reader (tests/ is on sys.path)

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.methods import METHODS
from semi_torchrl.trainers import train_policy
from semi_torchrl.utils.loggers import LOGGERS, check_logger, make_logger

LAT = (4, 4, 4)
CFG = dict(method="semi", steps=6, batch_size=4, lr=1e-3, num_codes=8, ckpt_every=6, log_every=2,
           val_every=3, val_size=8, policy=dict(latent_shape=LAT, compressor=(8,), head_hidden=(4,)))


def _sampler() -> SequenceSampler:
    g = torch.Generator().manual_seed(0)
    n = 30
    td = TensorDict({"latent": torch.randn(n, *LAT, generator=g), "codes": torch.randint(0, 8, (n, 4, 4), generator=g),
                     "speed": torch.rand(n, 1, generator=g),
                     "action": torch.rand(n, 3, generator=g), "episode": torch.arange(n) // 10,
                     "step": torch.arange(n) % 10}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    m = METHODS["semi"]
    return SequenceSampler(rb, m.n_s(4), seq_keys=m.frame_keys)


def _train(out: Path, logger: str) -> None:
    torch.manual_seed(0)
    train_policy(_sampler(), CFG, out, val_source=_sampler(), logger=logger, progress=False)


def read_csv(logs: Path) -> dict[str, list[tuple[int, float]]]:
    out = {}
    for f in sorted((logs / "policy_semi" / "scalars").rglob("*.csv")):
        name = f.relative_to(logs / "policy_semi" / "scalars").with_suffix("").as_posix()
        out[name] = [(int(s), float(v)) for s, v in (ln.split(",") for ln in f.read_text().split())]
    return out


def read_tensorboard(logs: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = {p.parent for p in logs.rglob("events.out.tfevents*")}
    acc = EventAccumulator(str(events))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_mlflow(logs: Path) -> dict[str, list[tuple[int, float]]]:
    """The file store's metric files: ``<run>/metrics/<name>``, lines ``<time> <value> <step>``."""
    (metrics,) = list(logs.glob("mlruns/*/*/metrics"))
    out = {}
    for f in sorted(p for p in metrics.rglob("*") if p.is_file()):
        rows = [ln.split() for ln in f.read_text().splitlines()]
        out[f.relative_to(metrics).as_posix()] = [(int(s), float(v)) for _, v, s in rows]
    return out


@pytest.fixture
def wandb_offline(monkeypatch, tmp_path):
    """wandb offline, its config and cache under tmp_path (nothing in the home directory)."""
    for var, sub in (("WANDB_CONFIG_DIR", "cfg"), ("WANDB_CACHE_DIR", "cache"), ("WANDB_DATA_DIR", "data")):
        monkeypatch.setenv(var, str(tmp_path / "wandb_home" / sub))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")


@pytest.fixture(scope="module")
def csv_scalars(tmp_path_factory):
    out = tmp_path_factory.mktemp("csv")
    _train(out, "csv")
    return read_csv(out / "logs")


def _same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for name, rows in want.items():
        assert [s for s, _ in got[name]] == [s for s, _ in rows], name
        assert [v for _, v in got[name]] == pytest.approx([v for _, v in rows], rel=1e-6), name


def test_the_csv_reference_has_train_and_val_scalars(csv_scalars):
    assert {"train/loss", "val/loss"} <= set(csv_scalars)
    assert [s for s, _ in csv_scalars["train/loss"]] == [2, 4, 6]
    assert [s for s, _ in csv_scalars["val/loss"]] == [3, 6]


@pytest.mark.parametrize("kind", ["tensorboard", "mlflow", "wandb"])
def test_every_backend_gets_the_csv_scalars(tmp_path, monkeypatch, request, csv_scalars, kind):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    if kind == "wandb":
        request.getfixturevalue("wandb_offline")
    _train(tmp_path, kind)
    logs = tmp_path / "logs"
    read = {"tensorboard": read_tensorboard, "mlflow": read_mlflow, "wandb": read_wandb}[kind]
    _same(read(logs), csv_scalars)
    if kind == "wandb":  # the run's own files, inside the run's log dir
        assert list(logs.glob("wandb/offline-run-*/run-*.wandb"))


def test_names_and_missing_packages_are_one_line_errors(monkeypatch):
    with pytest.raises(ValueError, match="unknown logger 'wandbb'; valid loggers: " + ", ".join(LOGGERS)):
        check_logger("wandbb")
    real = importlib.util.find_spec
    for kind in ("wandb", "tensorboard", "mlflow"):
        module = "mlflow" if kind == "mlflow" else kind
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, m=module: None if name == m else real(name, *a))
        with pytest.raises(ValueError, match=rf"pip install semi-torchrl\[{kind}\]$") as err:
            make_logger(kind, "unused", "x")
        assert "\n" not in str(err.value)
    monkeypatch.setattr(importlib.util, "find_spec", real)
    assert make_logger("none", "unused", "x") is None
