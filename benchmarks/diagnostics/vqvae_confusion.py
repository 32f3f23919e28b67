"""Where a main job's VQ-VAE loses each class: the confusion matrix and the route's boundary.

Why: a class's recall (the VQ-VAE stage's ``metrics.json``) says how many of its pixels come
back wrong, not what they became or where they were, and the policy sees the route only
through the codes; the route's recall, the one the policy needs most, was found to be lost on
its 2–3 px edges, to markings and vehicles (``benchmarks/results/vqvae_confusion.md``). This
measures that on the run's held-out episodes (the frames its recall is measured on, here more
of them):

    python benchmarks/diagnostics/vqvae_confusion.py run=runs/semi_bc      # a main-job out_dir
    python benchmarks/diagnostics/vqvae_confusion.py run=... cls=vehicle frames=2048 out=runs/x name=x
    python benchmarks/diagnostics/vqvae_confusion.py --help               # the keys and defaults

Keys: ``run`` (a main job's ``out_dir``: its ``config.yaml``, dataset and VQ-VAE), ``cls`` (the
class whose boundary is measured), ``frames`` (evenly spaced held-out frames), ``out`` and
``name``: writes ``<out>/<name>.json`` and ``.md`` (empty ``out``: ``benchmarks/results``;
default name ``vqvae_confusion``). ``diagnose(run, ...)`` does the same from Python.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from semi_torchrl.data.splits import split_episodes  # noqa: E402
from semi_torchrl.envs.bev import CLASS_NAMES  # noqa: E402
from semi_torchrl.modules.semantics import boundary_recall, class_confusion  # noqa: E402
from semi_torchrl.pipeline.training import open_dataset  # noqa: E402
from semi_torchrl.trainers.vqvae import load_vqvae  # noqa: E402
from semi_torchrl.utils.config import key_values  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "results"
SCRIPT = "benchmarks/diagnostics/vqvae_confusion.py"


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
    """The confusion of the command line's run, printed and written to ``<out>/<name>.*``."""
    a = key_values(argv, {"run": "", "cls": "route", "frames": 1024, "out": "",
                          "name": "vqvae_confusion"}, f"python {SCRIPT}", usage=__doc__)
    if not a["run"]:
        raise SystemExit("vqvae_confusion: run=<a main job's out_dir> is required")
    torch.set_num_threads(1)
    d = diagnose(a["run"], a["cls"], int(a["frames"]))
    c, b = a["cls"], d[a["cls"]]
    present = list(d["comes_back_as"])
    lines = [f"# Where the VQ-VAE loses each class ({d['frames']} held-out frames of `{a['run']}`)", "",
             f"Command: `{run_meta(SCRIPT)['command']}`", "",
             "Row: the input pixel's class; column: the class it comes back as (share of the row).", "",
             "| class | " + " | ".join(present) + " | precision |", "|---" * (len(present) + 2) + "|"]
    lines += [f"| {r} | " + " | ".join(f"{d['comes_back_as'][r][k]:.3f}" for k in present)
              + f" | {d['precision'].get(r, float('nan')):.3f} |" for r in present]
    nxt = ", ".join(f"{k} {v:.2f}" for k, v in b["missed_boundary_next_to"].items() if v == v and v > 0)
    lines += ["", f"**{c}**: {b['pixels']} pixels, {b['boundary_share']:.1%} of them on its boundary "
              f"(a 4-neighbour of another class). Recall on the boundary {b['recall_boundary']:.4f}, "
              f"inside {b['recall_inner']:.4f}; {b['missed_on_boundary']:.1%} of the missed pixels are "
              f"boundary pixels, which lie next to (shares, not exclusive): {nxt}."]
    write_results(a["out"] or RESULTS, a["name"], {"meta": run_meta(SCRIPT), **d}, lines)
    print("\n".join(lines))
    return d


if __name__ == "__main__":
    main(sys.argv[1:])
