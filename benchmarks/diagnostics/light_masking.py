"""Can SEMI's masks hide the confounder? The brake light in each seed's codes, per suite seed.

Why: SEMI can only undo a copycat that leans on the light if a semantic mask can take the light
away, which needs the VQ-VAE to reconstruct it (its recall) and the codes covering it to be
dropped together. For every ``data_s<seed>`` of a confounded table2 suite
(``data_per_seed``: its own dataset and VQ-VAE), on the held-out episodes' lit frames:

* ``recall``: the light's pixels that come back as the light (the goal: >= 0.9);
* ``removal_semantic_all``: the share of semantic masks (each code dropped with ``mask_prob``,
  as ``SemanticMaskTransform``) that drop *every* code covering the light, so the light is gone
  from the frame; ``removal_semantic``: at least half of it; ``specificity``: the share of the
  light's cells whose code is used mostly on the light (``modules.semantics.code_semantics``);
* the dataset's confounder strength (``data.inspection.confounder_strength``: the light's AUC
  for "the expert brakes > 0.1").

    python benchmarks/diagnostics/light_masking.py suite=runs/table2/confusion/confounded
    python benchmarks/diagnostics/light_masking.py suite=... mask_prob=0.6 frames=1024 out=runs/x name=x

Writes ``<out>/<name>.json`` and ``.md`` (default: ``benchmarks/results/light_masking.md`` and its JSON).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from semi_torchrl.data.inspection import brake_light_frames, confounder_strength  # noqa: E402
from semi_torchrl.data.splits import split_episodes  # noqa: E402
from semi_torchrl.modules.semantics import class_recall, code_semantics  # noqa: E402
from semi_torchrl.pipeline.training import open_dataset  # noqa: E402
from semi_torchrl.trainers.vqvae import load_vqvae  # noqa: E402
from semi_torchrl.utils.config import key_values  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "results"
SCRIPT = "benchmarks/diagnostics/light_masking.py"


def measure(seed_dir: Path, *, mask_prob: float = 0.6, frames: int = 1024, val_fraction: float = 0.1,
            batch: int = 128) -> dict:
    """The light's recall and maskability for one ``data_s<seed>`` directory (dataset + VQ-VAE)."""
    ckpt, dataset = seed_dir / "vqvae" / "vqvae.pt", seed_dir / "dataset"
    for p in (ckpt, dataset):
        if not p.exists():
            raise SystemExit(f"light_masking: {p} does not exist (suite= must be a table2 suite run with data_per_seed)")
    model = load_vqvae(ckpt)
    _, _, data = open_dataset(dataset)
    split = split_episodes(data, val_fraction)
    lo = split.boundary if split.val_episodes else 0
    held = data.get("pixels")[lo:split.n]
    lit = torch.from_numpy(brake_light_frames(held)).nonzero().flatten()
    if not lit.numel():
        return {"lit_frames": 0, "strength": confounder_strength(dataset)}
    rows = lit[torch.linspace(0, lit.numel() - 1, min(frames, lit.numel())).round().long().unique()]
    pixels = held[rows].clone()
    with torch.no_grad():  # one pass: the forward returns the codes beside the reconstruction
        outs = [model(pixels[i:i + batch]) for i in range(0, len(rows), batch)]
    recon, codes = (torch.cat([o[k] for o in outs]) for k in ("recon", "codes"))
    sem = code_semantics(codes, pixels, model.cfg.num_codes, cls="brake_light", mask_prob=mask_prob,
                         generator=torch.Generator().manual_seed(0))
    return {"lit_frames": len(rows), "recall": class_recall(pixels, recon).get("brake_light"),
            **{k: sem[k] for k in ("specificity", "removal_semantic", "removal_semantic_all", "objects")},
            "mask_prob": mask_prob, "strength": confounder_strength(dataset)}


def main(argv: Sequence[str]) -> dict:
    a = key_values(argv, {"suite": "", "mask_prob": 0.6, "frames": 1024, "out": "", "name": "light_masking"},
                   f"python {SCRIPT}", usage=__doc__)
    suite = Path(a["suite"])
    seeds = sorted(suite.glob("data_s*"), key=lambda p: int(p.name[6:])) if a["suite"] else []
    if not seeds:
        raise SystemExit(f"light_masking: suite={a['suite']!r} holds no data_s<seed> directories "
                         "(a confounded table2 suite run with data_per_seed=true)")
    torch.set_num_threads(1)
    unfinished = [p.name for p in seeds if not (p / "stages" / "encode.json").exists()]  # still running
    res = {p.name[5:]: measure(p, mask_prob=float(a["mask_prob"]), frames=int(a["frames"]))
           for p in seeds if p.name not in unfinished}
    lines = [f"# Can the masks hide the brake light? ({suite.name} suite, held-out lit frames)", "",
             f"Command: `{run_meta(SCRIPT)['command']}`", "",
             f"Semantic masks at p = {a['mask_prob']}. Goal: recall >= 0.9 and the light gone (every code "
             "covering it dropped) in about p of the masks.", "",
             "| seed | lit frames | light recall | codes specific to it | mask hides half | mask hides all "
             "| light AUC for brake > 0.1 | lit share |", "|---|---|---|---|---|---|---|---|"]
    for seed, r in res.items():
        st = r["strength"]
        f = lambda k, r=r: "n/a" if r.get(k) is None else f"{r[k]:.3f}"  # noqa: E731
        lines.append(f"| {seed} | {r['lit_frames']} | {f('recall')} | {f('specificity')} | {f('removal_semantic')} "
                     f"| {f('removal_semantic_all')} | {st['auc']:.3f} | {st['lit_share']:.3f} |")
    if unfinished:
        lines += ["", f"Skipped (their data stages have not finished): {', '.join(unfinished)}."]
    write_results(a["out"] or RESULTS, a["name"], {"meta": run_meta(SCRIPT), "seeds": res,
                                                   "unfinished": unfinished}, lines)
    print("\n".join(lines))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
