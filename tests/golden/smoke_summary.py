"""A code-independent summary of a smoke main-job run directory, for the golden test.

Why: the package's layering moved every module; the promise is "the same dataset,
checkpoints and report as before for the same seed". This reads only files the run wrote
(memmap dataset, torch checkpoints, results.json) and no ``semi_torchrl`` code, so the same
function summarised the run before the moves (``smoke_golden.json``) and after.

Re-recorded deliberately when the data are meant to change (the town suite replaced
highway-env's scenarios), never to make a refactoring pass:

    OMP_NUM_THREADS=1 python recipes/semi_bc.py --config-name smoke out_dir=RUN_DIR
    python tests/golden/smoke_summary.py RUN_DIR > tests/golden/smoke_golden.json
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict


def _sha(t: torch.Tensor) -> str:
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()[:16]


def _params(state: dict) -> dict[str, float]:
    """Sum and sum of squares over all float tensors (layout- and key-name-independent)."""
    ts = [v.double() for v in state.values() if torch.is_tensor(v) and v.is_floating_point()]
    return {"n": sum(t.numel() for t in ts), "sum": float(sum(t.sum() for t in ts)),
            "sumsq": float(sum((t * t).sum() for t in ts))}


def summarize(run: Path) -> dict:
    meta = json.loads((run / "dataset" / "dataset.json").read_text())
    n = int(meta.get("frames", meta.get("committed_frames", 0)))
    td = TensorDict.load_memmap(run / "dataset" / "storage")[:n]
    data = {"frames": n, **{k: _sha(td.get(k)) for k in ("pixels", "action", "speed", "episode")}}
    vq = torch.load(run / "vqvae" / "vqvae.pt", map_location="cpu", weights_only=True)
    pol = torch.load(run / "policy" / "policy_semi.pt", map_location="cpu", weights_only=True)
    res = json.loads((run / "report" / "results.json").read_text())
    # distance_m: every test starts at rest, so in a 30-frame smoke route nothing
    # crashes and timesteps alone no longer tell a driving row from a standing one.
    routes = sorted((r["method"], r["town"], r["route"], r.get("timesteps"), r.get("frames"),
                     round(float(r.get("collision_rate") or 0.0), 6),
                     round(float(r.get("distance_m") or 0.0), 2)) for r in res["routes"])
    return {
        "dataset": data,
        "vqvae": {"step": vq["step"], "params": _params(vq["model"]),
                  "last_recon_loss": vq["history"][-1].get("recon_loss")},
        "policy": {"step": pol["step"], "params": _params(pol["model"]),
                   "last_loss": pol["history"][-1].get("loss")},
        "routes": routes,
    }


if __name__ == "__main__":
    print(json.dumps(summarize(Path(sys.argv[1])), indent=1))
