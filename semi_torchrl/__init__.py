"""semi-torchrl: Sequential Masking Imitation Learning (SEMI) for driving, on TorchRL."""

from semi_torchrl.envs import make_env
from semi_torchrl.envs.towns import TOWNS, Town, eval_route_seeds, eval_towns, train_towns

__version__ = "0.1.0"

__all__ = ["TOWNS", "Town", "eval_route_seeds", "eval_towns", "make_env", "train_towns", "__version__"]
