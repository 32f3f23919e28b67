"""Checkpoints verify against their sidecar: a truncated or altered file is one line with the same
wording from every loader, a checkpoint of another kind names both kinds, a checkpoint without a
sidecar loads with a warning, and a failed read changes no file."""

import hashlib
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.methods import METHODS
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers import (
    load_policy,
    load_policy_vqvae,
    load_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.trainers.checkpoint import (
    CheckpointError,
    DamagedCheckpointError,
    atomic_save,
    load_checkpoint,
    sidecar_path,
    verify_checkpoint,
)
from semi_torchrl.utils import io
from semi_torchrl.utils.config import ConfigError, DamagedFileError

ROOT = Path(__file__).resolve().parents[1]
LAT = (4, 4, 4)
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
POLICY = dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,))


def _buffer(n: int = 40, ep_len: int = 10) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(0)
    td = TensorDict({
        "pixels": torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g),
        "latent": torch.randn(n, *LAT, generator=g), "codes": torch.randint(0, 8, (n, 4, 4), generator=g),
        "speed": torch.rand(n, 1, generator=g), "action": torch.rand(n, 3, generator=g),
        "episode": torch.arange(n) // ep_len, "step": torch.arange(n) % ep_len}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    return rb


def _policy_cfg(method: str, steps: int = 2) -> dict:
    return dict(method=method, steps=steps, batch_size=4, lr=1e-3, num_codes=8, ckpt_every=2, policy=POLICY)


def _sampler(method: str) -> SequenceSampler:
    m = METHODS[method]
    return SequenceSampler(_buffer(), m.n_s(4), seq_keys=m.frame_keys)


def _vqvae_cfg(steps: int = 2) -> dict:
    return dict(steps=steps, batch_size=4, ckpt_every=2, vqvae=VQ)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    """One checkpoint of each kind the package writes: a VQ-VAE, a policy, and a fine-tuning
    policy (oreo: the policy file holds its VQ-VAE too)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("ckpts")
    train_vqvae(_buffer(), _vqvae_cfg(), root / "vqvae", logger=None, progress=False)
    train_policy(_sampler("sw"), _policy_cfg("sw"), root / "policy", logger=None, progress=False)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        vq = VQVAE(**VQ)
    train_policy(_sampler("oreo"), _policy_cfg("oreo"), root / "oreo", vqvae=vq, logger=None, progress=False)
    torch.set_num_threads(n)
    return {"vqvae": root / "vqvae" / "vqvae.pt", "policy": root / "policy" / "policy_sw.pt",
            "oreo": root / "oreo" / "policy_oreo.pt"}


@pytest.fixture
def copy_of(trained, tmp_path):
    """A fresh copy (with its sidecar) of one of the trained checkpoints, in the same layout."""
    def make(which: str) -> Path:
        src = trained[which]
        dest = tmp_path / src.parent.name / src.name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest)
        shutil.copy2(sidecar_path(src), sidecar_path(dest))
        return dest
    return make


def _digest(*paths: Path) -> list[str]:
    return [hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else "absent" for p in paths]


# Every entry point that reads a checkpoint of the kind, by name (a resume is one of them).
LOADERS = {
    "vqvae": {
        "load_checkpoint": lambda p: load_checkpoint(p, "vqvae"),
        "load_vqvae": load_vqvae,
        "resume": lambda p: train_vqvae(_buffer(), _vqvae_cfg(4), p.parent, logger=None, progress=False),
    },
    "policy": {
        "load_checkpoint": lambda p: load_checkpoint(p, "policy"),
        "load_policy": load_policy,
        "load_policy_vqvae": load_policy_vqvae,
        "resume": lambda p: train_policy(_sampler("sw"), _policy_cfg("sw", 4), p.parent, logger=None,
                                         progress=False),
    },
    "oreo": {
        "load_policy": load_policy,
        "load_policy_vqvae": load_policy_vqvae,
    },
}


def _errors(path: Path, which: str) -> list[str]:
    """The message of every loader of ``which`` on ``path`` (a damaged checkpoint: exit 4 from a
    recipe, as a damaged dataset), checking none changed a file."""
    before = _digest(path, sidecar_path(path))
    messages = []
    for name, load in LOADERS[which].items():
        with pytest.raises(DamagedCheckpointError) as e:
            load(path)
        assert isinstance(e.value, DamagedFileError) and isinstance(e.value, ValueError), name
        messages.append(str(e.value))
        assert _digest(path, sidecar_path(path)) == before, f"{name} changed {path}"
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    return messages


@pytest.mark.parametrize("which", LOADERS)
def test_a_truncated_checkpoint_is_one_line_with_the_same_wording_from_every_loader(copy_of, which):
    path = copy_of(which)
    saved = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(saved // 3)
    messages = _errors(path, which)
    assert len(set(messages)) == 1, messages
    (msg,) = set(messages)
    assert "\n" not in msg
    assert msg.startswith(f"{path} is damaged (size ")
    assert msg.endswith(f" at save; sha256 differs): restore it or re-run its stage (delete {path.parent})")


@pytest.mark.parametrize("which", LOADERS)
def test_a_flipped_byte_is_found(copy_of, which):
    path = copy_of(which)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # inside the tensor data: torch.load alone would not notice
    path.write_bytes(bytes(data))
    (msg,) = set(_errors(path, which))
    assert msg.startswith(f"{path} is damaged (size ") and "as at save; sha256 differs" in msg


def test_a_checkpoint_without_sidecar_warns_and_loads(trained, copy_of):
    path = copy_of("policy")
    sidecar_path(path).unlink()
    with pytest.warns(UserWarning, match="cannot verify it, loading it anyway"):
        policy = load_policy(path)
    ref = load_policy(trained["policy"])
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), ref.state_dict().values(), strict=True))
    assert not sidecar_path(path).exists()  # loading writes nothing


def test_a_truncated_checkpoint_without_sidecar_says_damaged_or_another_file(copy_of):
    path = copy_of("vqvae")
    sidecar_path(path).unlink()
    with open(path, "r+b") as f:
        f.truncate(100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CheckpointError, match=r"is damaged or not a vqvae checkpoint \(torch.load: ") as e:
            load_vqvae(path)
    assert "\n" not in str(e.value) and str(e.value).endswith(f"(delete {path.parent})")


@pytest.mark.parametrize("sidecar", [True, False])
def test_a_checkpoint_of_another_kind_names_both_kinds(copy_of, sidecar):
    vq, pol = copy_of("vqvae"), copy_of("policy")
    if not sidecar:  # then the kind is read from the checkpoint itself
        sidecar_path(vq).unlink()
        sidecar_path(pol).unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for load in (load_policy, load_policy_vqvae, lambda p: load_checkpoint(p, "policy")):
            with pytest.raises(CheckpointError) as e:
                load(vq)
            assert not isinstance(e.value, DamagedFileError) and isinstance(e.value, ConfigError)  # exit 2
            assert str(e.value) == f"{vq} is a vqvae checkpoint, not a policy checkpoint: give policy_<method>.pt"
        with pytest.raises(CheckpointError) as e:
            load_vqvae(pol)
        assert str(e.value) == f"{pol} is a policy checkpoint, not a vqvae checkpoint: give vqvae.pt"


def test_the_sidecar_records_kind_size_and_hash(trained):
    import json

    for which, kind in (("vqvae", "vqvae"), ("policy", "policy"), ("oreo", "policy")):
        path = trained[which]
        rec = json.loads(sidecar_path(path).read_text())
        size, sha = io.size_and_sha256(path)
        assert rec == {"format": 1, "kind": kind, "size": size, "sha256": sha}  # no "previous" left
        assert verify_checkpoint(path, kind) is True


def test_a_crash_between_checkpoint_and_sidecar_still_verifies(tmp_path, monkeypatch):
    """The sidecar written before the rename accepts the file still in place and the new one, so a
    kill between the two writes never makes a good checkpoint look damaged."""
    path = tmp_path / "c.pt"
    atomic_save({"kind": "policy", "step": 1}, path)
    real = os.replace

    def crash(src, dst):
        if str(dst).endswith(".pt"):
            raise KeyboardInterrupt  # killed right before the checkpoint's rename
        return real(src, dst)

    monkeypatch.setattr(io.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_save({"kind": "policy", "step": 2}, path)
    monkeypatch.setattr(io.os, "replace", real)
    assert load_checkpoint(path, "policy")["step"] == 1  # the old file, accepted by the new record
    atomic_save({"kind": "policy", "step": 3}, path)
    assert load_checkpoint(path, "policy")["step"] == 3


def test_evaluate_recipe_prints_the_same_one_line(copy_of, tmp_path):
    path = copy_of("policy")
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    expected = _errors(path, "policy")[0]
    r = subprocess.run([sys.executable, str(ROOT / "recipes" / "evaluate.py"), f"checkpoints=[{path}]",
                        f"out_dir={tmp_path / 'eval'}"], capture_output=True, text=True, timeout=300)
    assert r.returncode == DamagedFileError.exit_code, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == f"error: {expected}"
