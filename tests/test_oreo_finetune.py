"""OREO as published (encoder fine-tuned with the policy, masks from the frozen codes), the
best-on-validation checkpoint and the weight-decay knob of the BC loop."""

import importlib.util
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.methods import METHODS
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.pipeline.context import eval_vqvae
from semi_torchrl.pipeline.training import join_codes, make_sampler
from semi_torchrl.trainers import (
    PolicyTrainConfig,
    load_policy,
    load_policy_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.trainers.bc import _encode, _optimizer
from semi_torchrl.trainers.checkpoint import sidecar_path

ROOT = Path(__file__).resolve().parents[1]
LAT = (4, 4, 4)  # VQ below on 16x16 pixels: D=4, 4x4 cells
POLICY = dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,))
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)


def pretrained() -> VQVAE:
    torch.manual_seed(5)
    return VQVAE(**VQ).eval()


def frames(vq: VQVAE, n=40, ep_len=10, throttle=None) -> TensorDict:
    """Pixels + labels + the *frozen* VQ-VAE's codes (what the latent cache holds)."""
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g)
    action = torch.rand(n, 3, generator=g)
    if throttle is not None:
        action[:, 0] = throttle
    with torch.no_grad():
        codes = vq.codes(pixels)
    return TensorDict({"pixels": pixels, "codes": codes, "latent": vq.encode(pixels).detach(),
                       "speed": torch.rand(n, 1, generator=g), "action": action,
                       "episode": torch.arange(n) // ep_len, "step": torch.arange(n) % ep_len}, [n])


def buffer(td: TensorDict) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0]))
    rb.extend(td)
    return rb


def sampler(td, method="oreo", ends=None):
    m = METHODS[method]
    return SequenceSampler(buffer(td), m.n_s(4), end_indices=ends, seq_keys=m.frame_keys)


def cfg(method="oreo", **kw):
    return dict(method=method, steps=6, batch_size=4, lr=1e-2, num_codes=8, ckpt_every=3,
                policy=POLICY | ({"n_s": 4} if METHODS[method].sequence else {})) | kw


def state(m):
    return {k: v.clone() for k, v in m.state_dict().items()}


def same(a, b, prefix=""):
    a = a if isinstance(a, dict) else a.state_dict()
    b = b if isinstance(b, dict) else b.state_dict()
    keys = [k for k in a if k.startswith(prefix)]
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in keys)


class Spy:
    """A batch source that records the codes it hands to the loop."""

    def __init__(self, inner):
        self.inner, self.codes, self.pixels = inner, [], []

    @property
    def generator(self):
        return self.inner.generator

    @generator.setter
    def generator(self, g):
        self.inner.generator = g

    def sample(self, batch_size):
        b = self.inner.sample(batch_size)
        self.codes.append(b["codes"].clone())
        self.pixels.append(b["pixels"].clone())
        return b


# ---------------------------------------------------------------------- fine-tuning
def test_registry_oreo_fine_tunes_and_reads_pixels_and_codes():
    assert METHODS["oreo"].finetune_encoder and METHODS["oreo"].frame_keys == ("pixels", "codes")
    assert [m for m, r in METHODS.items() if r.finetune_encoder] == ["oreo"]
    assert METHODS["semi"].frame_keys == ("latent", "codes")


def test_oreo_trains_its_encoder_while_the_mask_codes_stay_frozen(tmp_path):
    vq = pretrained()
    before = state(vq)
    spy = Spy(sampler(frames(vq)))
    train_policy(spy, cfg(), tmp_path, vqvae=vq, logger=None, progress=False)
    assert same(vq, before)  # the caller's pretrained VQ-VAE is untouched
    tuned = load_policy_vqvae(tmp_path / "policy_oreo.pt", which="last")
    assert isinstance(tuned, VQVAE) and not tuned.training
    assert not same(tuned, before, "encoder.")  # the encoder moved ...
    rest = {k: v for k, v in before.items() if not k.startswith("encoder.")}
    assert all(torch.equal(tuned.state_dict()[k], v) for k, v in rest.items())  # ... nothing else
    for codes, pixels in zip(spy.codes, spy.pixels, strict=True):  # masks: pretrained codes
        with torch.no_grad():
            assert torch.equal(codes, vq.codes(pixels))


def test_encode_sets_a_differentiable_latent_and_keeps_the_cached_codes():
    vq = pretrained()
    td = frames(vq, n=6).exclude("latent")
    codes = torch.zeros_like(td["codes"])  # any cached codes: never recomputed
    td["codes"] = codes
    out = _encode(td, vq)
    assert "pixels" not in out.keys() and out["latent"].requires_grad
    assert out["latent"].shape == (6, *LAT) and out["codes"] is codes


def test_checkpoint_holds_the_fine_tuned_vqvae(tmp_path):
    vq = pretrained()
    policy, _ = train_policy(sampler(frames(vq)), cfg(), tmp_path / "o", vqvae=vq, logger=None,
                             progress=False)
    ck = torch.load(tmp_path / "o" / "policy_oreo.pt", weights_only=True)
    assert ck["vqvae"]["model_cfg"] == asdict(vq.cfg)
    assert ck["best"]["step"] == 6 and ck["best"]["val_loss"] is None  # no val: best = last
    assert same(load_policy_vqvae(tmp_path / "o" / "policy_oreo.pt"), ck["vqvae"]["model"])
    assert same(load_policy(tmp_path / "o" / "policy_oreo.pt"), policy)
    train_policy(sampler(frames(vq), "semi"), cfg("semi", steps=2), tmp_path / "s", vqvae=vq,
                 logger=None, progress=False)  # ignored: semi reads the cached latents
    assert "vqvae" not in torch.load(tmp_path / "s" / "policy_semi.pt", weights_only=True)
    assert load_policy_vqvae(tmp_path / "s" / "policy_semi.pt") is None


def test_fine_tuning_without_a_vqvae_fails_clearly(tmp_path):
    with pytest.raises(ValueError, match=r"'oreo' fine-tunes the VQ-VAE encoder.*pass vqvae="):
        train_policy(sampler(frames(pretrained())), cfg(), tmp_path)
    with pytest.raises(ValueError, match=r"pass vqvae=.*got dict"):
        train_policy(sampler(frames(pretrained())), cfg(), tmp_path, vqvae={})


def test_fine_tuning_resume_matches_an_uninterrupted_run(tmp_path):
    vq, td = pretrained(), frames(pretrained())
    val = sampler(td, ends=torch.arange(20, 40))
    kw = dict(vqvae=vq, val_source=val, logger=None, progress=False)
    full, hist_full = train_policy(sampler(td), cfg(val_every=2), tmp_path / "a", **kw)
    train_policy(sampler(td), cfg(steps=4, val_every=2), tmp_path / "b", **kw)  # "interrupted"
    resumed, hist_res = train_policy(sampler(td), cfg(val_every=2), tmp_path / "b", **kw)
    assert same(full, resumed) and hist_full == hist_res
    a, b = (torch.load(tmp_path / d / "policy_oreo.pt", weights_only=True) for d in "ab")
    assert same(a["vqvae"]["model"], b["vqvae"]["model"])
    assert a["best"]["step"] == b["best"]["step"] and same(a["best"]["vqvae"], b["best"]["vqvae"])
    with pytest.raises(ValueError, match="fine-tuned a VQ-VAE with config"):
        train_policy(sampler(td), cfg(steps=8, val_every=2), tmp_path / "b", vqvae=VQVAE(**VQ | {"num_codes": 16}),
                     logger=None, progress=False)


# ---------------------------------------------------------------------- best checkpoint
def test_load_gives_the_best_validation_step_and_last_on_request(tmp_path):
    """Training drives throttle to 0.95, the held-out rows want 0.05: val loss rises, so the
    best step is an early one, and the loaded weights are those of that step."""
    vq = pretrained()
    train, held_out = frames(vq, throttle=0.95), frames(vq, throttle=0.05)
    kw = dict(vqvae=vq, val_source=sampler(held_out), logger=None, progress=False)
    last, hist = train_policy(sampler(train), cfg(val_every=1), tmp_path / "run", **kw)
    ck_path = tmp_path / "run" / "policy_oreo.pt"
    ck = torch.load(ck_path, weights_only=True)
    vals = {h["step"]: h["val_loss"] for h in hist}
    best = min(vals, key=vals.get)
    assert best < 6 and ck["best"]["step"] == best == ck["val"]["best_val_step"]
    assert ck["best"]["val_loss"] == vals[best]
    # the same run stopped at the best step has exactly the best weights (val draws no RNG)
    ref, _ = train_policy(sampler(train), cfg(steps=best), tmp_path / "ref", vqvae=vq, logger=None,
                          progress=False)
    ref_vq = load_policy_vqvae(tmp_path / "ref" / "policy_oreo.pt", which="last")
    assert same(load_policy(ck_path), ref) and same(load_policy_vqvae(ck_path), ref_vq)
    assert same(load_policy(ck_path, which="last"), last)
    assert not same(load_policy_vqvae(ck_path, which="last"), ref_vq)
    with pytest.raises(ValueError, match=r"which must be one of \('best', 'last'\), got 'first'"):
        load_policy(ck_path, which="first")


# ---------------------------------------------------------------------- weight decay
@pytest.mark.parametrize("bad", [-0.1, float("nan"), True, "0.1"])
def test_weight_decay_is_validated(bad):
    with pytest.raises(ValueError, match=rf"weight_decay must be a finite number >= 0, got {bad!r}"):
        PolicyTrainConfig(weight_decay=bad)


def test_weight_decay_picks_adamw_and_zero_keeps_adam(tmp_path):
    p = [torch.nn.Parameter(torch.zeros(2))]
    assert type(_optimizer(p, PolicyTrainConfig())) is torch.optim.Adam
    opt = _optimizer(p, PolicyTrainConfig(weight_decay=0.1))
    assert isinstance(opt, torch.optim.AdamW) and opt.param_groups[0]["weight_decay"] == 0.1
    td = frames(pretrained())
    train_policy(sampler(td, "semi"), cfg("semi", steps=2), tmp_path, logger=None, progress=False)
    ck = torch.load(tmp_path / "policy_semi.pt", weights_only=True)
    del ck["config"]["weight_decay"]  # a checkpoint written before the knob existed ...
    torch.save(ck, tmp_path / "policy_semi.pt")
    sidecar_path(tmp_path / "policy_semi.pt").unlink()  # an old checkpoint had no sidecar either
    _, hist = train_policy(sampler(td, "semi"), cfg("semi", steps=3), tmp_path, logger=None,
                           progress=False)  # ... still resumes (its setting was the default)
    assert len(hist) == 3


def test_semi_bc_help_lists_weight_decay():
    import subprocess

    r = subprocess.run([sys.executable, str(ROOT / "recipes" / "semi_bc.py"), "--help"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and "policy.train.weight_decay = 0.0" in r.stdout


# ---------------------------------------------------------------------- pipeline / evaluation
def test_join_codes_is_a_row_aligned_view():
    vq = pretrained()
    td = frames(vq)
    cache = td.select("latent", "codes", "episode", "step")
    joined = join_codes(td.exclude("codes", "latent"), cache)
    assert joined["pixels"].data_ptr() == td["pixels"].data_ptr()  # no copy
    assert joined["codes"].data_ptr() == cache["codes"].data_ptr()
    b = make_sampler(joined, "oreo", 4, torch.arange(10)).sample(3)
    assert b["pixels"].shape == (3, 1, 3, 16, 16) and b["codes"].shape == (3, 1, 4, 4)
    with pytest.raises(ValueError, match="not row-aligned"):
        join_codes(td, cache[:-1])


def test_evaluation_uses_the_checkpoints_fine_tuned_vqvae(tmp_path, capsys, monkeypatch):
    vq = pretrained()
    td = frames(vq)
    train_policy(sampler(td), cfg(steps=2), tmp_path / "o", vqvae=vq, logger=None, progress=False)
    train_policy(sampler(td, "semi"), cfg("semi", steps=2), tmp_path / "s", logger=None, progress=False)
    train_vqvae(buffer(td), dict(steps=1, batch_size=4, vqvae=VQ), tmp_path / "vq")
    oreo, semi = str(tmp_path / "o" / "policy_oreo.pt"), str(tmp_path / "s" / "policy_semi.pt")
    pre = str(tmp_path / "vq" / "vqvae.pt")
    tuned = load_policy_vqvae(oreo)
    got = eval_vqvae({"policy": {"checkpoint": oreo}, "vqvae": {"checkpoint": pre}})
    assert same(got, tuned)
    got = eval_vqvae({"policy": {"checkpoint": semi}, "vqvae": {"checkpoint": pre}})
    assert not same(got, tuned, "encoder.")  # the pretrained one
    spec = importlib.util.spec_from_file_location("evaluate_recipe", ROOT / "recipes" / "evaluate.py")
    rec = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, rec)  # its dataclass looks itself up there
    spec.loader.exec_module(rec)
    base = dict(labels=None, vqvae=None, bev_size=16, expert=False, zero=False, stop=False)
    rows = rec.load_rows(OmegaConf.create(base | dict(checkpoints=[oreo])))  # no vqvae= needed
    assert same(rows[0].vqvae, tuned)
    rows = rec.load_rows(OmegaConf.create(base | dict(checkpoints=[oreo, semi], vqvae=pre)))
    assert same(rows[0].vqvae, tuned) and not same(rows[1].vqvae, tuned, "encoder.")
    assert "holds its fine-tuned VQ-VAE" in capsys.readouterr().out
