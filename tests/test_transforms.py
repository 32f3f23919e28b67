"""Masks of §3.2 and VQ encoding as TorchRL transforms: every semantic rule is checked."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform, VQEncode
from semi_torchrl.modules.vqvae import VQVAE


def seq_td(b=3, t=4, d=5, h=6, w=6, k=8, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    latent = torch.rand(b, t, d, h, w, generator=g) + 0.5  # strictly positive
    codes = torch.randint(0, k, (b, t, h, w), generator=g)
    return TensorDict({"latent": latent, "codes": codes, "action": torch.rand(b, 3)}, [b])


def ratio(out: TensorDict, td: TensorDict) -> torch.Tensor:
    """masked / latent: the applied mask, broadcast to the masked shape."""
    return out["masked_latent"] / td["latent"].unsqueeze(1)


def reference_masks(codes, keep, first_frame):
    """Loop reference: mask[b, m, t, y, x] = keep[b, m, codes[b, t_ref, y, x]]."""
    b_, t_, h_, w_ = codes.shape
    m_ = keep.shape[1]
    out = torch.zeros(b_, m_, t_, h_, w_)
    for b in range(b_):
        for m in range(m_):
            for t in range(t_):
                for y in range(h_):
                    for x in range(w_):
                        c = codes[b, 0 if first_frame else t, y, x]
                        out[b, m, t, y, x] = keep[b, m, c]
    return out


@pytest.mark.parametrize("reference", ["first_frame", "per_frame"])
def test_matches_loop_reference(reference):
    td = seq_td(b=2, t=3, d=2, h=3, w=3, k=5)
    p = 0.4
    tr = SemanticMaskTransform(5, p, 3, reference=reference, generator=123)
    out = tr(td)
    keep = (torch.rand(2, 3, 5, generator=torch.Generator().manual_seed(123)) >= p).float()
    expected = reference_masks(td["codes"], keep, reference == "first_frame") / (1 - p)
    torch.testing.assert_close(ratio(out, td), expected[:, :, :, None].expand_as(ratio(out, td)))


def test_first_frame_mask_shared_across_channels_frames_and_code():
    td = seq_td()
    out = SemanticMaskTransform(8, 0.5, 4, generator=1)(td)
    r = ratio(out, td)  # [B, M, T, D, h, w]
    assert torch.allclose(r, r[:, :, :1, :1].expand_as(r))  # same over frames and channels
    vals = set(torch.round(r, decimals=4).unique().tolist())
    assert vals <= {0.0, 2.0}
    cell = r[:, :, 0, 0]  # [B, M, h, w]
    codes0 = td["codes"][:, 0]
    for b in range(3):
        for m in range(4):
            for k in codes0[b].unique():
                assert cell[b, m][codes0[b] == k].unique().numel() == 1


def test_per_frame_follows_each_frames_codes():
    td = seq_td(t=2, k=8)
    # Frame 1 shows frame 0's objects moved one cell right: per_frame masks move with them.
    td["codes"][:, 1] = torch.roll(td["codes"][:, 0], 1, dims=-1)
    per = ratio(SemanticMaskTransform(8, 0.5, 4, reference="per_frame", generator=2)(td), td)
    first = ratio(SemanticMaskTransform(8, 0.5, 4, reference="first_frame", generator=2)(td), td)
    torch.testing.assert_close(per[:, :, 1], torch.roll(per[:, :, 0], 1, dims=-1))
    torch.testing.assert_close(first[:, :, 1], first[:, :, 0])
    assert not torch.equal(per[:, :, 1], first[:, :, 1])


def test_drop_rate_matches_mask_prob_and_copies_differ():
    n, k, p = 2000, 16, 0.6
    codes = torch.arange(k).view(1, 4, 4).expand(n, 4, 4)  # one cell per code
    td = TensorDict({"latent": torch.ones(n, 2, 4, 4), "codes": codes}, [n])
    out = SemanticMaskTransform(k, p, 4, generator=3)(td)
    dropped = out["masked_latent"] == 0
    assert out["masked_latent"].shape == (n, 4, 2, 4, 4)  # single frame: OREO layout
    assert abs(dropped.float().mean().item() - p) < 0.01
    per_code = dropped[:, :, 0].float().mean((0, 1)).flatten()
    assert (per_code - p).abs().max() < 0.03  # every code dropped at the same rate
    copies = dropped[:, :, 0].flatten(2)  # [n, M, cells]
    assert (copies[:, 0] != copies[:, 1]).any(1).float().mean() > 0.9


def test_rescale_and_no_rescale_and_zero_prob():
    td = seq_td()
    r = ratio(SemanticMaskTransform(8, 0.75, 2, generator=4)(td), td)
    assert set(torch.round(r, decimals=4).unique().tolist()) <= {0.0, 4.0}
    r = ratio(SemanticMaskTransform(8, 0.75, 2, rescale=False, generator=4)(td), td)
    assert set(torch.round(r, decimals=4).unique().tolist()) <= {0.0, 1.0}
    out = SemanticMaskTransform(8, 0.0, 2)(td)
    torch.testing.assert_close(out["masked_latent"], td["latent"].unsqueeze(1).expand(3, 2, 4, 5, 6, 6))


def test_rescale_preserves_mean_over_draws():
    td = TensorDict({"latent": torch.ones(4000, 1, 2, 2), "codes": torch.zeros(4000, 2, 2, dtype=torch.long)}, [4000])
    out = SemanticMaskTransform(1, 0.6, 2, generator=5)(td)
    assert abs(out["masked_latent"].mean().item() - 1.0) < 0.05


def test_other_entries_expanded_not_copied():
    td = seq_td()
    out = SemanticMaskTransform(8, 0.5, 4)(td)
    assert out.batch_size == (3, 4)
    assert out["action"].shape == (3, 4, 3)
    assert out["action"].data_ptr() == td["action"].data_ptr()
    assert out["action"].stride(1) == 0
    assert torch.equal(out["latent"][:, 2], td["latent"])


def test_reproducible_with_generator_and_seed():
    td = seq_td()
    a = SemanticMaskTransform(8, 0.5, 4, generator=7)(td)["masked_latent"]
    b = SemanticMaskTransform(8, 0.5, 4, generator=torch.Generator().manual_seed(7))(td)["masked_latent"]
    c = SemanticMaskTransform(8, 0.5, 4, generator=8)(td)["masked_latent"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.manual_seed(9)
    d = SemanticMaskTransform(8, 0.5, 4)(td)["masked_latent"]
    torch.manual_seed(9)
    assert torch.equal(d, SemanticMaskTransform(8, 0.5, 4)(td)["masked_latent"])


def test_masks_inside_replay_buffer_in_eval_mode():
    td = seq_td(b=20)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), batch_size=6)
    rb.extend(td)
    tr = SemanticMaskTransform(8, 0.6, 4, generator=0)
    rb.append_transform(tr)
    assert not tr.training  # TorchRL switches buffer transforms to eval...
    s = rb.sample()
    assert s.batch_size == (6, 4)
    assert s["masked_latent"].shape == (6, 4, 4, 5, 6, 6)
    assert (s["masked_latent"] == 0).float().mean() > 0.2  # ...and masking still happens


def test_missing_batch_size_and_time_dim_options():
    td = seq_td()
    with pytest.raises(ValueError, match="non-batch dims"):
        SemanticMaskTransform(8, 0.5, 2)(TensorDict(td.to_dict(), []))
    with pytest.raises(ValueError, match=r"expected 3"):
        SemanticMaskTransform(8, 0.5, 2, time_dim=False)(td)
    single = TensorDict({"latent": td["latent"][:, 0], "codes": td["codes"][:, 0]}, [3])
    with pytest.raises(ValueError, match=r"expected 4"):
        SemanticMaskTransform(8, 0.5, 2, time_dim=True)(single)
    assert SemanticMaskTransform(8, 0.5, 2, time_dim=False)(single)["masked_latent"].shape == (3, 2, 5, 6, 6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mask_prob=1.0), "mask_prob"),
        (dict(mask_prob=-0.1), "mask_prob"),
        (dict(num_masks=0), "num_masks"),
        (dict(num_codes=0), "num_codes"),
        (dict(reference="last"), "reference"),
        (dict(generator="seed"), "generator"),
    ],
)
def test_bad_construction(kwargs, match):
    args = dict(num_codes=8, mask_prob=0.5, num_masks=2) | kwargs
    with pytest.raises(ValueError, match=match):
        SemanticMaskTransform(**args)


def test_bad_inputs():
    tr = SemanticMaskTransform(8, 0.5, 2)
    td = seq_td()
    bad = td.clone()
    bad["codes"][0, 0, 0, 0] = 8
    with pytest.raises(ValueError, match=r"num_codes=8.*\[0, 8\]"):
        tr(bad)
    bad["codes"][0, 0, 0, 0] = -1
    with pytest.raises(ValueError, match=r"\[-1, "):
        tr(bad)
    bad = TensorDict({"latent": td["latent"], "codes": td["codes"][..., :-1]}, [3])
    with pytest.raises(ValueError, match="does not match"):
        tr(bad)
    bad = TensorDict({"latent": td["latent"], "codes": td["codes"].float()}, [3])
    with pytest.raises(ValueError, match="integer"):
        tr(bad)
    with pytest.raises(KeyError, match="latent"):
        tr(td.exclude("latent"))
    with pytest.raises(KeyError, match="codes"):
        tr(td.exclude("codes"))
    with pytest.raises(RuntimeError, match="not for a TransformedEnv"):
        tr._call(td)


def test_random_dropout_drops_whole_cells_over_channels_and_frames():
    td = seq_td(b=64, t=4, d=5, h=6, w=6)
    out = RandomDropoutTransform(0.6, 4, rescale=False, generator=0)(td)
    assert out.batch_size == (64, 4) and out["masked_latent"].shape == (64, 4, 4, 5, 6, 6)
    r = ratio(out, td)  # [B, M, T, D, h, w]
    assert set(r.unique().tolist()) <= {0.0, 1.0}
    # Within one mask a cell is zeroed in all D channels and all T frames, or in none.
    assert torch.equal(r, r[:, :, :1, :1].expand_as(r))
    cells = r[:, :, 0, 0] == 0  # [B, M, h, w]
    assert (cells[:, 0] != cells[:, 1]).any()  # the masks are drawn independently
    single = TensorDict({"latent": td["latent"][:, 0]}, [64])  # one frame: [D, h, w]
    r1 = RandomDropoutTransform(0.6, 4, generator=0)(single)["masked_latent"] / single["latent"][:, None]
    assert torch.allclose(r1, r1[:, :, :1].expand_as(r1))


def test_random_dropout_drops_cells_at_rate_p_and_rescales_by_semis_rule():
    from semi_torchrl.methods import get_method

    n, p = 2000, 0.6
    td = TensorDict({"latent": torch.ones(n, 4, 3, 4, 4)}, [n])
    for rescale in (False, True):
        out = RandomDropoutTransform(p, 4, rescale=rescale, generator=1)(td)["masked_latent"]
        dropped = out[:, :, 0, 0] == 0  # one value per (sample, mask, cell)
        assert abs(dropped.float().mean().item() - p) < 0.01  # 128k cells
        semi = get_method("semi").make_mask(8, p, 4, rescale=rescale)
        drop = get_method("dropout").make_mask(8, p, 4, rescale=rescale)
        assert drop.rescale is semi.rescale is rescale and drop.keep_value == semi.keep_value
        keep = 1 / (1 - p) if rescale else 1.0
        assert torch.allclose(out[~dropped[:, :, None, None].expand_as(out)], torch.tensor(keep))


def test_random_dropout_is_seeded_and_draws_what_code_semantics_measures():
    td = seq_td(b=8)
    a = RandomDropoutTransform(0.5, 3, generator=7)(td)["masked_latent"]
    assert torch.equal(a, RandomDropoutTransform(0.5, 3, generator=7)(td)["masked_latent"])
    assert not torch.equal(a, RandomDropoutTransform(0.5, 3, generator=8)(td)["masked_latent"])
    # One mask over single frames: the draw is torch.rand(n, h * w) < p, as removal_dropout's.
    frames = TensorDict({"latent": torch.ones(50, 2, 4, 4)}, [50])
    got = RandomDropoutTransform(0.6, 1, generator=3)(frames)["masked_latent"][:, 0, 0] == 0
    ref = torch.rand(50, 16, generator=torch.Generator().manual_seed(3)) < 0.6
    assert torch.equal(got.view(50, 16), ref)
    with pytest.raises(ValueError, match="drop_prob must be in"):
        RandomDropoutTransform(1.0, 2)
    with pytest.raises(ValueError, match="has 2 non-batch dims; expected 3"):
        RandomDropoutTransform(0.5, 2)(TensorDict({"latent": torch.ones(4, 6, 6)}, [4]))


# ----------------------------------------------------------------------------- VQEncode
@pytest.fixture()
def vqvae() -> VQVAE:
    torch.manual_seed(0)
    return VQVAE(hidden_channels=8, num_res_blocks=1).eval()


def pixels(*shape):
    return torch.randint(0, 256, (*shape, 3, 16, 16), dtype=torch.uint8)


def test_vqencode_frozen_with_time_dim(vqvae):
    td = TensorDict({"pixels": pixels(2, 4)}, [2])
    out = VQEncode(vqvae)(td)
    assert out["latent"].shape == (2, 4, 16, 4, 4) and out["codes"].shape == (2, 4, 4, 4)
    assert not out["latent"].requires_grad
    torch.testing.assert_close(out["latent"], vqvae.encode(td["pixels"]).detach())
    assert torch.equal(out["codes"], vqvae.codes(td["pixels"]))


def test_vqencode_finetune_keeps_frozen_codes(vqvae):
    tr = VQEncode(vqvae, finetune=True)
    td = TensorDict({"pixels": pixels(3)}, [3])
    codes_before = tr(td.clone())["codes"]
    with torch.no_grad():
        for p in vqvae.encoder.parameters():
            p.add_(torch.randn_like(p))  # stands in for fine-tuning steps
    out = tr(td.clone())
    assert out["latent"].requires_grad
    out["latent"].sum().backward()
    assert all(p.grad is not None for p in tr.trainable_parameters())
    assert torch.equal(out["codes"], codes_before)
    assert not torch.equal(out["codes"], vqvae.codes(td["pixels"]))
    assert len(list(VQEncode(vqvae).trainable_parameters())) == 0


def test_vqencode_in_replay_buffer_then_mask(vqvae):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    rb.extend(TensorDict({"pixels": pixels(10), "action": torch.rand(10, 3)}, [10]))
    rb.append_transform(VQEncode(vqvae))
    rb.append_transform(SemanticMaskTransform(vqvae.cfg.num_codes, 0.5, 2, generator=0))
    s = rb.sample()
    assert s.batch_size == (4, 2)
    assert s["masked_latent"].shape == (4, 2, 16, 4, 4) and s["codes"].dtype == torch.long


class _PixelEnv(EnvBase):
    """Tiny env emitting random BEV-shaped pixels, to exercise the spec plumbing."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (3, 16, 16), dtype=torch.uint8), speed=Unbounded((1,))
        )
        self.action_spec = Bounded(-1.0, 1.0, (3,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, td):
        return self.observation_spec.rand().update(self.full_done_spec.zero())

    def _step(self, td):
        out = self.observation_spec.rand().update(self.full_done_spec.zero())
        return out.set("reward", torch.zeros(1))

    def _set_seed(self, seed):
        return seed


def test_vqencode_in_transformed_env(vqvae):
    env = TransformedEnv(_PixelEnv(), VQEncode(vqvae))
    spec = env.observation_spec
    assert spec["latent"].shape == (16, 4, 4) and spec["codes"].shape == (4, 4)
    check_env_specs(env)
    roll = env.rollout(3)
    assert roll["latent"].shape == (3, 16, 4, 4) and roll["next", "codes"].shape == (3, 4, 4)


# ------------------------------------------------------- masks refuse to sit in an env
MASKS = [
    pytest.param(lambda: SemanticMaskTransform(128, 0.5, 2), id="semantic"),
    pytest.param(lambda: RandomDropoutTransform(0.5, 2), id="dropout"),
]
ENV_MSG = r"cannot be used in an env .*training-only augmentation for replay-buffer samples"


@pytest.mark.parametrize("make_mask", MASKS)
def test_masks_refuse_env_at_once(vqvae, make_mask):
    """Attaching is refused right away with our message, not TorchRL's 'unaccounted for'."""
    name = type(make_mask()).__name__
    with pytest.raises(RuntimeError, match=f"^{name} {ENV_MSG}") as err:
        TransformedEnv(_PixelEnv(), Compose(VQEncode(vqvae), make_mask()))
    assert "rb.append_transform" in str(err.value) and "unaccounted" not in str(err.value)
    with pytest.raises(RuntimeError, match=ENV_MSG):
        TransformedEnv(_PixelEnv(), make_mask())
    compose = Compose(VQEncode(vqvae))
    env = TransformedEnv(_PixelEnv(), compose)
    with pytest.raises(RuntimeError, match=ENV_MSG):
        compose.append(make_mask())  # a Compose already inside an env
    with pytest.raises(RuntimeError, match=ENV_MSG):
        env.insert_transform(0, make_mask())


@pytest.mark.parametrize("make_mask", MASKS)
def test_masks_refuse_env_on_reset_and_step(vqvae, make_mask):
    """Even if the append error is swallowed, reset and step keep refusing with our message."""
    env = TransformedEnv(_PixelEnv(), VQEncode(vqvae))
    with pytest.raises(RuntimeError, match=ENV_MSG):
        env.append_transform(make_mask())
    with pytest.raises(RuntimeError, match=ENV_MSG):
        env.reset()
    with pytest.raises(RuntimeError, match=ENV_MSG):
        env.step(TensorDict({"action": torch.zeros(3)}))
    with pytest.raises(RuntimeError, match=ENV_MSG):
        env.rollout(2)
    # The env hooks themselves, independent of how the transform got there.
    mask, td = make_mask(), seq_td()
    with pytest.raises(RuntimeError, match=ENV_MSG):
        mask._reset(td.empty(), td)
    with pytest.raises(RuntimeError, match=ENV_MSG):
        mask._step(td, td)
    with pytest.raises(RuntimeError, match=ENV_MSG):
        mask.transform_observation_spec(Composite())
    # ... while replay buffers (a Compose not attached to an env) stay allowed.
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4), transform=Compose(make_mask()))
    rb.extend(seq_td(b=4))
    assert rb.sample(2).batch_size == (2, 2)
