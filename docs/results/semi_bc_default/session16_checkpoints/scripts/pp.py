import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, "/tmp/s16")
from ppmod import PPHeads

from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.pipeline.select import validation_route_seeds
from semi_torchrl.pipeline.summary import summarize
from semi_torchrl.trainers import load_policy, load_vqvae

if __name__ == "__main__":
    torch.set_num_threads(1)
    vq = load_vqvae(sys.argv[1])
    out = Path(sys.argv[2])
    modes = sys.argv[3].split(",")
    which = sys.argv[4]
    cks = sys.argv[5:]
    kws = {"central": {}, "val2000": {"route_seeds": validation_route_seeds(2000, 10)}}
    common = dict(towns=["central"], num_routes=10, max_steps=300, env_options={"bev_size": 64})
    ex = {n: evaluate_policy(None, method="expert", **common, **kw) for n, kw in kws.items()}
    rows = json.loads(out.read_text()) if out.exists() else {}
    for ck in cks:
        for mode in modes:
            pol = load_policy(ck, "semi", which=which)
            net = pol.module if hasattr(pol, "module") else pol
            tail = [
                m
                for m in pol.modules()
                if hasattr(m, "heads") and m.__class__.__name__ == "_SpeedHeads"
            ][0]
            if mode != "none":
                tail.heads = PPHeads(tail.heads, mode)
            r = {}
            for n, kw in kws.items():
                rr = evaluate_policy(pol, method="semi", vqvae=vq, **common, **kw, parallel=True)
                sm = summarize(rr + ex[n])["semi"]
                r[n] = {k: sm[k] for k in ("driving_score", "collided_routes", "avg_speed_kmh")}
            rows[f"{ck}:{which}:{mode}"] = r
            print(ck, which, mode, r, flush=True)
            out.write_text(json.dumps(rows, indent=1))
