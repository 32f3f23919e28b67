"""`VQEncode` against TorchRL's transform test contract.

TorchRL asks every transform to pass the cases of its `TransformBase` test class
(pytorch/rl, test/transforms/_transforms_common.py): single / serial / parallel
transformed envs, transformed serial / parallel envs, no env, inside `Compose`, before a
module, in a replay buffer, and the inverse. These are the places where a transform's
specs, `_reset`, batch sizes and pickling break, so each is exercised here on the real
driving env (`semi_torchrl.make_env`, 32x32 BEV) with a tiny untrained VQ-VAE.

Batched envs rebuild the transform in every worker from module-level factories (a
`functools.partial` pickles, a lambda does not); the VQ-VAE is seeded so every worker gets
the same weights. `ParallelEnv` spawns processes, hence `slow`.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import semi_torchrl
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig

TOWN = "grid"  # multi-lane: random actions stay on the road for a few steps
BEV = 32
CFG = VQVAEConfig(num_codes=16, embedding_dim=8, hidden_channels=16, num_res_blocks=1)
D, H, W = CFG.embedding_dim, BEV // 4, BEV // 4  # two stride-2 downsamples


def make_vqvae(seed: int = 0) -> VQVAE:
    """Same weights in every process: batched workers each build their own copy."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return VQVAE(CFG).eval()


def make_base_env(seed: int = 0) -> EnvBase:
    return semi_torchrl.make_env(TOWN, seed=seed, bev_size=BEV)


def make_transformed_env(seed: int = 0) -> EnvBase:
    return make_base_env(seed).append_transform(VQEncode(make_vqvae()))


def pixels(*batch: int) -> torch.Tensor:
    return torch.randint(0, 256, (*batch, 3, BEV, BEV), dtype=torch.uint8)


def assert_encodes(td: TensorDict, vq: VQVAE, prefix: tuple[str, ...] = ()) -> None:
    """`latent`/`codes` next to `pixels` are exactly the VQ-VAE's encoding of them."""
    pix = td[(*prefix, "pixels")]
    torch.testing.assert_close(td[(*prefix, "latent")], vq.encode(pix).detach())
    assert torch.equal(td[(*prefix, "codes")], vq.codes(pix))


def check_batched_specs(env: EnvBase, n: int) -> None:
    try:
        check_env_specs(env)
        assert env.observation_spec["latent"].shape == (n, D, H, W)
        assert env.observation_spec["codes"].shape == (n, H, W)
        roll = env.rollout(3, break_when_any_done=False)  # random actions may crash
        assert roll["next", "latent"].shape == (n, 3, D, H, W)
        assert_encodes(roll, make_vqvae(), ("next",))
    finally:
        env.close()


# ------------------------------------------------------------------------- env cases
def test_single_trans_env_check():
    # Appended to the base env, and given to TransformedEnv's constructor.
    env = make_base_env().append_transform(VQEncode(make_vqvae()))
    check_env_specs(env)
    env = TransformedEnv(make_base_env(), VQEncode(make_vqvae()))
    check_env_specs(env)
    spec = env.observation_spec
    assert spec["latent"].shape == (D, H, W) and spec["latent"].dtype == torch.float32
    assert spec["codes"].shape == (H, W) and spec["codes"].dtype == torch.int64
    assert int(spec["codes"].space.high.max()) == CFG.num_codes - 1


def test_serial_trans_env_check():
    env = SerialEnv(2, functools.partial(make_transformed_env, 0))
    check_batched_specs(env, 2)


@pytest.mark.slow
def test_parallel_trans_env_check():
    env = ParallelEnv(2, functools.partial(make_transformed_env, 0), mp_start_method="spawn")
    check_batched_specs(env, 2)


def test_trans_serial_env_check():
    env = TransformedEnv(SerialEnv(2, functools.partial(make_base_env, 0)), VQEncode(make_vqvae()))
    check_batched_specs(env, 2)


@pytest.mark.slow
def test_trans_parallel_env_check():
    base = ParallelEnv(2, functools.partial(make_base_env, 0), mp_start_method="spawn")
    check_batched_specs(TransformedEnv(base, VQEncode(make_vqvae())), 2)


def test_transform_env():
    """Reset and step each produce the encoding of the frame they return."""
    vq = make_vqvae()
    env = make_base_env().append_transform(VQEncode(vq))
    td = env.reset()
    assert_encodes(td, vq)
    td = env.rand_step(td)
    assert_encodes(td, vq, ("next",))
    assert not torch.equal(td["pixels"], td["next", "pixels"])  # a real, moving frame


# ---------------------------------------------------------------------- no-env cases
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_transform_no_env(batch):
    vq = make_vqvae()
    td = TensorDict({"pixels": pixels(*batch), "action": torch.rand(*batch, 3)}, batch)
    out = VQEncode(vq)(td)
    assert out["latent"].shape == (*batch, D, H, W) and out["codes"].shape == (*batch, H, W)
    assert_encodes(out, vq)
    with pytest.raises(KeyError, match="pixels"):
        VQEncode(vq)(td.exclude("pixels"))


def test_transform_compose():
    vq = make_vqvae()
    td = TensorDict({"pixels": pixels(4)}, [4])
    t = Compose(VQEncode(vq))
    assert_encodes(t(td.clone()), vq)
    assert_encodes(t._call(td.clone()), vq)  # the path TransformedEnv.step takes


def test_transform_model():
    vq = make_vqvae()
    head = TensorDictModule(
        nn.Sequential(nn.Flatten(-3), nn.Linear(D * H * W, 2)), in_keys=["latent"], out_keys=["out"]
    )
    model = nn.Sequential(VQEncode(vq), head)
    td = model(TensorDict({"pixels": pixels(5)}, [5]))
    assert td["out"].shape == (5, 2)
    assert_encodes(td, vq)


@pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
@pytest.mark.parametrize("how", ["append_transform", "constructor"])
def test_transform_rb(rbclass, how):
    vq = make_vqvae()
    if how == "constructor":
        rb = rbclass(storage=LazyTensorStorage(10), transform=VQEncode(vq))
    else:
        rb = rbclass(storage=LazyTensorStorage(10))
        rb.append_transform(VQEncode(vq))
    rb.extend(TensorDict({"pixels": pixels(10), "action": torch.rand(10, 3)}, [10]))
    s = rb.sample(4)
    assert s["latent"].shape == (4, D, H, W) and s["codes"].shape == (4, H, W)
    assert_encodes(s, vq)


def test_transform_inverse():
    """No inverse: `inv` (run by `ReplayBuffer.extend`) is the identity and stores raw pixels."""
    vq = make_vqvae()
    t = VQEncode(vq)
    td = TensorDict({"pixels": pixels(3)}, [3])
    back = t.inv(td)
    assert set(back.keys()) == {"pixels"} and torch.equal(back["pixels"], td["pixels"])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(3), transform=VQEncode(vq))
    rb.extend(td)
    stored = rb.storage[:]
    assert "latent" not in stored.keys() and torch.equal(stored["pixels"], td["pixels"])


def test_finetune_env_path_keeps_no_graph():
    """finetune=True: gradients on the training path (forward) only, never in env rollouts."""
    t = VQEncode(make_vqvae(), finetune=True)
    env = make_base_env().append_transform(t)
    check_env_specs(env)
    roll = env.rollout(3, break_when_any_done=False)
    assert not roll["latent"].requires_grad and not roll["next", "latent"].requires_grad
    assert t(TensorDict({"pixels": pixels(2)}, [2]))["latent"].requires_grad
