"""Towns, the driving env, its BEV, the action mapping, the expert and manual driving.

The bottom layer: depends on highway-env, gymnasium and TorchRL only.
"""

from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.expert import make_expert
from semi_torchrl.envs.make import make_env
from semi_torchrl.envs.torchrl_env import DictObsEnv
from semi_torchrl.envs.towns import TOWNS, Town, eval_route_seeds, eval_towns, get_town, train_towns

__all__ = ["TOWNS", "DictObsEnv", "DrivingEnv", "Town", "eval_route_seeds", "eval_towns", "get_town", "make_env",
           "make_expert", "train_towns"]
