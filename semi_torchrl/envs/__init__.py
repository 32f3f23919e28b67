"""Towns, the driving env, its BEV, the action mapping, the expert and manual driving.

The bottom layer: depends on highway-env, gymnasium and TorchRL only. A town is a
:class:`MapSpec` of :class:`Node` and :class:`Road` plus a traffic count; add one with
:func:`register_town` (docs/extending.md).
"""

from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.expert import make_expert
from semi_torchrl.envs.make import make_env
from semi_torchrl.envs.torchrl_env import DictObsEnv
from semi_torchrl.envs.town_map import MapSpec, Node, Road
from semi_torchrl.envs.towns import (
    TOWNS,
    Town,
    eval_route_seeds,
    eval_towns,
    get_town,
    register_town,
    train_towns,
    user_towns,
)

__all__ = ["TOWNS", "DictObsEnv", "DrivingEnv", "MapSpec", "Node", "Road", "Town", "eval_route_seeds",
           "eval_towns", "get_town", "make_env", "make_expert", "register_town", "train_towns",
           "user_towns"]
