"""``make_env``: a town of the suite as a TorchRL environment.

The gymnasium :class:`~semi_torchrl.driving_env.DrivingEnv` becomes a TorchRL ``EnvBase``
through :class:`~semi_torchrl.envs.torchrl_env.DictObsEnv` (its Dict observation becomes
TensorDict entries, at the root and under ``"next"``, with a ``step_count``): the same specs
and values as ``TransformedEnv(GymWrapper(env), StepCounter())``, at a third of its per-step
cost (why: ``torchrl_env.py``). The result passes ``check_env_specs`` and runs inside
``SerialEnv``/``ParallelEnv`` and TorchRL collectors (build it with ``functools.partial``);
``env.append_transform(t)`` returns it with transforms.
"""

from __future__ import annotations

from typing import Any, Literal

from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.torchrl_env import DictObsEnv
from semi_torchrl.envs.towns import check_collection_seed, check_seed, get_town, is_eval_seed


def make_env(
    town: str,
    *,
    seed: int,
    split: Literal["collect", "eval"] | None = None,
    device: str | None = None,
    **options: Any,
) -> DictObsEnv:
    """A seeded TorchRL env of ``town``.

    Args:
        town: a key of :data:`semi_torchrl.TOWNS`.
        seed: the first episode's seed (an evaluation route when in the reserved eval range);
            later episodes continue the seeded random stream.
        split: ``"collect"`` refuses evaluation seeds (demonstrations never see an eval route),
            ``"eval"`` requires one; ``None`` checks nothing.
        device: TorchRL device of the outputs (default CPU).
        **options: passed to :class:`DrivingEnv` (``bev_size``, ``meters_per_pixel``,
            ``policy_frequency``, ``simulation_frequency``, ``max_steps``, ``density``,
            ``confounded``, ``expert``, ``offroad_is_collision``, ``render_mode``).
    """
    get_town(town)
    seed = check_seed(seed)
    if split == "collect":
        check_collection_seed(seed)
    elif split == "eval":
        if not is_eval_seed(seed):
            raise ValueError(f"split='eval' needs an evaluation route seed, got {seed}")
    elif split is not None:
        raise ValueError(f"split must be 'collect', 'eval' or None, got {split!r}")
    env = DictObsEnv(DrivingEnv(town, **options), device=device)
    env.set_seed(seed)
    return env
