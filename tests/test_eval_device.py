"""Evaluation's ``device``: the networks on an accelerator, the simulator and records on the CPU.

What runs everywhere: the CPU path is the old one (the same objects, the same results), the
wrapper that moves a policy's keys to a device and back gives the bare actor's outputs, a pinned
encoder stays where it was put when TorchRL moves the env's transforms, and a CUDA device that
is absent (or not asked of Ray) is refused before any env is built. The CUDA drive itself runs
where a GPU is present and is skipped elsewhere.
"""

import pytest
import torch
from tensordict import TensorDict
from test_user_errors import (  # the recipes' one-line errors (tests/ is on sys.path)
    fails,
    one_line,
    recipe,
)
from torchrl.envs.transforms import Compose, UnsqueezeTransform

from semi_torchrl.distributed.ray import evaluate_ray
from semi_torchrl.evaluation.device import OnDevice, models_on, on_device
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.evaluation.invariant import RowwiseActor
from semi_torchrl.methods import make_policy
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE

CPU = torch.device("cpu")
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
LAT = (4, 8, 8)
KW = dict(method="semi", towns=["village"], num_routes=2, max_steps=12, env_options=dict(bev_size=32))


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    vq = VQVAE(**VQ).eval()
    policy = make_policy("semi", n_s=3, latent_shape=LAT, compressor=(16,), head_hidden=(8,))
    return policy.with_latent_key("latent"), vq


def test_the_cpu_path_keeps_the_callers_objects(nets):
    policy, vq = nets
    assert models_on(CPU, policy, vq, None) == (policy, vq, None)  # no copy, no move
    assert on_device(policy, policy, CPU) is policy
    assert on_device("baseline actor", None, torch.device("meta")) == "baseline actor"  # no network


def test_on_device_gives_the_bare_actors_outputs_and_skips_the_masked_rows(nets):
    policy, _ = nets
    td = TensorDict({"latent": torch.randn(3, *policy.module.in_shape), "speed": torch.rand(3, 1),
                     "_step": torch.tensor([True, False, True]), "other": torch.zeros(3, 2)}, batch_size=[3])
    want = RowwiseActor(policy)(td.clone())
    wrapped = OnDevice(RowwiseActor(policy), CPU, in_keys=policy.in_keys, out_keys=policy.out_keys)
    got = wrapped(td)
    assert got is td and set(policy.out_keys) <= set(got.keys())
    for k in policy.out_keys:
        assert torch.equal(got[k], want[k]) and got[k].device == CPU
    assert torch.equal(got["other"], torch.zeros(3, 2))  # keys the policy does not read stay


def test_a_pinned_encoder_stays_put_when_torchrl_moves_the_transforms(nets):
    _, vq = nets
    pixels = torch.rand(2, 3, 32, 32)
    free, pinned = VQEncode(VQVAE(**VQ).eval()), VQEncode(VQVAE(**VQ).eval(), device="cpu")
    pinned.vqvae.load_state_dict(free.vqvae.state_dict())
    for (a, b) in zip(free.encode(pixels), pinned.encode(pixels), strict=True):
        assert torch.equal(a, b)
    pinned.to("meta")
    Compose(pinned, UnsqueezeTransform(-4, in_keys=["latent"])).to("meta")  # as TorchRL moves an env's
    assert next(pinned.vqvae.parameters()).device == CPU
    assert next(free.to("meta").vqvae.parameters()).device.type == "meta"
    with pytest.raises(ValueError, match="device pins a frozen encoder"):
        VQEncode(VQVAE(**VQ), finetune=True, device="cpu")


def test_explicit_cpu_equals_the_default(nets):
    policy, vq = nets
    base = [r.to_dict() for r in evaluate_policy(policy, vqvae=vq, **KW)]
    assert [r.to_dict() for r in evaluate_policy(policy, vqvae=vq, device="cpu", **KW)] == base


def test_an_absent_cuda_is_refused_before_any_env(nets, monkeypatch, tmp_path, capsys):
    policy, vq = nets
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="device='cuda', but no CUDA device is present"):
        evaluate_policy(policy, vqvae=vq, device="cuda", **KW)
    with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'cuda:N', got 'gpu'"):
        evaluate_policy(policy, vqvae=vq, device="gpu", **KW)
    code, err = fails(recipe("evaluate").main, ["device=gpu", "expert=true", f"out_dir={tmp_path / 'e'}"], capsys)
    assert (code, one_line(err)) == (2, "error: device must be 'cpu', 'cuda' or 'cuda:N', got 'gpu'")
    assert not (tmp_path / "e").exists()


def test_ray_refuses_a_gpu_drive_that_asks_ray_for_no_gpu(nets):
    policy, vq = nets
    with pytest.raises(ValueError, match=r"device=cuda on Ray needs ray.num_gpus_per_worker > 0"):
        evaluate_ray([dict(policy=policy, vqvae=vq, device="cuda", **KW)])  # before Ray starts


@CUDA
@pytest.mark.parametrize("batch_invariant", [True, False])
def test_a_drive_on_cuda_finishes_every_route_and_leaves_the_models_on_the_cpu(nets, batch_invariant):
    policy, vq = nets
    kw = dict(KW, batch=2, batch_invariant=batch_invariant)
    cpu = evaluate_policy(policy, vqvae=vq, **kw)
    gpu = evaluate_policy(policy, vqvae=vq, device="cuda", **kw)
    assert not any(r.failed for r in gpu) and [r.key for r in gpu] == [r.key for r in cpu]
    assert {p.device for p in (*policy.parameters(), *vq.parameters())} == {CPU}  # copies went to the GPU
    assert all(r.frames > 0 for r in gpu)
