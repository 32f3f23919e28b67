# ruff: noqa
# Session-15 diagnostic, kept as run (evidence for DESIGN.md session 15; not part of the package).
"""Diagnostic: the mean action of K policies (same data, different training seeds) driving."""
import json, os, sys
from pathlib import Path
import torch
from torch import nn
from semi_torchrl.modules.policy import _KeyedPolicy
from semi_torchrl.trainers import load_policy, load_vqvae
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.pipeline.select import validation_route_seeds
from semi_torchrl.pipeline.summary import summarize

class MeanNet(nn.Module):
    def __init__(self, nets):
        super().__init__(); self.nets = nn.ModuleList(nets); self.in_shape = nets[0].in_shape; self.tail = nets[0].tail; self.aux = None
    def forward(self, latent, speed):
        return torch.stack([n(latent, speed) for n in self.nets]).mean(0)

if __name__ == "__main__":
    torch.set_num_threads(1)
    vq = load_vqvae(sys.argv[1]); out = Path(sys.argv[2]); which = sys.argv[3]; cks = sys.argv[4:]
    pols = [load_policy(c, "semi", which=which) for c in cks]
    p0 = pols[0]
    ens = _KeyedPolicy(MeanNet([p.module for p in pols]), "masked_latent", p0.speed_key, p0.action_key)
    kws = {"central": {}, "val2000": {"route_seeds": validation_route_seeds(2000, 10)}}
    common = dict(towns=["central"], num_routes=10, max_steps=300, env_options={"bev_size": 64})
    r = {}
    for n, kw in kws.items():
        ex = evaluate_policy(None, method="expert", **common, **kw)
        rr = evaluate_policy(ens, method="semi", vqvae=vq, **common, **kw, parallel=True)
        sm = summarize(rr + ex)["semi"]
        r[n] = {k: sm[k] for k in ("driving_score", "collided_routes", "avg_speed_kmh")}
        print(n, r[n], flush=True)
    out.write_text(json.dumps({"checkpoints": cks, "which": which, **r}, indent=1))
