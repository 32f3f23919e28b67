"""Where a main job's VQ-VAE loses each class: the confusion matrix and the route's boundary.

Issue #10 asks for route recall >= 0.9; the default VQ-VAE sits at 0.90 +/- 0.005 from draw to
draw. This says what the missing pixels became and where they were, on the run's held-out
episodes (the frames its ``metrics.json`` recall is measured on, here more of them):

    python benchmarks/vqvae_confusion.py run=runs/semi_bc            # a main-job out_dir
    python benchmarks/vqvae_confusion.py run=... cls=vehicle frames=2048 out=benchmarks/results name=x

Writes ``<out>/<name>.json`` and ``.md`` (default ``benchmarks/results/vqvae_confusion``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from semi_torchrl.utils.config import key_values  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402
from semi_torchrl.data.splits import split_episodes  # noqa: E402
from semi_torchrl.envs.bev import CLASS_NAMES  # noqa: E402
from semi_torchrl.modules.semantics import boundary_recall, class_confusion  # noqa: E402
from semi_torchrl.pipeline.training import open_dataset  # noqa: E402
from semi_torchrl.trainers.vqvae import load_vqvae  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def diagnose(run: str | Path, cls: str = "route", frames: int = 1024, batch: int = 128) -> dict:
    """Confusion (shares per input class) and ``cls``'s boundary recall on ``frames`` evenly spaced
    held-out frames of main-job directory ``run`` (its ``config.yaml``, dataset and VQ-VAE)."""
    run = Path(run)
    if cls not in CLASS_NAMES:
        raise SystemExit(f"vqvae_confusion: cls={cls!r} is not a class; classes: {', '.join(CLASS_NAMES)}")
    cfg = OmegaConf.load(run / "config.yaml")
    ckpt = Path(cfg.vqvae_checkpoint) if cfg.get("vqvae_checkpoint") else run / "vqvae" / "vqvae.pt"
    dataset = Path(cfg.dataset_dir) if cfg.get("dataset_dir") else run / "dataset"
    for p in (ckpt, dataset):
        if not p.exists():
            raise SystemExit(f"vqvae_confusion: {p} does not exist (run= must be a main job's out_dir)")
    model = load_vqvae(ckpt)
    _, _, data = open_dataset(dataset)
    split = split_episodes(data, float(cfg.data.val_fraction))
    lo = split.boundary if split.val_episodes else 0
    rows = torch.linspace(lo, split.n - 1, min(frames, split.n - lo)).round().long().unique()
    pixels = data.get("pixels")[rows].clone()
    with torch.no_grad():
        recon = torch.cat([model(pixels[i:i + batch])["recon"] for i in range(0, len(rows), batch)])
    conf = class_confusion(pixels, recon).double()
    shares = {a: {b: float(conf[i, j] / conf[i].sum()) for j, b in enumerate(CLASS_NAMES)}
              for i, a in enumerate(CLASS_NAMES) if conf[i].sum() > 0}
    precision = {b: float(conf[j, j] / conf[:, j].sum()) for j, b in enumerate(CLASS_NAMES) if conf[:, j].sum() > 0}
    return {"frames": len(rows), "held_out": bool(split.val_episodes), "checkpoint": str(ckpt),
            "comes_back_as": shares, "precision": precision, cls: boundary_recall(pixels, recon, cls)}


def main(argv: Sequence[str]) -> dict:
    a = key_values(argv, {"run": "", "cls": "route", "frames": 1024, "out": str(RESULTS),
                          "name": "vqvae_confusion"}, "vqvae_confusion")
    if not a["run"]:
        raise SystemExit("vqvae_confusion: run=<a main job's out_dir> is required")
    torch.set_num_threads(1)
    d = diagnose(a["run"], a["cls"], int(a["frames"]))
    c, b = a["cls"], d[a["cls"]]
    present = list(d["comes_back_as"])
    lines = [f"# Where the VQ-VAE loses each class ({d['frames']} held-out frames of `{a['run']}`)", "",
             f"Command: `{run_meta('benchmarks/vqvae_confusion.py')['command']}`", "",
             "Row: the input pixel's class; column: the class it comes back as (share of the row).", "",
             "| class | " + " | ".join(present) + " | precision |", "|---" * (len(present) + 2) + "|"]
    lines += [f"| {r} | " + " | ".join(f"{d['comes_back_as'][r][k]:.3f}" for k in present)
              + f" | {d['precision'].get(r, float('nan')):.3f} |" for r in present]
    nxt = ", ".join(f"{k} {v:.2f}" for k, v in b["missed_boundary_next_to"].items() if v == v and v > 0)
    lines += ["", f"**{c}**: {b['pixels']} pixels, {b['boundary_share']:.1%} of them on its boundary "
              f"(a 4-neighbour of another class). Recall on the boundary {b['recall_boundary']:.4f}, "
              f"inside {b['recall_inner']:.4f}; {b['missed_on_boundary']:.1%} of the missed pixels are "
              f"boundary pixels, which lie next to (shares, not exclusive): {nxt}."]
    write_results(a["out"], a["name"], {"meta": run_meta("benchmarks/vqvae_confusion.py"), **d}, lines)
    print("\n".join(lines))
    return d


if __name__ == "__main__":
    main(sys.argv[1:])
