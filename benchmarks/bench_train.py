"""Training-side benchmarks for SEMI, all in one run so the numbers share a machine state.

1. SemanticMaskTransform at the paper's batch (32 sequences × 4 masks, n_s=4, D=16,
   16×16) vs the memory floor (clone of a tensor of the output's size; target ≤ 3×) and
   vs a per-sample Python-loop implementation of the same masks.
2. The mask's share of one BC step (gather cached sequences + mask + Eq. 2 loss forward/
   backward + Adam step; target ≤ 5 %).
3. BC steps/s on cached VQ latents (`encode_frames_once`) vs re-encoding the n_s images of
   each sequence with the VQ-VAE encoder every step (target ≥ 2×).
4. VQ-VAE training throughput (images/s, Eq. 1 step with Adam).
5. The project's trainers (`train_policy`, `train_vqvae`: TorchRL replay-buffer sampling,
   mask transform, `SEMIBCLoss`, history and checks) against a plain PyTorch loop on the
   same model, batch and optimiser (batches by tensor indexing from in-memory tensors):
   BC steps/s and VQ-VAE images/s, TorchRL overhead = 1 - project / plain (target ≤ 10 %),
   per torch thread count of `compare_threads`, on `device` (cpu; cuda when asked).

    python benchmarks/bench_train.py threads=1     # writes benchmarks/results/bench_train.*
    python benchmarks/bench_train.py --config-name quick out=runs/bench   # smoke run
    python benchmarks/bench_train.py compare_threads=[1,2]   # 5. at 1 and 2 threads
    python benchmarks/bench_train.py device=cuda out=runs/bench   # 5. on the GPU
    python benchmarks/bench_train.py --help        # every key, its default and meaning

Keys and defaults: ``BenchTrainConfig`` below; presets ``benchmarks/configs/bench_train/``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _train_plain import NS, B, K, M, P, timed_steps, vs_plain, vs_plain_markdown  # noqa: E402

from semi_torchrl.data.sequences import SequenceSampler  # noqa: E402
from semi_torchrl.methods import make_policy  # noqa: E402
from semi_torchrl.modules.transforms import SemanticMaskTransform, VQEncode  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402
from semi_torchrl.objectives.bc import SEMIBCLoss  # noqa: E402
from semi_torchrl.trainers.latents import encode_frames_once  # noqa: E402
from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass
class BenchTrainConfig:
    threads: int | None = None  # torch threads (null: torch's default)
    reps: int = 30  # timed repetitions per measurement (medians reported)
    frames: int = 4000  # frames in the synthetic buffer (encode once, BC sampling)
    out: str | None = None  # results folder (null: benchmarks/results)
    device: str = "cpu"  # 5. trainers vs plain loop on this device: cpu, cuda, cuda:N
    compare_threads: list[int] | None = None  # 5. torch thread counts (null: the run's own)
    rounds: int = 2  # 5. project/plain alternations (medians over all: drift hits both alike)


def timeit(fn, reps: int, warmup: int = 2) -> float:
    """Median wall time of `fn()` in seconds."""
    return statistics.median(timed_steps(fn, reps, warmup))


def loop_mask(latent: torch.Tensor, codes: torch.Tensor, p: float, m: int, k: int) -> torch.Tensor:
    """Reference implementation: one Python iteration per (sample, mask copy)."""
    b = latent.shape[0]
    out = torch.empty(b, m, *latent.shape[1:])
    for i in range(b):
        for j in range(m):
            keep = (torch.rand(k) >= p).float() / (1 - p)
            out[i, j] = latent[i] * keep[codes[i, 0]][None, None]
    return out


def make_frames(n_frames: int, ep_len: int, path: str) -> TensorDictReplayBuffer:
    """Synthetic frame buffer with the dataset module's layout (memmap storage)."""
    episode = torch.arange(n_frames) // ep_len
    step = torch.arange(n_frames) % ep_len
    td = TensorDict(
        {
            "pixels": torch.randint(0, 256, (n_frames, 3, 64, 64), dtype=torch.uint8),
            "speed": torch.rand(n_frames, 1) * 15,
            "action": torch.rand(n_frames, 3),
            "episode": episode,
            "step": step,
        },
        [n_frames],
    )
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n_frames, scratch_dir=path))
    rb.extend(td)
    return rb


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_train", argv, schema=BenchTrainConfig)
    args: BenchTrainConfig = OmegaConf.to_object(cfg)
    out = Path(args.out) if args.out else RESULTS
    if args.threads:
        torch.set_num_threads(args.threads)
    reps, n_frames = args.reps, args.frames
    torch.manual_seed(0)
    load_before = os.getloadavg()
    res: dict = {}

    # ---------------------------------------------------------------- 1. mask transform
    latent = torch.randn(B, NS, 16, 16, 16)
    codes = torch.randint(0, K, (B, NS, 16, 16))
    td = TensorDict({"latent": latent, "codes": codes, "action": torch.rand(B, 3),
                     "speed": torch.rand(B, 1)}, [B])
    mask = SemanticMaskTransform(K, P, M, generator=0)
    out_like = torch.randn(B, M, NS, 16, 16, 16)
    t_mask = timeit(lambda: mask(td), reps * 3)
    t_floor = timeit(lambda: out_like.clone(), reps * 3)
    t_loop = timeit(lambda: loop_mask(latent, codes, P, M, K), max(3, reps // 3))
    res["mask"] = {
        "output_shape": list(out_like.shape),
        "output_MB": out_like.numel() * 4 / 1e6,
        "semantic_mask_ms": t_mask * 1e3,
        "memory_floor_clone_ms": t_floor * 1e3,
        "python_loop_ms": t_loop * 1e3,
        "ratio_to_floor": t_mask / t_floor,
        "speedup_vs_loop": t_loop / t_mask,
    }

    with tempfile.TemporaryDirectory() as tmp:
        frames = make_frames(n_frames, 100, os.path.join(tmp, "frames"))
        vq = VQVAE().eval()
        t0 = time.perf_counter()
        cached = encode_frames_once(frames, vq, path=os.path.join(tmp, "cached"), batch_size=256)
        res["encode_once_s"] = time.perf_counter() - t0
        res["frames"] = n_frames

        # ------------------------------------------------ 2./3. BC steps: cached vs re-encode
        policy = make_policy("semi")
        loss = SEMIBCLoss(policy)
        opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
        s_cached = SequenceSampler(cached, NS, generator=0)
        s_pix = SequenceSampler(frames, NS, seq_keys=("pixels",), generator=0)
        enc = VQEncode(vq)

        def update(batch: TensorDict) -> None:
            opt.zero_grad()
            loss(batch)["loss"].backward()
            opt.step()

        def step_cached() -> None:
            update(mask(s_cached.sample(B)))

        def step_reencode() -> None:
            seq = enc(s_pix.sample(B))  # pixels [B, n_s, 3, 64, 64] -> latent, codes
            update(mask(seq))

        fixed = mask(s_cached.sample(B))
        t_cached = timeit(step_cached, reps)
        t_reenc = timeit(step_reencode, max(3, reps // 2))
        t_gather = timeit(lambda: s_cached.sample(B), reps)
        t_update = timeit(lambda: update(fixed), reps)
        res["bc_step"] = {
            "batch": f"{B} sequences x {M} masks, n_s={NS}, latent 16x16x16",
            "policy_params": sum(p.numel() for p in policy.parameters()),
            "cached_step_ms": t_cached * 1e3,
            "gather_ms": t_gather * 1e3,
            "update_ms": t_update * 1e3,
            "mask_share_of_step": t_mask / t_cached,
            "reencode_step_ms": t_reenc * 1e3,
            "cached_steps_per_s": 1 / t_cached,
            "reencode_steps_per_s": 1 / t_reenc,
            "cached_speedup": t_reenc / t_cached,
        }
        # ------------------------------------------ 5. trainers vs plain PyTorch loops
        res["vs_plain"] = vs_plain(frames, cached, args, tmp)
        del cached, frames

    # ---------------------------------------------------------------- 4. VQ-VAE training
    vq = VQVAE().train()
    vq_opt = torch.optim.Adam(vq.parameters(), lr=2e-4)
    imgs = torch.randint(0, 256, (B, 3, 64, 64), dtype=torch.uint8)

    def vq_step() -> None:
        vq_opt.zero_grad()
        vq(imgs)["loss"].backward()
        vq_opt.step()

    t_vq = timeit(vq_step, max(3, reps // 2))
    res["vqvae_train"] = {"batch": B, "step_ms": t_vq * 1e3, "images_per_s": B / t_vq,
                          "params": sum(p.numel() for p in vq.parameters())}

    res["targets"] = {
        "mask_le_3x_floor": res["mask"]["ratio_to_floor"] <= 3,
        "mask_share_le_5pct": res["bc_step"]["mask_share_of_step"] <= 0.05,
        "cached_ge_2x_reencode": res["bc_step"]["cached_speedup"] >= 2,
        "torchrl_overhead_le_10pct": all(
            v[k]["overhead"] <= 0.10 for v in res["vs_plain"]["threads"].values() for k in ("bc", "vqvae")),
    }
    res["machine"] = {
        "command": "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "machine": machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "device": res["vs_plain"]["device"],
        "gpu": (torch.cuda.get_device_name(torch.device(args.device))
                if args.device.startswith("cuda") else None),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_train.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "bench_train.md").write_text(markdown(res))
    print(markdown(res))


def markdown(r: dict) -> str:
    m, s, v, mach = r["mask"], r["bc_step"], r["vqvae_train"], r["machine"]
    ok = {True: "yes", False: "**no**"}
    t = r["targets"]
    lines = [
        "# bench_train",
        "",
        f"Command: `{mach['command']}`  ",
        f"Machine: {mach['machine']}, "  # names the torch CPU kernels' ISA, as every results file
        f"torch {mach['torch']}, torch threads {mach['torch_threads']}, "
        f"load avg before/after {mach['loadavg_before'][0]:.2f}/{mach['loadavg_after'][0]:.2f} "
        "(the machine is shared; medians of repeated runs)",
        "",
        "| measurement | value | target |",
        "|---|---|---|",
        f"| SemanticMaskTransform, output {m['output_shape']} ({m['output_MB']:.1f} MB) | "
        f"{m['semantic_mask_ms']:.2f} ms | |",
        f"| memory floor (clone of output-sized tensor) | {m['memory_floor_clone_ms']:.2f} ms | |",
        f"| mask / floor | {m['ratio_to_floor']:.2f}× | ≤ 3× ({ok[t['mask_le_3x_floor']]}) |",
        f"| per-sample Python loop | {m['python_loop_ms']:.1f} ms "
        f"({m['speedup_vs_loop']:.0f}× slower) | |",
        f"| BC step on cached latents ({s['batch']}) | {s['cached_step_ms']:.1f} ms "
        f"(gather {s['gather_ms']:.1f}, update {s['update_ms']:.1f}) | |",
        f"| mask share of BC step | {100 * s['mask_share_of_step']:.1f} % | ≤ 5 % "
        f"({ok[t['mask_share_le_5pct']]}) |",
        f"| BC steps/s cached vs re-encoding | {s['cached_steps_per_s']:.2f} vs "
        f"{s['reencode_steps_per_s']:.2f} ({s['cached_speedup']:.1f}×) | ≥ 2× "
        f"({ok[t['cached_ge_2x_reencode']]}) |",
        f"| encode_frames_once, {r['frames']} frames | {r['encode_once_s']:.1f} s | |",
        f"| VQ-VAE training (batch {v['batch']}, {v['params']} params) | "
        f"{v['images_per_s']:.0f} images/s | |",
        "",
        f"Policy: default `make_policy('semi')`, {s['policy_params']} parameters.",
        "",
        *vs_plain_markdown(r["vs_plain"], ok[t["torchrl_overhead_le_10pct"]], mach.get("gpu")),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    run_recipe(main)
