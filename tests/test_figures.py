"""Figures: masked reconstructions decode the right latents; saliency follows |W|."""

import pytest
import torch

from semi_torchrl.evaluation.figures import (
    first_layer_saliency,
    masked_reconstructions,
    save_masked_reconstructions,
    save_saliency_overlay,
)
from semi_torchrl.modules.policy import CNNPolicy, SEMIPolicy
from semi_torchrl.modules.vqvae import VQVAE

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture()
def vq():
    torch.manual_seed(0)
    return VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()


def test_masked_reconstructions(vq, tmp_path):
    px = torch.randint(0, 256, (3, 3, 16, 16), dtype=torch.uint8)
    r = masked_reconstructions(vq, px, num_masks=2, mask_prob=0.5, generator=0)
    assert r["masked"].shape == (2, 3, 3, 16, 16) and r["keep"].shape == (2, 4, 4)
    codes = vq.codes(px)
    # keep is a function of frame 0's codes: cells sharing a code share the decision.
    for j in range(2):
        for k in codes[0].unique():
            assert r["keep"][j][codes[0] == k].unique().numel() == 1
    # Decoding: the masked copy is the decoder applied to z_q * keep (same for all frames),
    # with the dropped cells drawn black.
    keep = r["keep"][0].float()
    z = vq.quantizer.lookup(codes) * keep[None, None]
    black = keep.repeat_interleave(4, 0).repeat_interleave(4, 1)
    torch.testing.assert_close(r["masked"][0], vq.decode(z).detach() * black)
    path = save_masked_reconstructions(vq, px, tmp_path / "fig" / "masked.png", num_masks=2)
    assert path.read_bytes()[:8] == PNG


def test_saliency_follows_first_layer_weights(tmp_path):
    torch.manual_seed(0)
    pol = SEMIPolicy(latent_shape=(2, 4, 4), n_s=2, compressor=(8,), head_hidden=(4,))
    w = pol.module.compressor[0].weight
    with torch.no_grad():
        w.view(8, 2, 2, 4, 4)[:, 1, :, 2, 3] = 0.0  # frame 1, cell (2, 3) feeds nothing
        w.view(8, 2, 2, 4, 4)[:, 0, :, 0, 0] = 10.0  # frame 0, cell (0, 0) dominates
    sal = first_layer_saliency(pol)
    assert sal.shape == (2, 4, 4)
    assert sal[1, 2, 3] == 0 and sal[0, 0, 0] == 1.0 and (sal >= 0).all()
    bev = torch.randint(0, 256, (3, 16, 16), dtype=torch.uint8)
    assert save_saliency_overlay(pol, bev, tmp_path / "sal.png").read_bytes()[:8] == PNG
    with pytest.raises(ValueError, match="cnn baseline"):
        first_layer_saliency(CNNPolicy(image_size=(16, 16), channels=(4,), compressor=(4,)))


def test_gradient_saliency_works_with_a_conv_stem_and_sees_only_cells_that_matter(tmp_path):
    from semi_torchrl.evaluation.figures import gradient_saliency

    torch.manual_seed(0)
    pol = SEMIPolicy(latent_shape=(2, 8, 8), n_s=2, conv=(4,), compressor=(8,), head_hidden=(4,))
    x = torch.randn(2, 2, 8, 8)
    sal = gradient_saliency(pol, x, torch.tensor([3.0]))
    assert sal.shape == (2, 8, 8) and float(sal.max()) == 1.0 and (sal >= 0).all()
    # MLP case: a cell with zero first-layer weight gets no gradient either.
    mlp = SEMIPolicy(latent_shape=(2, 4, 4), n_s=2, compressor=(8,), head_hidden=(4,))
    with torch.no_grad():
        mlp.module.compressor[0].weight.view(8, 2, 2, 4, 4)[:, 1, :, 2, 3] = 0.0
    assert gradient_saliency(mlp, torch.randn(2, 2, 4, 4), torch.tensor([1.0]))[1, 2, 3] == 0
    bev = torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8)
    out = save_saliency_overlay(pol, bev, tmp_path / "g.png", latent=x, speed=torch.tensor([1.0]))
    assert out.read_bytes()[:8] == PNG
    with pytest.raises(ValueError, match="conv stem"):
        first_layer_saliency(pol)
