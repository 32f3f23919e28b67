"""Collection and evaluation past one machine: the ``backend: local | ray`` switch.

Why a package of its own: the local code (``semi_torchrl.data.collect``,
``semi_torchrl.evaluation.evaluate_policy``) stays free of any cluster concern, and Ray is an
optional dependency (``pip install -e .[ray]``): this package imports without it and imports
Ray only when a Ray function runs. Inside every Ray worker the rollouts are still TorchRL's
(a ``Collector`` over the worker's episode stripe; ``evaluate_policy``'s ``env.rollout``), and
the driver commits what comes back in a fixed order, so the Ray backend writes the same
dataset, bit for bit, and the same ``routes.jsonl`` as the local one.
"""

from semi_torchrl.distributed.backend import BACKENDS, check_backend, collect_with, evaluate_rows
from semi_torchrl.distributed.ray import (
    INSTALL_HINT,
    RayOptions,
    RayWorkerError,
    evaluate_ray,
    init_ray,
    require_ray,
)
from semi_torchrl.distributed.ray_collection import collect_ray, drive_ray

__all__ = ["BACKENDS", "INSTALL_HINT", "RayOptions", "RayWorkerError", "check_backend",
           "collect_ray", "collect_with", "drive_ray", "evaluate_ray", "evaluate_rows", "init_ray", "require_ray"]
