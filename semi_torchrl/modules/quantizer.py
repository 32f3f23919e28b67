"""The vector quantiser of the VQ-VAE (paper §3.1): nearest codebook entry per latent cell.

Its codes are what SEMI's masks are built from (§3.2). Kept apart from the encoder/decoder
(`modules/vqvae.py`) because it carries its own upkeep: optional EMA codebook updates and the
re-seeding of dead codes that must spare codes of rare classes (a vehicle's code may be used
in one batch out of 50; see the
`VQVAEConfig` fields and `docs/DESIGN.md`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["VectorQuantizer"]


class VectorQuantizer(nn.Module):
    """Nearest-neighbour codebook lookup with a straight-through gradient.

    Works on channel-first latents `[N, D, h, w]`. Returns the straight-through z_q (its
    value is the codebook vector, its gradient flows to z_e), the codes `[N, h, w]` and a
    dict of loss terms / statistics.
    """

    def __init__(
        self,
        num_codes: int = 128,
        dim: int = 16,
        beta: float = 0.25,
        *,
        ema: bool = False,
        ema_decay: float = 0.99,
        reseed_dead_codes: bool = False,
        dead_code_steps: int = 200,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.num_codes, self.dim, self.beta = int(num_codes), int(dim), float(beta)
        self.ema, self.ema_decay, self.eps = bool(ema), float(ema_decay), float(eps)
        self.reseed_dead_codes = bool(reseed_dead_codes)
        self.dead_code_steps = int(dead_code_steps)
        weight = torch.empty(self.num_codes, self.dim).uniform_(
            -1.0 / self.num_codes, 1.0 / self.num_codes
        )
        self.codebook = nn.Parameter(weight, requires_grad=not self.ema)
        # EMA statistics (used only with ema=True; re-seeding tracks usage in `last_used`).
        self.register_buffer("ema_count", torch.full((self.num_codes,), 1.0 / self.num_codes))
        self.register_buffer("ema_sum", weight / self.num_codes)  # = codebook * count
        # Dead-code tracking: training batches seen, and the batch each code was last used in.
        self.register_buffer("batches", torch.zeros((), dtype=torch.long))
        self.register_buffer("last_used", torch.zeros(self.num_codes, dtype=torch.long))

    def nearest(self, flat: Tensor) -> Tensor:
        """Index of the nearest codebook vector for each row of `flat` [N, D]."""
        cb = self.codebook.detach()
        # ‖x‖² − 2·x·e + ‖e‖², computed in place on the [N, K] product: the same IEEE
        # operations as `x2 - 2.0 * flat @ cb.t() + c2` (scaling by −2 is exact, and
        # a − b = a + (−b)), so the codes are bit-identical, without the two [N, K]
        # temporaries (64 MB each for a 256-frame batch at K = 256; 2x faster, tests/test_vqvae.py
        # checks the codes against the old expression)
        dist = flat @ cb.t()
        dist.mul_(-2.0).add_(flat.pow(2).sum(1, keepdim=True)).add_(cb.pow(2).sum(1)[None])
        return dist.argmin(1)

    def lookup(self, codes: Tensor) -> Tensor:
        """Codebook vectors for integer codes `[*B, h, w]` -> `[*B, D, h, w]`."""
        if codes.dtype.is_floating_point or codes.dtype == torch.bool:
            raise ValueError(f"codes must be an integer tensor, got dtype {codes.dtype}")
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.num_codes):
            raise ValueError(
                f"codes must lie in [0, {self.num_codes}), got range "
                f"[{int(codes.min())}, {int(codes.max())}]"
            )
        return F.embedding(codes, self.codebook).movedim(-1, -3)

    def forward(
        self, z_e: Tensor, cell_weights: Tensor | None = None
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """`cell_weights` `[N, h, w]` (optional): how strongly a re-seeded code should be drawn
        from each cell (the VQ-VAE passes its class weights: rare content first)."""
        if z_e.ndim != 4 or z_e.shape[1] != self.dim:
            raise ValueError(
                f"z_e must have shape [N, {self.dim}, h, w], got {tuple(z_e.shape)}"
            )
        n, d, h, w = z_e.shape
        flat = z_e.permute(0, 2, 3, 1).reshape(-1, d)
        codes = self.nearest(flat.detach())
        onehot = F.one_hot(codes, self.num_codes).to(flat.dtype)
        if self.training and (self.ema or self.reseed_dead_codes):
            cw = None if cell_weights is None else cell_weights.reshape(-1).to(flat.dtype)
            self._update_codebook(flat.detach(), onehot, cw)
        z_q_flat = F.embedding(codes, self.codebook)
        codebook_loss = F.mse_loss(z_q_flat, flat.detach())
        commitment_loss = F.mse_loss(flat, z_q_flat.detach())
        # Straight-through: forward value is z_q, backward is identity onto z_e.
        z_q_st = flat + (z_q_flat - flat).detach()
        z_q = z_q_st.view(n, h, w, d).permute(0, 3, 1, 2)
        probs = onehot.mean(0)
        stats = {
            "codebook_loss": codebook_loss,
            "commitment_loss": commitment_loss,
            # With EMA the codebook learns from the moving averages, not from this term.
            "vq_loss": (0.0 if self.ema else 1.0) * codebook_loss + self.beta * commitment_loss,
            "perplexity": torch.exp(-(probs * torch.log(probs + 1e-10)).sum()).detach(),
            "code_usage": (probs > 0).float().mean().detach(),
        }
        return z_q, codes.view(n, h, w), stats

    @torch.no_grad()
    def _update_codebook(self, flat: Tensor, onehot: Tensor, cell_weights: Tensor | None) -> None:
        count = onehot.sum(0)
        if self.ema:
            decay = self.ema_decay
            self.ema_count.mul_(decay).add_(count / max(flat.shape[0], 1), alpha=1 - decay)
            self.ema_sum.mul_(decay).add_(onehot.t() @ flat / max(flat.shape[0], 1), alpha=1 - decay)
            total = self.ema_count.sum()
            smoothed = (self.ema_count + self.eps) / (total + self.num_codes * self.eps) * total
            self.codebook.data.copy_(self.ema_sum / smoothed[:, None])
        if self.reseed_dead_codes:
            self.batches += 1
            self.last_used[count > 0] = self.batches
            dead = (self.batches - self.last_used >= self.dead_code_steps).nonzero().flatten()
            if dead.numel():
                w = torch.ones(flat.shape[0], device=flat.device) if cell_weights is None else cell_weights
                pick = torch.multinomial(w, dead.numel(), replacement=dead.numel() > int((w > 0).sum()))
                self.last_used[dead] = self.batches  # a fresh code gets a full grace period
                self.codebook.data[dead] = flat[pick]
                self.ema_sum[dead] = flat[pick] / self.num_codes
                self.ema_count[dead] = 1.0 / self.num_codes
