"""VQ-VAE (Eq. 1): loss terms, gradient paths, codebook statistics and input validation."""

import pytest
import torch

from semi_torchrl.modules.vqvae import VQVAE, VectorQuantizer, VQVAEConfig


def small_model(**kw) -> VQVAE:
    """Plain Eq. 1 (gradient-trained codebook) unless a test asks for EMA."""
    torch.manual_seed(0)
    return VQVAE(**{"hidden_channels": 8, "num_res_blocks": 1, "ema": False, **kw})


def pixels(*shape: int) -> torch.Tensor:
    return torch.randint(0, 256, (*shape, 3, 16, 16), dtype=torch.uint8)


def test_shapes_with_leading_time_dim():
    m = small_model()
    x = pixels(2, 3)
    z = m.encode(x)
    assert z.shape == (2, 3, 16, 4, 4)
    z_q, codes, _ = m.quantize(z)
    assert z_q.shape == z.shape and codes.shape == (2, 3, 4, 4) and codes.dtype == torch.long
    assert m.decode(z_q).shape == (2, 3, 3, 16, 16)
    assert m.latent_shape((16, 16)) == (16, 4, 4)
    assert torch.equal(m.codes(x), codes)
    assert m.encode(x[0, 0]).shape == (16, 4, 4)  # unbatched single frame (env use)
    assert torch.allclose(m.decode_codes(codes), m.decode(z_q), atol=1e-6)


def test_uint8_and_float_pixels_agree():
    m = small_model()
    x = pixels(2)
    assert torch.allclose(m.encode(x), m.encode(x.float() / 255), atol=1e-6)


def test_codes_are_nearest_codebook_entries():
    m = small_model()
    z = m.encode(pixels(4))
    _, codes, _ = m.quantize(z)
    flat = z.movedim(1, -1).reshape(-1, 16)
    brute = torch.cdist(flat, m.quantizer.codebook).argmin(1)
    assert torch.equal(codes.flatten(), brute)


def test_nearest_in_place_equals_the_recorded_expression_bit_for_bit():
    # The quantizer computes the distances in place; every run committed before used this expression,
    # so the distances (not only their argmin) must be the same floats.
    torch.manual_seed(0)
    q = VectorQuantizer(256, 16)
    with torch.no_grad():
        q.codebook.copy_(torch.randn(256, 16))
    flat = torch.randn(4096, 16) * 3
    cb = q.codebook.detach()
    ref = flat.pow(2).sum(1, keepdim=True) - 2.0 * flat @ cb.t() + cb.pow(2).sum(1)[None]
    assert torch.equal(q.nearest(flat), ref.argmin(1))
    dist = flat @ cb.t()
    dist.mul_(-2.0).add_(flat.pow(2).sum(1, keepdim=True)).add_(cb.pow(2).sum(1)[None])
    assert torch.equal(dist, ref)


def test_loss_is_sum_of_eq1_terms():
    m = small_model()
    out = m(pixels(4))
    z_e = out["z_e"]
    e = m.quantizer.codebook[out["codes"]].movedim(-1, 1)
    manual = ((z_e - e) ** 2).mean()
    assert torch.allclose(out["codebook_loss"], manual)
    assert torch.allclose(out["commitment_loss"], manual)
    expected = out["recon_loss"] + out["codebook_loss"] + 0.25 * out["commitment_loss"]
    assert torch.allclose(out["loss"], expected)


def test_straight_through_reconstruction_gradient_reaches_encoder():
    m = small_model()
    out = m(pixels(4))
    out["recon_loss"].backward()
    enc_grad = sum(p.grad.abs().sum() for p in m.encoder.parameters() if p.grad is not None)
    assert enc_grad > 0
    # The reconstruction term does not train the codebook (only Eq. 1's 2nd term does).
    assert m.quantizer.codebook.grad is None or m.quantizer.codebook.grad.abs().sum() == 0


def test_codebook_and_commitment_gradients():
    m = small_model()
    out = m(pixels(4))
    out["codebook_loss"].backward(retain_graph=True)
    g = m.quantizer.codebook.grad
    used = torch.zeros(m.cfg.num_codes, dtype=torch.bool)
    used[out["codes"].flatten()] = True
    assert g[used].abs().sum() > 0 and g[~used].abs().sum() == 0
    assert all(p.grad is None for p in m.encoder.parameters())  # sg[z_e]
    m.zero_grad()
    out["commitment_loss"].backward()
    assert sum(p.grad.abs().sum() for p in m.encoder.parameters()) > 0
    assert m.quantizer.codebook.grad is None or m.quantizer.codebook.grad.abs().sum() == 0


def test_perplexity_and_usage():
    q = VectorQuantizer(num_codes=8, dim=2)
    with torch.no_grad():
        q.codebook.copy_(torch.arange(16.0).view(8, 2))
    # 4 codes used uniformly (each twice) -> perplexity 4, usage 4/8.
    codes = torch.tensor([0, 1, 2, 3, 0, 1, 2, 3])
    z = q.codebook[codes].t().reshape(1, 2, 2, 4).detach()
    _, got, stats = q(z)
    assert torch.equal(got.flatten(), codes)
    assert stats["perplexity"].item() == pytest.approx(4.0, rel=1e-4)
    assert stats["code_usage"].item() == pytest.approx(0.5)
    assert stats["codebook_loss"].item() == pytest.approx(0.0, abs=1e-10)


def test_ema_updates_move_codebook_without_gradient():
    torch.manual_seed(0)
    q = VectorQuantizer(num_codes=4, dim=2, ema=True, ema_decay=0.5)
    assert not q.codebook.requires_grad
    target = torch.tensor([3.0, -2.0])
    z = target.view(1, 2, 1, 1).expand(1, 2, 4, 4).contiguous()
    before = (q.codebook - target).norm(dim=1).min()
    for _ in range(10):
        q(z)
    assert (q.codebook - target).norm(dim=1).min() < 0.05 * before
    q.eval()
    cb = q.codebook.clone()
    q(z)
    assert torch.equal(cb, q.codebook)  # no updates in eval mode


def test_dead_codes_are_reseeded_with_encoder_outputs():
    torch.manual_seed(0)
    q = VectorQuantizer(num_codes=16, dim=2, reseed_dead_codes=True, dead_code_steps=2,
                        ema_decay=0.5)
    z = torch.randn(2, 2, 4, 4) + 10.0  # far from the tiny init, so one code wins all
    for _ in range(20):
        _, _, stats = q(z)
    flat = z.movedim(1, -1).reshape(-1, 2)
    # Every codebook row is now (a copy of) an encoder output.
    dist = torch.cdist(q.codebook.detach(), flat).min(1).values
    assert (dist < 1e-5).sum() >= 8
    assert stats["code_usage"] > 1 / 16


@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.zeros(2, 1, 16, 16, dtype=torch.uint8), "shape"),
        (torch.zeros(16, 16, dtype=torch.uint8), "shape"),
        (torch.zeros(2, 3, 15, 16, dtype=torch.uint8), "multiples of 4"),
        (torch.zeros(2, 3, 16, 16, dtype=torch.int32), "uint8 or floating"),
    ],
)
def test_bad_pixels(bad, match):
    with pytest.raises(ValueError, match=match):
        small_model().encode(bad)


def test_bad_codes_and_latents_and_config():
    m = small_model()
    k = m.cfg.num_codes
    with pytest.raises(ValueError, match=rf"\[0, {k}\)"):
        m.decode_codes(torch.full((1, 4, 4), k))
    with pytest.raises(ValueError, match="integer"):
        m.decode_codes(torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="latent must have shape"):
        m.decode(torch.zeros(1, 8, 4, 4))
    with pytest.raises(ValueError, match="num_codes"):
        VQVAEConfig(num_codes=0)
    with pytest.raises(ValueError, match="beta"):
        VQVAEConfig(beta=-1.0)


def test_a_rarely_used_code_is_not_recycled_and_new_codes_go_to_heavy_cells():
    """A code used in one batch out of 50 (a vehicle's) survives re-seeding, and a
    dead code is re-seeded from the cells the class weights favour."""
    torch.manual_seed(0)
    q = VectorQuantizer(num_codes=4, dim=2, reseed_dead_codes=True, dead_code_steps=60)
    q.codebook.data = torch.tensor([[0.0, 0.0], [5.0, 5.0], [-9.0, 9.0], [9.0, -9.0]])
    common = torch.zeros(1, 2, 4, 4)
    rare = common.clone()
    rare[0, :, 0, 0] = 5.0  # one cell near code 1
    for i in range(200):
        q(rare if i % 50 == 0 else common)
    assert torch.equal(q.codebook.data[1], torch.tensor([5.0, 5.0]))  # kept
    # Codes 2 and 3 were never used: re-seeded, from the weighted cell only.
    weights = torch.zeros(1, 4, 4)
    weights[0, 3, 3] = 1.0
    z = torch.randn(1, 2, 4, 4)
    q.last_used[2:] = q.batches - 100
    q(z, weights)
    assert torch.allclose(q.codebook.data[2], z[0, :, 3, 3]) and torch.allclose(q.codebook.data[3], z[0, :, 3, 3])


def test_palette_ce_weights_decodes_palette_colours_and_scores_cross_entropy():
    from semi_torchrl.envs.bev import CLASS_NAMES, PALETTE
    from semi_torchrl.modules.semantics import palette_classes

    m = small_model()
    assert m.cfg.recon_loss == "palette_ce"
    freq = torch.tensor([0.8, 0.1, 0.05, 0.04, 0.007, 0.003, 0.0])
    w = m.set_class_weights(freq)
    assert torch.isclose((w * freq / freq.sum()).sum(), torch.tensor(1.0), atol=0.05)  # mean 1
    assert w[4] > 5 * w[0] and w[6] == m.cfg.max_class_weight  # rare up, absent capped
    x = pixels(2)
    img = m.decode(m.quantize(m.encode(x))[0])
    palette = torch.as_tensor(PALETTE, dtype=torch.float32) / 255
    assert ((img.movedim(1, -1)[..., None, :] - palette).abs().sum(-1).min(-1).values < 1e-6).all()
    out = m(x)
    logits = m.decoder(out["z_e"] + (m.quantizer.lookup(out["codes"]) - out["z_e"]))
    ce = torch.nn.functional.cross_entropy(logits, palette_classes(x), weight=w)
    assert torch.allclose(out["recon_loss"], ce, atol=1e-5)
    assert len(CLASS_NAMES) == m.decode_logits(out["z_e"]).shape[1]
    with pytest.raises(ValueError, match="frequency must be 7"):
        m.set_class_weights(torch.ones(3))
    with pytest.raises(ValueError, match="recon_loss must be one of"):
        VQVAEConfig(recon_loss="l1")
    assert small_model(recon_loss="mse").decode_logits(out["z_e"]).shape[1] == 3


def test_class_weight_scale_multiplies_one_class_and_keeps_the_mean_at_one():
    """A factor on one class raises its weight against every other class (what decides a mixed
    cell's ambiguous code), and the pixel-weighted mean stays 1; bad names are refused."""
    freq = torch.tensor([0.8, 0.1, 0.05, 0.04, 0.007, 0.003, 0.0])
    plain = small_model().set_class_weights(freq)
    scaled = small_model(class_weight_scale={"route": 2.0}).set_class_weights(freq)
    ratio = (scaled / plain)[:6]
    assert torch.isclose(ratio[2] / ratio[0], torch.tensor(2.0)) and torch.allclose(ratio[[0, 1, 3, 4, 5]], ratio[0])
    assert torch.isclose((scaled * freq).sum(), torch.tensor(1.0), atol=0.05)
    for bad in ({"rout": 2.0}, {"route": 0.0}, {"route": "high"}):
        with pytest.raises(ValueError, match="class_weight_scale maps class names"):
            VQVAEConfig(class_weight_scale=bad)


def test_a_checkpoint_from_before_issue_10_loads_as_it_was(tmp_path):
    """Old vqvae.pt files (MSE objective, conv decoder, no dead-code buffers) still load."""
    from dataclasses import asdict

    from semi_torchrl.trainers import load_vqvae

    old = small_model(recon_loss="mse", decoder="conv")
    cfg = {k: v for k, v in asdict(old.cfg).items() if k not in ("recon_loss", "decoder", "dead_code_steps",
                                                                   "class_weight_power", "max_class_weight")}
    cfg["dead_code_threshold"] = 1e-3
    state = {k: v for k, v in old.state_dict().items()
             if k not in ("class_weights", "quantizer.batches", "quantizer.last_used")}
    torch.save({"kind": "vqvae", "model_cfg": cfg, "model": state, "config": {}, "step": 1}, tmp_path / "v.pt")
    got = load_vqvae(tmp_path / "v.pt")
    assert got.cfg.recon_loss == "mse" and got.cfg.decoder == "conv"
    x = pixels(2)
    torch.testing.assert_close(got.decode(got.quantize(got.encode(x))[0]), old.eval().decode(old.quantize(old.encode(x))[0]))
