"""The run loggers: which TorchRL loggers a config may name, building and closing them, videos.

Why here (``utils``) and not in ``trainers``: the training loops log scalars and the evaluation
stage logs videos through the same loggers, and ``trainers`` and ``evaluation`` may not import
each other (tests/test_architecture.py).

* ``csv`` (default), ``tensorboard``, ``wandb``, ``mlflow``: TorchRL's loggers, built by its
  `get_logger` (mlflow: `MLFlowLogger` directly, to choose the tracking URI), all writing
  inside the run: ``<log_dir>/<exp_name>/`` (csv, tensorboard), ``<log_dir>/wandb/`` (wandb's
  run folders), ``<log_dir>/mlruns/`` (an MLflow file store); ``none``: no logger.
* `check_logger` validates the name and that the backend's package is installed *before*
  a stage runs (a typo, or a missing extra, found after hours of data collection is a waste).
* wandb follows its own environment: ``WANDB_MODE=offline`` logs without an account (the run
  is synced later with ``wandb sync``), ``WANDB_PROJECT`` (default ``semi_torchrl``),
  ``WANDB_RUN_GROUP``. mlflow follows ``MLFLOW_TRACKING_URI`` when set (a server, a database).
* `log_video_file` sends an already-encoded video file to the logger: TorchRL's own
  ``log_video`` needs moviepy (wandb, tensorboard) or torchcodec (mlflow, csv's mp4), which
  are not dependencies, while the file is already there (``evaluation/video_files.py``).
"""

from __future__ import annotations

import importlib.util
import os
import weakref
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, get_logger
from torchrl.record.loggers.mlflow import MLFlowLogger
from torchrl.record.loggers.tensorboard import TensorboardLogger
from torchrl.record.loggers.wandb import WandbLogger

__all__ = ["LOGGERS", "check_logger", "close_logger", "log_video_file", "make_logger", "made_here",
           "make_video_logger"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")
# logger -> (module it imports, pyproject extra that installs it)
_NEEDS = {"tensorboard": ("tensorboard", "tensorboard"), "wandb": ("wandb", "wandb"),
          "mlflow": ("mlflow", "mlflow")}
_MADE: weakref.WeakSet[Logger] = weakref.WeakSet()  # loggers make_logger built (and so may close)


def check_logger(kind: str) -> str:
    """``kind`` if it names a logger whose package is installed, else a one-line ValueError
    (an unknown name lists the valid ones; a missing package names the pip extra)."""
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; valid loggers: {', '.join(LOGGERS)}")
    if kind in _NEEDS:
        module, extra = _NEEDS[kind]
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"logger {kind!r} needs the {module} package: pip install semi-torchrl[{extra}]")
    return kind


def make_logger(kind: str | Logger | None, log_dir: str | Path, exp_name: str) -> Logger | None:
    """A TorchRL logger for experiment ``exp_name`` writing under ``log_dir`` (None or "none":
    no logger; a Logger instance is returned as is, and left open by `TrainMonitor`)."""
    if kind is None or isinstance(kind, Logger):
        return kind
    if check_logger(kind) == "none":
        return None
    log_dir = Path(log_dir)
    if kind == "mlflow":
        logger = _mlflow_logger(log_dir, exp_name)
    elif kind == "wandb":
        logger = _wandb_logger(log_dir, exp_name)
    else:
        logger = get_logger(kind, logger_name=str(log_dir), experiment_name=exp_name)
    _MADE.add(logger)
    return logger


def make_video_logger(kind: str | None, log_dir: str | Path, exp_name: str) -> Logger | None:
    """The logger evaluation videos go to: `make_logger`'s, except none for csv (the video
    files beside the report are the csv run's videos) and for tensorboard without moviepy
    (it could not take them): an empty experiment would only add a folder."""
    if kind in (None, "csv") or check_logger(kind) == "none":
        return None
    if kind == "tensorboard" and importlib.util.find_spec("moviepy") is None:
        return None
    return make_logger(kind, log_dir, exp_name)


def _wandb_logger(log_dir: Path, exp_name: str) -> Logger:
    """wandb's files go to ``log_dir/wandb/`` (``dir=log_dir``), inside the run directory."""
    try:
        return get_logger("wandb", logger_name=str(log_dir), experiment_name=exp_name,
                          wandb_kwargs={"project": os.environ.get("WANDB_PROJECT") or "semi_torchrl"})
    except Exception as err:  # wandb's own errors (no API key, no network) are long and nested
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"logger 'wandb' could not start a run ({first}); "
                         "set WANDB_MODE=offline to log without an account") from err


def _mlflow_logger(log_dir: Path, exp_name: str) -> Logger:
    """An MLflow file store at ``log_dir/mlruns`` unless ``MLFLOW_TRACKING_URI`` names another.

    MLflow >= 3.10 refuses file stores unless ``MLFLOW_ALLOW_FILE_STORE`` is set, and a
    database store needs SQLAlchemy, which mlflow-skinny lacks; so for our own file store the
    variable is set (a user's explicit value is kept).
    """
    uri = os.environ.get("MLFLOW_TRACKING_URI") or (log_dir / "mlruns").resolve().as_uri()
    if uri.startswith("file:"):
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    return MLFlowLogger(exp_name=exp_name, tracking_uri=uri)


def made_here(logger: Logger | None) -> bool:
    """Whether `make_logger` built ``logger`` (its owner may then close it)."""
    return logger is not None and logger in _MADE


def close_logger(logger: Logger | None) -> None:
    """Flush and finish ``logger``'s run: wandb's ``finish`` (its offline files are complete
    only then), TensorBoard's writer, MLflow's active run (a second `MLFlowLogger` in the same
    process could not start its run while the first one is active)."""
    if logger is None:
        return
    close = getattr(logger, "close", None)
    if callable(close):
        close()
    if isinstance(logger, MLFlowLogger):
        import mlflow

        mlflow.end_run()


def log_video_file(logger: Logger | None, name: str, path: str | Path, video: Any = None, *,
                   step: int = 0, fps: int = 5) -> bool:
    """Send the video file ``path`` (its frames ``video``: ``[1, T, C, H, W]`` uint8) to
    ``logger`` under ``name``; True if the logger took it.

    wandb: the file as a ``wandb.Video`` (no moviepy needed for a file); mlflow: the file as
    an artifact under ``videos/``; tensorboard: ``log_video`` of the frames when moviepy is
    installed (TensorBoard's video summary needs it), else nothing; csv: nothing (the file
    beside the report is the run's video); another Logger: its ``log_video`` of the frames.
    """
    path = Path(path)
    if logger is None or isinstance(logger, CSVLogger):
        return False
    if isinstance(logger, WandbLogger):
        import wandb

        logger.experiment.log({name: wandb.Video(str(path), format=path.suffix.lstrip("."))})
        return True
    if isinstance(logger, MLFlowLogger):
        import mlflow

        mlflow.MlflowClient().log_artifact(logger.experiment.info.run_id, str(path), "videos")
        return True
    if video is None:
        return False
    if isinstance(logger, TensorboardLogger) and importlib.util.find_spec("moviepy") is None:
        return False
    logger.log_video(name, video, step=step, fps=fps)
    return True
