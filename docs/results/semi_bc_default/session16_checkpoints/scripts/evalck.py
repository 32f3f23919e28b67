"""Diagnostic: drive given policy checkpoints (best or last weights) on central eval routes and
validation routes (seed 2000), expert beside; print DS, collided routes, speed."""

import json
import sys
from pathlib import Path

import torch

from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.pipeline.select import validation_route_seeds
from semi_torchrl.pipeline.summary import summarize
from semi_torchrl.trainers import load_policy, load_vqvae

if __name__ == "__main__":
    torch.set_num_threads(1)
    vq = load_vqvae(sys.argv[1])
    out = Path(sys.argv[2])
    which = sys.argv[3]
    cks = sys.argv[4:]
    kws = {"central": {}, "val2000": {"route_seeds": validation_route_seeds(2000, 10)}}
    common = dict(towns=["central"], num_routes=10, max_steps=300, env_options={"bev_size": 64})
    ex = {n: evaluate_policy(None, method="expert", **common, **kw) for n, kw in kws.items()}
    rows = json.loads(out.read_text()) if out.exists() else {}
    for ck in cks:
        pol = load_policy(ck, "semi", which=which)
        r = {}
        for n, kw in kws.items():
            rr = evaluate_policy(
                pol,
                method="semi",
                vqvae=vq,
                **common,
                **kw,
                parallel=bool(int(__import__("os").environ.get("PAR", "0"))),
            )
            sm = summarize(rr + ex[n])["semi"]
            r[n] = {k: sm[k] for k in ("driving_score", "collided_routes", "avg_speed_kmh")}
        rows[f"{ck}:{which}"] = r
        print(ck, which, r, flush=True)
        out.write_text(json.dumps(rows, indent=1))
