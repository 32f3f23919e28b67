# ruff: noqa
# Session-15 diagnostic, kept as run (evidence for DESIGN.md session 15; not part of the package).
"""Diagnostic: a policy's pedals on held-out frames by the expert's regime (open loop, latents cache)."""
import sys, json
from pathlib import Path
import torch
from semi_torchrl.data.storage import load_dataset
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.splits import split_episodes
from semi_torchrl.pipeline.training import make_sampler
from semi_torchrl.trainers import load_policy
from semi_torchrl.trainers.latents import encode_cached
torch.set_num_threads(1)
ds_dir, lat, ck, vq = sys.argv[1:5]
rb, info = load_dataset(ds_dir); f = frames_view(rb)
split = split_episodes(f, 0.1)
src = encode_cached(ds_dir, vq, lat)
rows = split.val_rows[::3]
s = make_sampler(src, "semi", 4, rows)
b = s.gather(rows)
pol = load_policy(ck, "semi").with_latent_key("latent")
with torch.no_grad():
    out = pol(b.clone())["action"]
a = b.get("action"); sp = b.get("speed").reshape(-1)
mov = sp > 1.0
for name, m in (("moving, expert brake=0", mov & (a[:, 1] == 0)), ("moving, expert brake>0.3", mov & (a[:, 1] > 0.3)), ("standstill", ~mov)):
    n = int(m.sum())
    print(f"{name:28s} n={n:5d} expert thr {a[m,0].mean():.3f} brk {a[m,1].mean():.3f} | policy thr {out[m,0].mean():.3f} brk {out[m,1].mean():.3f} | net cmd exp {(4*a[m,0]-8*a[m,1]).mean():+.3f} pol {(4*out[m,0]-8*out[m,1]).mean():+.3f}")
m = mov & (a[:, 1] == 0)
q = torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9])
print("policy brake quantiles on cruise frames", out[m, 1].quantile(q).numpy().round(3), "throttle", out[m, 0].quantile(q).numpy().round(3), "expert thr", a[m, 0].quantile(q).numpy().round(3))
