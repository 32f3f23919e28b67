"""Training loops: resumable checkpoints reproduce an uninterrupted run; NaN/mismatch errors."""

import shutil

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.methods import METHODS
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers import load_policy, load_vqvae, train_policy, train_vqvae

LAT = (4, 4, 4)
POLICY = dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,))
CNN = dict(image_size=(16, 16), channels=(4, 4), compressor=(8,), head_hidden=(4,))
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def buffer(n=40, ep_len=10) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            "pixels": torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g),
            "latent": torch.randn(n, *LAT, generator=g),
            "codes": torch.randint(0, 8, (n, 4, 4), generator=g),
            "speed": torch.rand(n, 1, generator=g),
            "action": torch.rand(n, 3, generator=g),
            "episode": torch.arange(n) // ep_len,
            "step": torch.arange(n) % ep_len,
        },
        [n],
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    return rb


def cfg(method="semi", **kw):
    base = dict(method=method, steps=6, batch_size=4, lr=1e-3, num_codes=8, ckpt_every=3,
                policy=CNN if method == "cnn" else POLICY)
    return base | kw


def sampler(method="semi"):
    m = METHODS[method]  # a fine-tuning method (oreo) reads pixels + the cached codes
    return SequenceSampler(buffer(), m.n_s(4), seq_keys=m.frame_keys)


def vq_kw(method):
    """The pretrained VQ-VAE a fine-tuning method needs (16x16 pixels -> LAT latents), the
    same one on every call."""
    if not METHODS[method].finetune_encoder:
        return {}
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return {"vqvae": VQVAE(**VQ)}


def same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_reloads(tmp_path, method):
    policy, hist = train_policy(sampler(method), cfg(method, steps=2), tmp_path, **vq_kw(method))
    assert len(hist) == 2 and all(h["loss"] > 0 for h in hist)
    ck = torch.load(tmp_path / f"policy_{method}.pt", weights_only=True)
    assert ck["step"] == 2 and ck["config"]["method"] == method
    loaded = load_policy(tmp_path / f"policy_{method}.pt", method)
    assert same_weights(loaded, policy) and ck["config"]["policy"]["head_output"] == "sigmoid"
    assert loaded.module.tail.heads.output == "sigmoid"
    assert not list(tmp_path.glob("*.tmp"))  # atomic write left nothing behind


def test_policy_resume_matches_uninterrupted_run(tmp_path):
    full, hist_full = train_policy(sampler(), cfg(), tmp_path / "a")
    train_policy(sampler(), cfg(steps=3), tmp_path / "b")  # "interrupted" after 3 steps
    resumed, hist_res = train_policy(sampler(), cfg(), tmp_path / "b")
    assert same_weights(full, resumed)
    assert hist_full == hist_res
    other, _ = train_policy(sampler(), cfg(seed=1), tmp_path / "c")
    assert not same_weights(full, other)


def test_vqvae_trains_resumes_and_reloads(tmp_path):
    vq_cfg = dict(steps=4, batch_size=4, ckpt_every=2, vqvae=VQ)
    full = train_vqvae(buffer(), vq_cfg, tmp_path / "a")
    train_vqvae(buffer(), vq_cfg | dict(steps=2), tmp_path / "b")
    resumed = train_vqvae(buffer(), vq_cfg, tmp_path / "b")
    assert same_weights(full, resumed)
    assert same_weights(load_vqvae(tmp_path / "a" / "vqvae.pt"), full)
    hist = torch.load(tmp_path / "a" / "vqvae.pt", weights_only=True)["history"]
    assert [h["step"] for h in hist] == [1, 2, 3, 4] and "perplexity" in hist[0]



def test_vqvae_cosine_schedule_resumes_exactly_and_refuses_other_steps(tmp_path, monkeypatch):
    from semi_torchrl.trainers.vqvae import VQTrainConfig, scheduled_lr

    assert scheduled_lr(1e-3, "cosine", 0, 4) == 1e-3
    assert scheduled_lr(1e-3, "cosine", 2, 4) == pytest.approx(5e-4)
    assert scheduled_lr(1e-3, "constant", 3, 4) == 1e-3
    vq_cfg = dict(steps=4, batch_size=4, ckpt_every=2, vqvae=VQ, lr_schedule="cosine")
    full = train_vqvae(buffer(), vq_cfg, tmp_path / "a")
    const = train_vqvae(buffer(), vq_cfg | dict(lr_schedule="constant"), tmp_path / "c")
    assert not same_weights(full, const)  # the schedule changes what is trained
    train_vqvae(buffer(), vq_cfg | dict(steps=2), tmp_path / "b")  # stopped at step 2 of 2
    with pytest.raises(ValueError, match=r"steps: checkpoint 2 vs config 4 \(lr_schedule='cosine'"):
        train_vqvae(buffer(), vq_cfg, tmp_path / "b")
    shutil.rmtree(tmp_path / "b")
    import semi_torchrl.trainers.vqvae as vq_mod

    save = vq_mod.atomic_save

    def save_then_stop(obj, path):  # interrupted right after its step-2 checkpoint
        save(obj, path)
        raise KeyboardInterrupt

    monkeypatch.setattr(vq_mod, "atomic_save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_vqvae(buffer(), vq_cfg, tmp_path / "b")
    monkeypatch.setattr(vq_mod, "atomic_save", save)
    assert torch.load(tmp_path / "b" / "vqvae.pt", weights_only=True)["step"] == 2
    assert same_weights(full, train_vqvae(buffer(), vq_cfg, tmp_path / "b"))
    with pytest.raises(ValueError, match=r"lr_schedule must be one of \('constant', 'cosine'\), got 'step'"):
        VQTrainConfig(lr_schedule="step")

class NaNAfter:
    """A sequence source that starts returning NaN latents after `good` batches."""

    def __init__(self, inner, good):
        self.inner, self.good, self.calls = inner, good, 0

    def sample(self, batch_size):
        self.calls += 1
        batch = self.inner.sample(batch_size)
        if self.calls > self.good:
            batch["latent"] = torch.full_like(batch["latent"], float("nan"))
        return batch


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
    src = NaNAfter(sampler(), good=2)
    with pytest.raises(FloatingPointError, match=r"step 3.*last good checkpoint"):
        train_policy(src, cfg(steps=5, ckpt_every=1), tmp_path)
    ck = torch.load(tmp_path / "policy_semi.pt", weights_only=True)
    assert ck["step"] == 2
    assert all(torch.isfinite(v).all() for v in ck["model"].values())


def test_mismatched_checkpoints_fail_clearly(tmp_path):
    train_policy(sampler("sw"), cfg("sw", steps=1), tmp_path)
    with pytest.raises(ValueError, match="holds a 'sw' policy, expected 'semi'"):
        load_policy(tmp_path / "policy_sw.pt", "semi")
    shutil.copy(tmp_path / "policy_sw.pt", tmp_path / "policy_semi.pt")
    with pytest.raises(ValueError, match="trained with method 'sw'.*'semi'"):
        train_policy(sampler(), cfg(steps=2), tmp_path)
    with pytest.raises(ValueError, match=r"different config for \['policy.compressor'\]: policy.compressor: checkpoint \[16\] vs config \[8\]"):
        train_policy(sampler("sw"), cfg("sw", steps=2, policy=POLICY | dict(compressor=(8,))), tmp_path)
    ck = torch.load(tmp_path / "policy_sw.pt", weights_only=True)
    ck["model"]["module.compressor.0.weight"] = torch.zeros(3, 3)
    torch.save(ck, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not fit the model"):
        load_policy(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a vqvae checkpoint"):
        load_vqvae(tmp_path / "policy_sw.pt")
    with pytest.raises(ValueError, match="valid methods"):
        train_policy(sampler(), cfg("bc"), tmp_path)
    with pytest.raises(ValueError, match="single-frame"):
        train_policy(SequenceSampler(buffer(), 4, seq_keys=("pixels", "codes")), cfg("oreo"),
                     tmp_path / "o", **vq_kw("oreo"))


# ------------------------------------------------------------------ monitoring / validation
def val_sampler(method="semi"):
    """Held-out source: the last two episodes of the toy buffer."""
    m = METHODS[method]
    return SequenceSampler(buffer(), m.n_s(4), end_indices=torch.arange(20, 40), seq_keys=m.frame_keys)


@pytest.mark.parametrize("method", METHODS)
def test_validation_is_recorded_and_does_not_change_training(tmp_path, method):
    plain, _ = train_policy(sampler(method), cfg(method), tmp_path / "a", logger=None, **vq_kw(method))
    with_val, hist = train_policy(sampler(method), cfg(method, val_every=4), tmp_path / "b",
                                  val_source=val_sampler(method), logger=None, **vq_kw(method))
    assert same_weights(plain, with_val)
    assert [h["step"] for h in hist if "val_loss" in h] == [4, 6]  # every 4 and the last
    assert all(h["val_loss"] > 0 and "val_loss_steer" in h for h in hist if "val_loss" in h)
    ck = torch.load(tmp_path / "b" / f"policy_{method}.pt", weights_only=True)
    vals = [h["val_loss"] for h in hist if "val_loss" in h]
    assert ck["val"]["last_val_loss"] == vals[-1] and ck["val"]["best_val_loss"] == min(vals)


def test_validation_survives_resume(tmp_path):
    kw = dict(val_source=val_sampler(), logger=None)
    _, full = train_policy(sampler(), cfg(val_every=2), tmp_path / "a", **kw)
    train_policy(sampler(), cfg(steps=4, val_every=2), tmp_path / "b", **kw)
    _, resumed = train_policy(sampler(), cfg(val_every=2), tmp_path / "b", **kw)
    assert resumed == full  # the val subset is fixed, so even the val numbers agree


def test_validation_is_unmasked(tmp_path):
    """Val loss is Eq. 2 on the plain (unmasked) latents, chunk-size independent."""
    src = val_sampler()
    from semi_torchrl.objectives.bc import SEMIBCLoss
    from semi_torchrl.trainers.bc import _policy_val

    policy, _ = train_policy(sampler(), cfg(), tmp_path, logger=None)
    idx = torch.arange(20, 40)
    a = _policy_val(SEMIBCLoss(policy), policy, src, idx, "semi")
    b = _policy_val(SEMIBCLoss(policy), policy, src, idx, "semi", chunk=3)
    assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-5)  # chunking is weighted
    batch = src.gather(idx)
    batch["masked_latent"] = batch["latent"]
    with torch.no_grad():
        ref = SEMIBCLoss(policy)(batch)["loss"]
    assert a["val_loss"] == pytest.approx(float(ref), rel=1e-5)


def test_csv_logger_writes_windowed_means(tmp_path):
    _, hist = train_policy(sampler(), cfg(log_every=2, val_every=3), tmp_path,
                           val_source=val_sampler(), progress=False)
    scal = tmp_path / "logs" / "policy_semi" / "scalars"
    rows = [line.split(",") for line in (scal / "train" / "loss.csv").read_text().split()]
    assert [int(r[0]) for r in rows] == [2, 4, 6]
    assert float(rows[0][1]) == pytest.approx((hist[0]["loss"] + hist[1]["loss"]) / 2)
    val_rows = (scal / "val" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in val_rows] == [3, 6]


def test_logger_and_progress_options(tmp_path, capsys):
    train_policy(sampler(), cfg(steps=2), tmp_path / "a", logger="none", progress=False)
    assert not (tmp_path / "a" / "logs").exists()
    assert "policy semi" not in capsys.readouterr().err
    train_policy(sampler(), cfg(steps=2), tmp_path / "b", logger=None, progress=True)
    assert "policy semi" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown logger 'wandbb'; valid loggers: csv, tensorboard, wandb"):
        train_policy(sampler(), cfg(steps=2), tmp_path / "c", logger="wandbb")
    with pytest.raises(ValueError, match="val_every must be a positive int"):
        train_policy(sampler(), cfg(val_every=0), tmp_path / "d")


def test_vqvae_validation_and_logs(tmp_path):
    vq_cfg = dict(steps=4, batch_size=4, ckpt_every=2, log_every=2, val_every=2, vqvae=VQ)
    frames = buffer()
    train_vqvae(frames, vq_cfg, tmp_path, val_buffer=frames, progress=False)
    ck = torch.load(tmp_path / "vqvae.pt", weights_only=True)
    vals = [h for h in ck["history"] if "val_recon_loss" in h]
    assert [h["step"] for h in vals] == [2, 4]
    assert 1 <= vals[-1]["val_perplexity"] <= 8 and 0 < vals[-1]["val_code_usage"] <= 1
    assert ck["val"]["last_val_step"] == 4
    assert (tmp_path / "logs" / "vqvae" / "scalars" / "train" / "perplexity.csv").exists()
    assert (tmp_path / "logs" / "vqvae" / "scalars" / "train" / "code_usage.csv").exists()
