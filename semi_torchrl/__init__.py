"""semi-torchrl: Sequential Masking Imitation Learning (SEMI) for driving, on TorchRL.

The public API, one import away::

    from semi_torchrl import (
        TOWNS, make_env, make_expert, register_town,          # towns and the driving env
        collect, load_dataset,                                # demonstrations
        VQVAE, VQEncode, SemanticMaskTransform,               # the VQ-VAE and the masks
        METHODS, Method, register_method, make_policy,        # the methods
        train_vqvae, train_policy, load_vqvae, load_policy,   # training and loading
        evaluate_policy,                                      # TorchRL rollouts on fixed routes
    )

Layers (each imports only those before it): ``utils`` (a leaf) → ``envs`` → ``data`` →
``modules`` / ``objectives`` → ``methods`` → ``trainers``, ``evaluation`` → ``pipeline`` →
the recipes. See docs/DESIGN.md; extending it: docs/extending.md.
"""

from semi_torchrl.data import collect, load_dataset
from semi_torchrl.envs import (
    TOWNS,
    MapSpec,
    Node,
    Road,
    Town,
    eval_route_seeds,
    eval_towns,
    make_env,
    make_expert,
    register_town,
    train_towns,
)
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.methods import METHODS, Method, get_method, make_policy, register_method
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform, VQEncode
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers import (
    PolicyTrainConfig,
    VQTrainConfig,
    load_policy,
    load_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.utils import __version__

__all__ = [
    "METHODS", "TOWNS", "VQVAE", "MapSpec", "Method", "Node", "PolicyTrainConfig",
    "RandomDropoutTransform", "Road", "SemanticMaskTransform", "Town", "VQEncode", "VQTrainConfig",
    "VQVAEConfig", "__version__", "collect", "eval_route_seeds", "eval_towns", "evaluate_policy",
    "get_method", "load_dataset", "load_policy", "load_vqvae", "make_env", "make_expert",
    "make_policy", "register_method", "register_town", "train_policy", "train_towns", "train_vqvae",
]
