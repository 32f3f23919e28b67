"""``ema_decay``: the BC trainer validates and saves a moving average of its weights (trainers/averaging.py)."""

import pytest
import torch

from semi_torchrl.methods import METHODS
from semi_torchrl.trainers import PolicyTrainConfig, load_policy, load_policy_vqvae, train_policy
from tests.test_training import cfg, one_thread, same_weights, sampler, val_sampler, vq_kw  # noqa: F401  (one_thread: autouse fixture)


def state(m):
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


def test_ema_is_the_moving_average_and_leaves_training_unchanged(tmp_path):
    w1 = state(train_policy(sampler(), cfg(steps=1), tmp_path / "w1", logger=None)[0])
    w2 = state(train_policy(sampler(), cfg(steps=2), tmp_path / "w2", logger=None)[0])
    ema, _ = train_policy(sampler(), cfg(steps=2, ema_decay=0.25), tmp_path / "e", logger=None)
    for k, v in ema.state_dict().items():  # first update copies, the second: 0.25 w1 + 0.75 w2
        torch.testing.assert_close(v, 0.25 * w1[k] + 0.75 * w2[k])
    ck = torch.load(tmp_path / "e" / "policy_semi.pt", weights_only=True)
    assert ck["ema_n"] == 2
    raw = load_policy(tmp_path / "w2" / "policy_semi.pt", "semi")
    raw.load_state_dict(ck["train"]["model"])
    assert same_weights(raw, load_policy(tmp_path / "w2" / "policy_semi.pt", "semi"))  # trained as without
    assert same_weights(load_policy(tmp_path / "e" / "policy_semi.pt", which="last"), ema)


@pytest.mark.parametrize("method", ["semi", "oreo"])
def test_ema_run_resumes_exactly(tmp_path, method):
    kw = dict(val_source=val_sampler(method), logger=None, **vq_kw(method))
    full, hist_full = train_policy(sampler(method), cfg(method, val_every=2, ema_decay=0.5), tmp_path / "a", **kw)
    train_policy(sampler(method), cfg(method, steps=4, val_every=2, ema_decay=0.5), tmp_path / "b", **kw)
    resumed, hist_res = train_policy(sampler(method), cfg(method, val_every=2, ema_decay=0.5), tmp_path / "b", **kw)
    assert same_weights(full, resumed) and hist_full == hist_res
    a, b = (tmp_path / d / f"policy_{method}.pt" for d in "ab")
    assert same_weights(load_policy(a), load_policy(b))
    if METHODS[method].finetune_encoder:  # the fine-tuned encoder is averaged too, and resumes
        va, vb = load_policy_vqvae(a), load_policy_vqvae(b)
        assert same_weights(va, vb)
        ck = torch.load(a, weights_only=True)
        assert set(ck["train"]) == {"model", "vqvae"}


def test_ema_best_is_validated_on_the_averaged_weights(tmp_path):
    from semi_torchrl.objectives.bc import SEMIBCLoss
    from semi_torchrl.trainers.bc import _policy_val

    src = val_sampler()
    _, hist = train_policy(sampler(), cfg(val_every=2, ema_decay=0.5, val_size=20), tmp_path, val_source=src,
                           logger=None)
    ck = torch.load(tmp_path / "policy_semi.pt", weights_only=True)
    best = load_policy(tmp_path / "policy_semi.pt")
    got = _policy_val(SEMIBCLoss(best), best, src, torch.as_tensor(src.end_indices), "semi")["val_loss"]
    assert got == pytest.approx(ck["best"]["val_loss"], rel=1e-5)
    assert ck["best"]["val_loss"] == min(h["val_loss"] for h in hist if "val_loss" in h)


@pytest.mark.parametrize("bad", [1.0, -0.1, float("nan"), True, "0.9"])
def test_bad_ema_decay_is_refused(bad):
    with pytest.raises(ValueError, match=r"ema_decay must be a number in \[0, 1\) \(0: off\), got"):
        PolicyTrainConfig(ema_decay=bad)
