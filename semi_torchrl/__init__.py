"""semi-torchrl: Sequential Masking Imitation Learning (SEMI) for driving, on TorchRL.

The main entry points, one import away::

    from semi_torchrl import (TOWNS, make_env, make_expert, VQEncode, SemanticMaskTransform,
                              make_policy, evaluate_policy, METHODS)

Layers (each imports only those before it): ``envs`` → ``data`` → ``modules`` /
``objectives`` → ``methods`` → ``trainers``, ``evaluation`` → ``pipeline`` → the recipes;
``utils`` is a leaf (atomic I/O, config composition, stages) that recipes may import too. See docs/DESIGN.md.
"""

from semi_torchrl.utils import __version__
from semi_torchrl.envs import (
    TOWNS,
    Town,
    eval_route_seeds,
    eval_towns,
    make_env,
    make_expert,
    train_towns,
)
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.methods import METHODS, Method, get_method, make_policy
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform, VQEncode
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig

__all__ = [
    "METHODS", "TOWNS", "VQVAE", "Method", "RandomDropoutTransform", "SemanticMaskTransform", "Town",
    "VQEncode", "VQVAEConfig", "__version__", "eval_route_seeds", "eval_towns", "evaluate_policy",
    "get_method", "make_env", "make_expert", "make_policy", "train_towns",
]
