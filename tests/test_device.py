"""The ``device`` key of both training loops: CPU explicitly, refused strings, CUDA where present.

Why: training must run on CUDA when one is present while the CPU stays the
bit-for-bit reference; the CUDA test is skipped on machines without one.
"""

import pytest
import torch
from test_training import (  # the same tiny data (tests/ is on sys.path)
    POLICY,
    VQ,
    buffer,
    sampler,
)

from semi_torchrl.methods import METHODS
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers import (
    PolicyTrainConfig,
    VQTrainConfig,
    load_policy,
    load_policy_vqvae,
    load_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.trainers._device import check_device, cpu_state, to_device
from semi_torchrl.trainers.checkpoint import sidecar_path
from semi_torchrl.trainers.latents import encode_frames_once

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def policy_cfg(method="semi", **kw):
    return dict(method=method, steps=4, batch_size=4, lr=1e-3, num_codes=8, ckpt_every=2,
                val_every=2, val_size=8, policy=POLICY) | kw


def vq_cfg(**kw):
    return dict(steps=4, batch_size=4, ckpt_every=2, val_every=2, val_size=8, vqvae=VQ) | kw


def pretrained_vqvae():
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return VQVAE(**VQ)


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def tensors(obj):
    if torch.is_tensor(obj):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from tensors(v)


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("good", ["cpu", "cuda", "cuda:0", "cuda:12"])
def test_device_strings_are_parsed_before_availability(good, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 16)
    assert check_device(good) == torch.device(good)


@pytest.mark.parametrize("bad", ["gpu", "CPU", "cuda:", "cuda:x", "cuda:-1", "cpu:0 ", "", None, 0,
                                 torch.device("cpu")])
def test_malformed_devices_are_refused(bad):
    with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
        check_device(bad)
    with pytest.raises(ValueError, match="device must be"):
        PolicyTrainConfig(device=bad)
    with pytest.raises(ValueError, match="device must be"):
        VQTrainConfig(device=bad)


@pytest.mark.parametrize("dev", ["cuda", "cuda:1"])
def test_cuda_without_a_cuda_device_is_refused(dev, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for make in (PolicyTrainConfig, VQTrainConfig):
        with pytest.raises(ValueError, match=rf"device='{dev}', but no CUDA device is present"):
            make(device=dev)


def test_a_cuda_index_past_the_devices_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ValueError, match=r"only 2 CUDA device\(s\) are present \(cuda:0 \.\. cuda:1\)"):
        check_device("cuda:2")


def test_cpu_helpers_are_no_ops():
    x, cpu = torch.randn(3), torch.device("cpu")
    state = torch.nn.Linear(2, 2).state_dict()
    assert to_device(x, cpu) is x and cpu_state(state, cpu) is state


# --------------------------------------------------------------------------- the CPU path
def test_explicit_cpu_equals_the_default(tmp_path):
    """device="cpu" is the default: the same weights, history and checkpoint layout."""
    a, ha = train_policy(sampler(), policy_cfg(), tmp_path / "a", val_source=sampler(),
                         progress=False, logger=None)
    b, hb = train_policy(sampler(), policy_cfg(device="cpu"), tmp_path / "b", val_source=sampler(),
                         progress=False, logger=None)
    assert ha == hb and same(a.state_dict(), b.state_dict())
    ck = torch.load(tmp_path / "b" / "policy_semi.pt", weights_only=True)
    assert ck["config"]["device"] == "cpu" and set(ck["rng"]) == {"mask", "sample", "torch"}
    va = train_vqvae(buffer(), vq_cfg(), tmp_path / "va", val_buffer=buffer(), progress=False, logger=None)
    vb = train_vqvae(buffer(), vq_cfg(device="cpu"), tmp_path / "vb", val_buffer=buffer(),
                     progress=False, logger=None)
    assert same(va.state_dict(), vb.state_dict())
    assert set(torch.load(tmp_path / "vb" / "vqvae.pt", weights_only=True)["rng"]) == {"sample", "torch"}


def test_a_checkpoint_without_device_resumes(tmp_path):
    """Checkpoints from before the key (no ``device`` in their config) still resume."""
    train_policy(sampler(), policy_cfg(steps=2), tmp_path, progress=False, logger=None)
    path = tmp_path / "policy_semi.pt"
    ck = torch.load(path, weights_only=True)
    del ck["config"]["device"]
    torch.save(ck, path)
    sidecar_path(path).unlink()  # as an old checkpoint: written before sidecars, so unverified
    _, hist = train_policy(sampler(), policy_cfg(), tmp_path, progress=False, logger=None)
    assert len(hist) == 4


# ------------------------------------------------------------------------------- CUDA
@CUDA
@pytest.mark.parametrize("method", ["semi", "oreo"])
def test_policy_trains_on_cuda_and_loads_on_cpu(tmp_path, method):
    vq = {"vqvae": pretrained_vqvae()} if METHODS[method].finetune_encoder else {}
    policy, hist = train_policy(sampler(method), policy_cfg(method, device="cuda"), tmp_path,
                                val_source=sampler(method), progress=False, logger=None, **vq)
    assert len(hist) == 4 and all(torch.isfinite(torch.tensor(h["loss"])) for h in hist)
    assert "val_loss" in hist[-1]
    assert all(p.device.type == "cpu" for p in policy.parameters())  # returned on the CPU
    path = tmp_path / f"policy_{method}.pt"
    ck = torch.load(path, weights_only=True)  # no map_location: every tensor was saved on CPU
    assert all(t.device.type == "cpu" for t in tensors(ck))
    loaded = load_policy(path, method, which="last")
    assert same(loaded.state_dict(), policy.state_dict())
    if vq:
        assert load_policy_vqvae(path, which="last") is not None
    # and it resumes on the CPU (the device is not part of what must match)
    _, more = train_policy(sampler(method), policy_cfg(method, steps=6), tmp_path,
                           val_source=sampler(method), progress=False, logger=None, **vq)
    assert len(more) == 6 and more[:4] == hist


@CUDA
def test_vqvae_trains_on_cuda_and_loads_on_cpu(tmp_path):
    model = train_vqvae(buffer(), vq_cfg(device="cuda"), tmp_path, val_buffer=buffer(),
                        progress=False, logger=None)
    assert all(p.device.type == "cpu" for p in model.parameters())
    ck = torch.load(tmp_path / "vqvae.pt", weights_only=True)
    assert all(t.device.type == "cpu" for t in tensors(ck)) and "cuda" in ck["rng"]
    assert "val_recon_loss" in ck["history"][-1]
    assert same(load_vqvae(tmp_path / "vqvae.pt").state_dict(), model.state_dict())


@CUDA
def test_latent_cache_encodes_on_cuda_without_moving_the_model():
    vq = pretrained_vqvae().eval()
    on_cpu = encode_frames_once(buffer(), vq, batch_size=16)
    on_cuda = encode_frames_once(buffer(), vq, batch_size=16, device="cuda")
    assert next(vq.parameters()).device.type == "cpu"
    a, b = on_cpu.storage[:], on_cuda.storage[:]
    assert b.get("latent").device.type == "cpu"
    torch.testing.assert_close(b.get("latent"), a.get("latent"), atol=1e-4, rtol=1e-4)
    assert (b.get("codes") == a.get("codes")).float().mean() > 0.99


def test_one_transfer_record_reads_the_same_floats():
    """``_record`` stacks the step's scalars (one sync on an accelerator): the values must be
    exactly those of ``float()`` of each, so CPU histories are unchanged."""
    from semi_torchrl.trainers._loop import _record

    g = torch.Generator().manual_seed(0)
    out = {k: torch.randn((), generator=g) * 1e3 for k in ("loss", "a", "b")}
    assert _record(out, ("loss", "a", "b")) == {k: float(v) for k, v in out.items()}
