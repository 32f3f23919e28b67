"""Diagnostic: CIL-style action post-processing around a trained policy's heads."""

import torch
from torch import nn


class PPHeads(nn.Module):
    def __init__(self, heads, mode):
        super().__init__()
        self.heads, self.mode = heads, mode

    def forward(self, f):
        a = self.heads(f)
        t, b, s = a[..., 0], a[..., 1], a[..., 2]
        b = torch.where(b < 0.05, torch.zeros_like(b), b)
        if self.mode == "cil":
            b = torch.where(t > b, torch.zeros_like(b), b)
        elif self.mode == "ifu":
            t = torch.where(b > 0.1, torch.zeros_like(t), t)
        return torch.stack([t, b, s], -1)
