"""benchmarks/bench_train.py masks the codes of the VQ-VAE it builds."""

import sys
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_train  # noqa: E402

from semi_torchrl.modules.transforms import SemanticMaskTransform  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402


def test_mask_size_follows_the_default_vqvae_so_its_highest_code_is_accepted():
    """Why: with K fixed at Table 1's 128, the 256-code default VQ-VAE emitted
    codes the benchmark's masks refuse, so every measurement on encoded frames raised."""
    vq = VQVAE()
    assert bench_train.K == vq.cfg.num_codes
    mask = SemanticMaskTransform(bench_train.K, bench_train.P, bench_train.M, generator=0)
    codes = torch.full((2, bench_train.NS, 16, 16), vq.cfg.num_codes - 1)
    td = TensorDict({"latent": torch.ones(2, bench_train.NS, 16, 16, 16), "codes": codes}, [2])
    out = mask(td)
    assert out["masked_latent"].shape == (2, bench_train.M, bench_train.NS, 16, 16, 16)
