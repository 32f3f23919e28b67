"""Policy shapes, bounds and gradients; Eq. 2 loss incl. the trailing num_masks dim."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from semi_torchrl.methods import METHODS, make_policy
from semi_torchrl.modules.policy import ActionHeads, CNNPolicy, SEMIPolicy, straight_through_clamp
from semi_torchrl.modules.transforms import SemanticMaskTransform
from semi_torchrl.objectives.bc import SEMIBCLoss

LAT = (4, 4, 4)  # small (D, h, w) keeps the tests fast
SMALL = dict(latent_shape=LAT, compressor=(32,), head_hidden=(8,))


def batch(b=5, m=3, n_s=4, scale=1.0, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    target = torch.cat([torch.rand(b, 2, generator=g), torch.rand(b, 1, generator=g) * 2 - 1], -1)
    td = TensorDict(
        {
            "latent": torch.randn(b, n_s, *LAT, generator=g) * scale,
            "codes": torch.randint(0, 8, (b, n_s, *LAT[1:]), generator=g),
            "speed": torch.rand(b, 1, generator=g) * 20,
            "action": target,
        },
        [b],
    )
    return SemanticMaskTransform(8, 0.5, m, generator=seed)(td) if m else td


def test_semi_policy_shapes_and_bounds_with_trailing_mask_dim():
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    assert pol.in_keys == ["masked_latent", "speed"] and pol.out_keys == ["action"]
    for scale in (1.0, 1e4):  # huge inputs saturate, never exceed the ranges
        out = pol(batch(scale=scale).exclude("action"))
        a = out["action"]
        assert a.shape == (5, 3, 3)
        assert ((a[..., :2] >= 0) & (a[..., :2] <= 1)).all()
        assert ((a[..., 2] >= -1) & (a[..., 2] <= 1)).all()


def test_eval_key_shares_weights():
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    ev = pol.with_latent_key("latent")
    assert ev.in_keys == ["latent", "speed"] and ev.module is pol.module
    td = batch(m=0)
    td_masked = SemanticMaskTransform(8, 0.0, 1)(td)  # p=0: masked_latent == latent
    torch.testing.assert_close(ev(td.clone())["action"], pol(td_masked)["action"][:, 0])


def test_speed_option():
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    td = batch(m=0).rename_key_("latent", "masked_latent")
    a = pol(td.clone())["action"]
    td2 = td.clone()
    td2["speed"] = td2["speed"] + 10
    assert not torch.allclose(a, pol(td2)["action"])
    nospeed = SEMIPolicy(use_speed=False, **SMALL)
    assert nospeed.in_keys == ["masked_latent"]
    assert nospeed(td.exclude("speed"))["action"].shape == (5, 3)


def test_clamped_heads_are_bounded_and_keep_a_gradient_where_a_sigmoid_saturates():
    """head_output="clamp": valid commands, and a frame that needs a hard brake moves a brake
    head that sits far below zero (a saturated sigmoid would not)."""
    x = torch.tensor([-4.0, 0.5, 3.0], requires_grad=True)
    y = straight_through_clamp(x, 0.0, 1.0)
    assert y.tolist() == [0.0, 0.5, 1.0]
    ((y - 1.0) ** 2).sum().backward()
    assert x.grad.tolist() == pytest.approx([-2.0, -1.0, 0.0])
    grads = {}
    for output in ("clamp", "sigmoid"):
        torch.manual_seed(0)
        heads = ActionHeads(4, (8,), output=output)
        last = heads.heads["brake"][-1]
        with torch.no_grad():
            last.bias.fill_(-6.0)  # the brake head "off", as after many frames without braking
        out = heads(torch.randn(16, 4) * 10)
        assert (out[:, :2] >= 0).all() and (out[:, :2] <= 1).all() and (out[:, 2].abs() <= 1).all()
        ((out[:, 1] - 1.0) ** 2).mean().backward()  # every frame wants a full brake
        grads[output] = last.bias.grad.abs().item()
    assert grads["clamp"] > 100 * grads["sigmoid"]
    with pytest.raises(ValueError, match="head_output must be one of"):
        SEMIPolicy(head_output="relu", **SMALL)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    loss = SEMIBCLoss(pol)
    loss(batch())["loss"].backward()
    for name, p in pol.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_shape_errors():
    pol = SEMIPolicy(**SMALL)
    td = batch()
    with pytest.raises(ValueError, match=r"end with shape \(4, 4, 4, 4\)"):
        pol.module(td["masked_latent"][..., :2], td["speed"])
    with pytest.raises(ValueError, match="speed must have shape"):
        pol.module(td["masked_latent"], td["speed"][:, :1])
    with pytest.raises(ValueError, match="n_s"):
        SEMIPolicy(n_s=0, **SMALL)


def test_oreo_single_frame_and_cnn():
    torch.manual_seed(0)
    oreo = make_policy("oreo", **SMALL)
    single = TensorDict({"masked_latent": torch.randn(6, 2, *LAT), "speed": torch.ones(6, 2, 1)}, [6, 2])
    assert oreo(single)["action"].shape == (6, 2, 3)
    cnn = CNNPolicy(image_size=(32, 32), channels=(8, 8), compressor=(16,), head_hidden=(8,))
    px = TensorDict({"pixels": torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8),
                     "speed": torch.ones(4, 1), "action": torch.rand(4, 3)}, [4])
    a = cnn(px.clone())["action"]
    assert a.shape == (4, 3) and ((a[:, :2] >= 0) & (a[:, :2] <= 1)).all()
    SEMIBCLoss(cnn)(px)["loss"].backward()
    assert all(p.grad is not None for p in cnn.parameters())
    with pytest.raises(ValueError, match=r"end with shape \(3, 32, 32\)"):
        cnn.module(torch.zeros(4, 3, 64, 64, dtype=torch.uint8), torch.ones(4, 1))



def test_nets_are_torchrl_blocks_in_the_original_layer_order():
    """TorchRL MLP/ConvNet with the layer order (and so the seeded init) of the old hand-built nets."""
    from torch import nn
    from torchrl.modules import MLP, ConvNet

    net = CNNPolicy(image_size=(16, 16), channels=(4, 6), compressor=(8,), head_hidden=(5,)).module
    assert isinstance(net.conv, ConvNet) and isinstance(net.compressor, MLP)
    convs = [m for m in net.conv if isinstance(m, nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride, c.padding) for c in convs] == [
        (4, (4, 4), (2, 2), (1, 1)), (6, (4, 4), (2, 2), (1, 1))]
    assert net.conv(torch.zeros(2, 3, 16, 16)).shape == (2, 6 * 4 * 4)  # flattened [C, h, w]
    assert [type(m) for m in net.compressor] == [nn.Linear, nn.ReLU]  # last layer activated too
    head = net.tail.heads.heads["steer"]
    assert [type(m) for m in head] == [nn.Linear, nn.ReLU, nn.Linear] and head[-1].out_features == 1
    with pytest.raises(ValueError, match="at least one conv layer"):
        CNNPolicy(channels=())

def test_make_policy_methods():
    keys = {m: make_policy(m, **({} if m == "cnn" else SMALL)).in_keys[0] for m in METHODS}
    assert keys == {"cnn": "pixels", "oreo": "masked_latent", "sw": "latent",
                    "semi": "masked_latent", "dropout": "masked_latent"}
    assert make_policy("semi", **SMALL).module.in_shape == (4, *LAT)
    assert make_policy("sw", n_s=2, **SMALL).module.in_shape == (2, *LAT)
    assert make_policy("oreo", **SMALL).module.in_shape == LAT
    with pytest.raises(ValueError, match="valid methods: cnn, oreo, sw, semi, dropout"):
        make_policy("bc")
    with pytest.raises(ValueError, match="single-frame"):
        make_policy("oreo", n_s=4, **SMALL)


@pytest.mark.filterwarnings("ignore:The name target_actor_network_params")  # BCLoss quirk
def test_loss_is_sum_of_per_head_mse_over_all_masked_samples():
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    td = batch(b=4, m=3)
    assert td["action"].shape == (4, 3, 3) and td["action"].stride(1) == 0  # expanded target
    out = SEMIBCLoss(pol)(td)
    pred = pol(td.clone())["action"]
    se = (pred - td["action"]) ** 2  # [4, 3, 3]
    for i, h in enumerate(("throttle", "brake", "steer")):
        torch.testing.assert_close(out[f"loss_{h}"], se[..., i].mean())
    torch.testing.assert_close(out["loss"], se.mean((0, 1)).sum())
    # Relation to TorchRL's BCLoss (mean over all elements, i.e. Eq. 2 / 3).
    bc = BCLoss(pol, loss_function="mse")(td)["loss_bc"]
    torch.testing.assert_close(out["loss"], 3 * bc)
    assert set(out.keys()) == {"loss", "loss_throttle", "loss_brake", "loss_steer"}


@pytest.mark.filterwarnings("ignore:The name target_actor_network_params")
def test_l1_and_huber_losses_are_per_head_means_of_their_errors():
    """``loss_function`` swaps the per-element error (l1: |e|; smooth_l1: Huber, beta 1), same reduction."""
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    td = batch(b=4, m=3)
    e = pol(td.clone())["action"] - td["action"]
    for name, err in (("l1", e.abs()), ("smooth_l1", torch.where(e.abs() < 1, 0.5 * e**2, e.abs() - 0.5))):
        out = SEMIBCLoss(pol, loss_function=name)(td)
        for i, h in enumerate(("throttle", "brake", "steer")):
            torch.testing.assert_close(out[f"loss_{h}"], err[..., i].mean())
        torch.testing.assert_close(out["loss"], err.mean((0, 1)).sum())
    with pytest.raises(ValueError, match="loss_function must be one of mse, l1, smooth_l1, got 'l3'"):
        SEMIBCLoss(pol, loss_function="l3")
    from semi_torchrl.trainers import PolicyTrainConfig
    with pytest.raises(ValueError, match="loss_function must be one of mse, l1, smooth_l1, got 'huber'"):
        PolicyTrainConfig(loss_function="huber")


@pytest.fixture()
def one_thread():
    """Tiny nets: intra-op threads only add sync overhead (large when cores are shared)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_loss_errors_and_training_reduces_it(one_thread):
    torch.manual_seed(0)
    pol = SEMIPolicy(**SMALL)
    loss = SEMIBCLoss(pol)
    with pytest.raises(KeyError, match="action"):
        loss(batch().exclude("action"))
    td = batch(b=16, m=2)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    first = loss(td)["loss"].item()
    for _ in range(30):
        opt.zero_grad()
        loss(td)["loss"].backward()
        opt.step()
    assert loss(td)["loss"].item() < 0.5 * first
