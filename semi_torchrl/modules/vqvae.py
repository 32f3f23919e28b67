"""VQ-VAE semantic encoder (paper §3.1, Eq. 1).

The encoder maps a BEV image to a grid of latent vectors z_e (default 16 channels on a
16×16 grid for 64×64 inputs); the quantiser snaps each cell to its nearest codebook entry
(K=256 by default; Table 1's 128 in the `paper` presets), which gives the per-cell *codes*
that SEMI's masks are built from (§3.2). Masking needs z_e *and* the codes, so both are
exposed separately (`encode`, `quantize`), and `decode` accepts any latent (e.g. a masked
z_e) so figures like Fig. 3 can be drawn.

Loss (Eq. 1): reconstruction term + codebook ‖sg[z_e] − e‖² + β·commitment ‖z_e − sg[e]‖²,
β = 0.25. Gradients reach the encoder through the reconstruction term via the
straight-through estimator.

Reconstruction term (`recon_loss`): the paper's Gaussian likelihood is an MSE, and with it
the codebook *erased other vehicles* (vehicle pixel recall 0.01; vehicles are
0.2–0.7 % of the pixels and cost the MSE ~0.001). The BEV is a palette image, so the default
`"palette_ce"` decodes per-pixel logits over the palette classes and scores them with a
class-weighted cross-entropy (weights ∝ class frequency^-`class_weight_power`, set from the
training frames by the trainer, `set_class_weights`); `decode` then returns each pixel's most
likely class colour. `"mse"` keeps the plain Gaussian term for arbitrary RGB inputs.

Codebook upkeep: EMA updates (on by default; the codebook then gets no gradient and the
codebook term is only logged; `ema=False` is the paper's plain Eq. 1), and re-seeding of
dead codes (on by default). A code is dead only when no cell of the last `dead_code_steps`
training batches used it, so a code that stands for a rare class (a vehicle: ~1 % of the cells, absent from some batches) is never recycled; new
codes are drawn from cells sampled by their class weight, so they go to rare content first
(an unweighted draw picks background 75–80 % of the time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from semi_torchrl.envs.bev import CLASS_NAMES
from semi_torchrl.modules.quantizer import VectorQuantizer
from semi_torchrl.modules.semantics import palette_classes, palette_image

__all__ = ["VQVAEConfig", "VectorQuantizer", "VQVAE"]


@dataclass
class VQVAEConfig:
    """Hyper-parameters; `asdict(cfg)` is what checkpoints store (plain types only)."""

    # Table 1's K is 128 (the paper presets and table2 keep it). On our 64×64 BEV all 128 are in
    # use, so a mixed 4×4 cell's code stands for several patterns and the route's thin edges went
    # to markings and vehicles: route recall 0.8996 / 0.8989 on the main job's two seeds. 256
    # gives 0.925 / 0.915 with vehicle and ego >= 0.96 (within 0.004 of 128's) and every class's
    # precision up, without reweighting the classes (benchmarks/results/vqvae_codes.md; driving:
    # benchmarks/results/evidence_codes.md)
    num_codes: int = 256  # K (Table 1: 128)
    embedding_dim: int = 16  # D, Table 1 "Embedding dimension"
    in_channels: int = 3
    hidden_channels: int = 64
    num_downsamples: int = 2  # 64×64 -> 16×16
    num_res_blocks: int = 2
    beta: float = 0.25
    # EMA codebook: with palette_ce + cell decoder, vehicle recall 0.85 -> 0.86 and fewer codes
    # wasted at 1500 steps; with 3000 steps and class_weight_power 0.75 vehicle recall 0.96-0.97
    ema: bool = True
    ema_decay: float = 0.99
    # re-seed unused codes from encoder outputs (perplexity ~5 -> ~80 of 128 in 600 steps)
    reseed_dead_codes: bool = True
    dead_code_steps: int = 200  # a code unused in this many training batches is dead
    recon_loss: str = "palette_ce"  # "palette_ce" (class-weighted CE over BEV classes) | "mse"
    # "cell": each cell decoded alone (codes stay local; num_res_blocks then shapes the encoder
    # only) | "conv": transposed convs with context across cells (vehicle codes not specific)
    decoder: str = "cell"
    # palette_ce: class weight = frequency ** -power (0: plain CE). 1.0 lifts route recall
    # (0.908/0.901 -> 0.915/0.913) and vehicle recall (0.956/0.954 -> 0.978/0.976) on two VQ-VAE
    # seeds, but its main job missed 70 % of the expert in `central` on both draws (68.0, 66.9
    # against 82.1, 74.8 at 0.75; benchmarks/results/evidence_class_weight_power.md,
    # benchmarks/results/vqvae_class_weights.md): not the default
    class_weight_power: float = 0.75
    max_class_weight: float = 50.0  # cap, relative to a pixel-weighted mean weight of 1
    # per-class factors on those weights (class name -> factor, before the mean is set to 1).
    # With 128 codes all are in use, so a mixed 4×4 cell's code is ambiguous and its pixels go to the
    # class with the larger weight: the route's 2–3 px edges went to markings and vehicles.
    # Route ×1.5 lifts route recall 0.900 -> 0.930 and 0.899 -> 0.937 on the main job's two
    # seeds (vehicle and ego stay >= 0.93), but its policies drove `central` at 60.1 and 63.2 %
    # of the expert against 77.6 and 73.9 (benchmarks/results/evidence_route_class_factor.md,
    # benchmarks/results/vqvae_route_scale.md): an option, not the default
    class_weight_scale: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CLASS_NAMES, 1.0))

    def __post_init__(self) -> None:
        for name in ("num_codes", "embedding_dim", "in_channels", "hidden_channels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_downsamples < 1:
            raise ValueError(f"num_downsamples must be >= 1, got {self.num_downsamples}")
        if self.num_res_blocks < 0:
            raise ValueError(f"num_res_blocks must be >= 0, got {self.num_res_blocks}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1), got {self.ema_decay}")
        if self.dead_code_steps < 1:
            raise ValueError(f"dead_code_steps must be >= 1, got {self.dead_code_steps}")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if self.recon_loss not in RECON_LOSSES:
            raise ValueError(f"recon_loss must be one of {RECON_LOSSES}, got {self.recon_loss!r}")
        if self.recon_loss == "palette_ce" and self.in_channels != 3:
            raise ValueError(f"recon_loss='palette_ce' needs RGB palette images (in_channels=3), "
                             f"got in_channels={self.in_channels}")
        if self.class_weight_power < 0 or self.max_class_weight < 1:
            raise ValueError(f"class_weight_power must be >= 0 and max_class_weight >= 1, got "
                             f"{self.class_weight_power} and {self.max_class_weight}")
        for name, factor in dict(self.class_weight_scale).items():
            try:
                ok = name in CLASS_NAMES and float(factor) > 0
            except (TypeError, ValueError):  # a factor that is not a number
                ok = False
            if not ok:
                raise ValueError(f"class_weight_scale maps class names {CLASS_NAMES} to factors > 0, "
                                 f"got {name!r}: {factor!r}")


RECON_LOSSES = ("palette_ce", "mse")
DECODERS = ("cell", "conv")


class _ResBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class VQVAE(nn.Module):
    """Conv encoder + `VectorQuantizer` + transposed-conv decoder.

    All image-facing methods accept any leading batch dims (none, `[B]`, `[B, T]`, ...) and
    pixels either as uint8 in [0, 255] (scaled here) or as floats already in [0, 1].
    """

    def __init__(self, cfg: VQVAEConfig | None = None, **overrides) -> None:
        super().__init__()
        if cfg is None:
            cfg = VQVAEConfig(**overrides)
        elif overrides:
            cfg = VQVAEConfig(**{**asdict(cfg), **overrides})
        self.cfg = cfg
        c, hid, d = cfg.in_channels, cfg.hidden_channels, cfg.embedding_dim
        enc: list[nn.Module] = []
        ch = c
        for i in range(cfg.num_downsamples):
            out = hid if i == cfg.num_downsamples - 1 else max(hid // 2, 1)
            enc += [nn.Conv2d(ch, out, 4, stride=2, padding=1), nn.ReLU()]
            ch = out
        enc += [nn.Conv2d(ch, hid, 3, padding=1)]
        enc += [_ResBlock(hid) for _ in range(cfg.num_res_blocks)]
        enc += [nn.ReLU(), nn.Conv2d(hid, d, 1)]
        self.encoder = nn.Sequential(*enc)
        self.quantizer = VectorQuantizer(
            cfg.num_codes,
            d,
            cfg.beta,
            ema=cfg.ema,
            ema_decay=cfg.ema_decay,
            reseed_dead_codes=cfg.reseed_dead_codes,
            dead_code_steps=cfg.dead_code_steps,
        )
        self.palette = cfg.recon_loss == "palette_ce"
        n_out = len(CLASS_NAMES) if self.palette else c  # class logits, or RGB
        dec: list[nn.Module]
        if cfg.decoder == "cell":
            # 1×1 convs then a pixel shuffle: each cell's f×f patch comes from its own code
            # alone, so what a code draws is where it sits, and dropping it drops exactly that.
            f = 2**cfg.num_downsamples
            dec = [nn.Conv2d(d, hid, 1), nn.ReLU(), nn.Conv2d(hid, hid, 1), nn.ReLU(),
                   nn.Conv2d(hid, n_out * f * f, 1), nn.PixelShuffle(f)]
        else:  # "conv": 3×3 convs and transposed convs, context across cells
            dec = [nn.Conv2d(d, hid, 3, padding=1)]
            dec += [_ResBlock(hid) for _ in range(cfg.num_res_blocks)]
            dec += [nn.ReLU()]
            ch = hid
            for i in range(cfg.num_downsamples):
                last = i == cfg.num_downsamples - 1
                out = n_out if last else max(hid // 2, 1)
                dec += [nn.ConvTranspose2d(ch, out, 4, stride=2, padding=1)]
                dec += [] if last else [nn.ReLU()]
                ch = out
        # mse: a sigmoid, since targets are in [0, 1] and bounded outputs keep figures defined.
        self.decoder = nn.Sequential(*dec) if self.palette else nn.Sequential(*dec, nn.Sigmoid())
        # palette_ce class weights (1 until the trainer sets them from the training frames);
        # a buffer, so a checkpoint carries the loss it was trained with.
        self.register_buffer("class_weights", torch.ones(len(CLASS_NAMES)))

    @torch.no_grad()
    def set_class_weights(self, frequency: Tensor) -> Tensor:
        """Class weights ∝ ``frequency ** -class_weight_power`` (pixel shares per class) times
        ``class_weight_scale``, scaled so the pixel-weighted mean is 1 and capped at
        ``max_class_weight``; absent classes get the cap. Returns the weights."""
        f = torch.as_tensor(frequency, dtype=torch.float32).flatten()
        if f.numel() != len(CLASS_NAMES) or (f < 0).any() or f.sum() <= 0:
            raise ValueError(f"frequency must be {len(CLASS_NAMES)} non-negative pixel shares "
                             f"({', '.join(CLASS_NAMES)}), got {f.tolist()}")
        f = f / f.sum()
        w = torch.where(f > 0, f.clamp_min(1e-12) ** -self.cfg.class_weight_power, torch.inf)
        scale = dict(self.cfg.class_weight_scale)
        w = w * torch.tensor([float(scale.get(c, 1.0)) for c in CLASS_NAMES])
        w = w / (f * torch.where(f > 0, w, 0.0)).sum()
        self.class_weights.copy_(w.clamp(max=self.cfg.max_class_weight))
        return self.class_weights.clone()

    # ----------------------------------------------------------------- shapes / checks
    @property
    def downsample(self) -> int:
        return 2**self.cfg.num_downsamples

    def latent_shape(self, image_hw: tuple[int, int] = (64, 64)) -> tuple[int, int, int]:
        """(D, h, w) of `encode` for images of size `image_hw`."""
        h, w = image_hw
        self._check_hw(h, w)
        return self.cfg.embedding_dim, h // self.downsample, w // self.downsample

    def _check_hw(self, h: int, w: int) -> None:
        f = self.downsample
        if h % f or w % f or h < f or w < f:
            raise ValueError(
                f"image height/width must be positive multiples of {f} "
                f"(2**num_downsamples), got {h}x{w}"
            )

    def _prepare_pixels(self, pixels: Tensor) -> Tensor:
        if not isinstance(pixels, Tensor):
            raise ValueError(f"pixels must be a torch.Tensor, got {type(pixels).__name__}")
        if pixels.ndim < 3 or pixels.shape[-3] != self.cfg.in_channels:
            raise ValueError(
                f"pixels must have shape [*B, {self.cfg.in_channels}, H, W], "
                f"got {tuple(pixels.shape)}"
            )
        self._check_hw(pixels.shape[-2], pixels.shape[-1])
        if pixels.dtype == torch.uint8:
            return pixels.float().div_(255.0)
        if pixels.dtype.is_floating_point:
            return pixels.float()
        raise ValueError(f"pixels must be uint8 or floating point, got dtype {pixels.dtype}")

    def _check_latent(self, z: Tensor) -> None:
        if z.ndim < 3 or z.shape[-3] != self.cfg.embedding_dim:
            raise ValueError(
                f"latent must have shape [*B, {self.cfg.embedding_dim}, h, w], "
                f"got {tuple(z.shape)}"
            )

    # ------------------------------------------------------------------------ API
    def encode(self, pixels: Tensor) -> Tensor:
        """Encoder output z_e `[*B, D, h, w]` (float) for pixels `[*B, 3, H, W]`."""
        x = self._prepare_pixels(pixels)
        lead = x.shape[:-3]
        z = self.encoder(x.reshape(-1, *x.shape[-3:]))
        return z.reshape(*lead, *z.shape[-3:])

    def quantize(self, z_e: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """(straight-through z_q `[*B, D, h, w]`, codes `[*B, h, w]` long, loss terms)."""
        self._check_latent(z_e)
        lead = z_e.shape[:-3]
        z_q, codes, stats = self.quantizer(z_e.reshape(-1, *z_e.shape[-3:]))
        return z_q.reshape(*lead, *z_q.shape[-3:]), codes.reshape(*lead, *codes.shape[-2:]), stats

    def codes(self, pixels: Tensor) -> Tensor:
        """Codes `[*B, h, w]` only (no loss terms, no codebook updates)."""
        z = self.encode(pixels)
        flat = z.movedim(-3, -1).reshape(-1, z.shape[-3])
        return self.quantizer.nearest(flat).reshape(*z.shape[:-3], *z.shape[-2:])

    def decode_logits(self, z: Tensor) -> Tensor:
        """The decoder's raw output `[*B, C, H, W]`: class logits (palette_ce) or RGB (mse)."""
        self._check_latent(z)
        lead = z.shape[:-3]
        x = self.decoder(z.reshape(-1, *z.shape[-3:]))
        return x.reshape(*lead, *x.shape[-3:])

    def decode(self, z: Tensor) -> Tensor:
        """Image `[*B, 3, H, W]` in [0, 1] from any latent (z_q, z_e or a masked z_e).

        palette_ce: each pixel's most likely class, drawn in its palette colour."""
        out = self.decode_logits(z)
        if not self.palette:
            return out
        return palette_image(out.argmax(-3))

    def decode_codes(self, codes: Tensor) -> Tensor:
        """Image `[*B, 3, H, W]` from integer codes `[*B, h, w]`."""
        if codes.ndim < 2:
            raise ValueError(f"codes must have shape [*B, h, w], got {tuple(codes.shape)}")
        return self.decode(self.quantizer.lookup(codes))

    def forward(self, pixels: Tensor) -> dict[str, Tensor]:
        """Eq. 1 on a batch: returns `loss` plus its terms and codebook statistics."""
        x = self._prepare_pixels(pixels)
        x = x.reshape(-1, *x.shape[-3:])  # the objective works on a flat batch of frames
        z_e = self.encode(x)
        if not self.palette:
            z_q, codes, stats = self.quantize(z_e)
            recon = self.decode(z_q)
            recon_loss = F.mse_loss(recon, x)
        else:
            target = palette_classes(x)  # [N, H, W]
            f = self.downsample  # a cell's weight: its rarest pixel's, for re-seeding
            cell_w = F.max_pool2d(self.class_weights[target][:, None], f)[:, 0]
            z_q, codes, stats = self.quantizer(z_e, cell_w)
            logits = self.decoder(z_q)
            recon_loss = F.cross_entropy(logits, target, weight=self.class_weights)
            recon = palette_image(logits.argmax(1))
        return {
            "loss": recon_loss + stats["vq_loss"],
            "recon_loss": recon_loss,
            **stats,
            "recon": recon,
            "codes": codes,
            "z_e": z_e,
        }
