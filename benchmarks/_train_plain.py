"""Table 1's training batch and the plain PyTorch loops ``bench_train.py`` compares the
project's trainers with (its part 5), split out of bench_train.py to keep each file readable.

Why plain loops: the target is the trainers' TorchRL overhead (replay-buffer sampling,
the mask transform, ``SEMIBCLoss``, history and checks) against the same model, batch and
optimiser with batches taken by tensor indexing from in-memory tensors (at most 10 %).
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import torch
from torchrl.data import TensorDictReplayBuffer
from torchrl.record.loggers import Logger

from semi_torchrl.data.sequences import SequenceSampler, frames_view, sequence_indices
from semi_torchrl.methods import make_policy
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers import PolicyTrainConfig, VQTrainConfig, train_policy, train_vqvae
from semi_torchrl.trainers._device import check_device

B, M, NS, P = 32, 4, 4, 0.6  # Table 1
# K follows the VQ-VAE this benchmark builds (`VQVAE()`: 256 by default; Table 1: 128):
# the masks index its codes, so a fixed 128 refuses the codes 128..255 it produces
K = VQVAEConfig.num_codes

class StepClock(Logger):
    """A TorchRL logger noting only when each step's ``train/loss`` arrives. With
    ``log_every=1`` the gaps between arrivals are the real trainer's step times (sampling,
    mask, loss, Adam, NaN check, history, monitor), measured inside ``train_policy`` /
    ``train_vqvae`` rather than in a replica of their loop."""

    def __init__(self) -> None:
        super().__init__("step_clock", "")

    def _create_experiment(self) -> None:
        self.times: list[float] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if name == "train/loss":
            self.times.append(time.perf_counter())

    def log_video(self, *args, **kwargs) -> None: ...
    def log_hparams(self, cfg) -> None: ...
    def log_histogram(self, *args, **kwargs) -> None: ...
    def __repr__(self) -> str: return "StepClock()"  # noqa: E704

    def gaps(self, warmup: int = 2) -> list[float]:
        return [b - a for a, b in zip(self.times, self.times[1:], strict=False)][warmup:]


def timed_steps(step, n: int, warmup: int = 2) -> list[float]:
    """Wall time of each of ``n`` calls of ``step()`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        step()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        step()
        out.append(time.perf_counter() - t0)
    return out


class PlainBC:
    """Eq. 2 with the semantic mask, in plain PyTorch: the same SEMINet (``make_policy``'s),
    Adam, batch (B sequences x M masks) and mask draw as ``train_policy`` on ``cached``, but
    sequences gathered by tensor indexing from in-memory tensors and no TensorDict."""

    def __init__(self, cached: TensorDictReplayBuffer, device: torch.device) -> None:
        fv = frames_view(cached)
        self.table = sequence_indices(fv.get("episode"), fv.get("step"), NS).to(device)
        self.lat, self.codes, self.speed, self.action = (
            fv.get(k).clone().to(device) for k in ("latent", "codes", "speed", "action"))
        torch.manual_seed(0)
        self.net = make_policy("semi").module.to(device)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=PolicyTrainConfig.lr)
        self.gen, self.device = torch.Generator().manual_seed(0), device

    def step(self) -> float:
        end = torch.randint(0, self.lat.shape[0], (B,), generator=self.gen).to(self.device)
        rows = self.table[end]  # [B, n_s]
        x = self.lat[rows]  # [B, n_s, D, h, w]
        keep = torch.rand(B, M, K, generator=self.gen).to(self.device) >= P
        ref = self.codes[rows[:, 0]].reshape(B, 1, -1).expand(B, M, -1)  # first frame's codes
        cell = keep.float().mul_(1 / (1 - P)).gather(-1, ref).view(B, M, 1, 1, *x.shape[-2:])
        pred = self.net(x.unsqueeze(1) * cell, self.speed[end].unsqueeze(1).expand(B, M, 1))
        loss = (pred - self.action[end].unsqueeze(1)).pow(2).reshape(-1, 3).mean(0).sum()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return loss.item()


class PlainVQ:
    """Eq. 1 in plain PyTorch: the trainer's default VQVAE and Adam, frames drawn by
    ``randint`` from an in-memory uint8 tensor (class weights left at 1: values, not cost)."""

    def __init__(self, frames: TensorDictReplayBuffer, device: torch.device) -> None:
        self.pixels = frames_view(frames).get("pixels").clone().to(device)
        torch.manual_seed(0)
        self.model = VQVAE().train().to(device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=VQTrainConfig.lr)
        self.gen, self.device = torch.Generator().manual_seed(0), device

    def step(self) -> float:
        idx = torch.randint(0, self.pixels.shape[0], (B,), generator=self.gen).to(self.device)
        loss = self.model(self.pixels[idx])["loss"]
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return loss.item()


def vs_plain(frames: TensorDictReplayBuffer, cached: TensorDictReplayBuffer, args: Any, tmp: str) -> dict:
    """5.: each trainer against its plain loop, alternating ``rounds`` times per thread count
    (``args``: bench_train's config: ``device``, ``reps``, ``rounds``, ``compare_threads``)."""
    device, n = check_device(args.device), args.reps
    own = torch.get_num_threads()
    out: dict = {"device": str(device), "rounds": args.rounds, "steps_per_round": n, "threads": {}}
    for threads in args.compare_threads or [own]:
        torch.set_num_threads(threads)
        t: dict[str, list[float]] = {"bc": [], "bc_plain": [], "vq": [], "vq_plain": []}
        for r in range(args.rounds):
            clock = StepClock()
            cfg = PolicyTrainConfig(method="semi", steps=n + 3, batch_size=B, num_masks=M,
                                    mask_prob=P, num_codes=K, ckpt_every=n + 3, log_every=1,
                                    resume=False, device=str(device))
            train_policy(SequenceSampler(cached, NS), cfg, os.path.join(tmp, f"bc{r}"), logger=clock,
                         progress=False)
            t["bc"] += clock.gaps()
            t["bc_plain"] += timed_steps(PlainBC(cached, device).step, n)
            clock = StepClock()
            vcfg = VQTrainConfig(steps=n + 3, batch_size=B, ckpt_every=n + 3, log_every=1,
                                 resume=False, device=str(device))
            train_vqvae(frames, vcfg, os.path.join(tmp, f"vq{r}"), logger=clock, progress=False)
            t["vq"] += clock.gaps()
            t["vq_plain"] += timed_steps(PlainVQ(frames, device).step, n)
        med = {k: statistics.median(v) for k, v in t.items()}
        out["threads"][str(threads)] = {
            "bc": {"project_step_ms": med["bc"] * 1e3, "plain_step_ms": med["bc_plain"] * 1e3,
                   "project_steps_per_s": 1 / med["bc"], "plain_steps_per_s": 1 / med["bc_plain"],
                   "overhead": 1 - med["bc_plain"] / med["bc"]},
            "vqvae": {"project_images_per_s": B / med["vq"], "plain_images_per_s": B / med["vq_plain"],
                      "overhead": 1 - med["vq_plain"] / med["vq"]},
        }
    torch.set_num_threads(own)
    return out


def vs_plain_markdown(vp: dict, ok: str, gpu: str | None) -> list[str]:
    """5. as its own table: one row per thread count."""
    where = vp["device"] + (f" ({gpu})" if gpu else "")
    lines = [
        f"Trainers vs a plain PyTorch loop (same model, batch and Adam), on {where}, medians of "
        f"{vp['rounds']} alternating rounds x {vp['steps_per_round']} steps; overhead = "
        f"1 - project / plain, target ≤ 10 % ({ok}):",
        "",
        "| torch threads | BC steps/s: trainer | plain | overhead | VQ-VAE images/s: trainer | plain "
        "| overhead |",
        "|---|---|---|---|---|---|---|",
    ]
    for th, v in vp["threads"].items():
        b, q = v["bc"], v["vqvae"]
        lines.append(f"| {th} | {b['project_steps_per_s']:.2f} | {b['plain_steps_per_s']:.2f} | "
                     f"{100 * b['overhead']:.1f} % | {q['project_images_per_s']:.0f} | "
                     f"{q['plain_images_per_s']:.0f} | {100 * q['overhead']:.1f} % |")
    return [*lines, ""]
