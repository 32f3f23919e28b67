# ruff: noqa
# Session-15 diagnostic, kept as run (evidence for DESIGN.md session 15; not part of the package).
"""Diagnostic (session 15): how much does the BC training seed alone move a round's closed-loop
score? Retrain one finished round's policy (same dataset, same cached latents, same config) with
other training seeds; drive each on the 10 central evaluation routes and on 10 validation routes."""
import json, sys, time
from pathlib import Path
import torch
from omegaconf import OmegaConf
from semi_torchrl.pipeline.training import run_train_policy
from semi_torchrl.trainers import load_policy, load_vqvae
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.pipeline.select import validation_route_seeds
from semi_torchrl.pipeline.summary import summarize

if __name__ == "__main__":
    run, stage, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    seeds = [int(s) for s in sys.argv[4].split(",")]
    torch.set_num_threads(2)
    cfg = OmegaConf.merge(OmegaConf.load(run / "config.yaml"), OmegaConf.from_dotlist(sys.argv[6:]))
    ds_dir = run / "dataset" if stage == "policy" else run / stage / "dataset"
    lat = Path(sys.argv[5])
    if stage == "policy":
        lat = next(p for p in [run / "policy" / "latents", run / "encode" / "latents", run / "latents"] if p.exists())
    vq = run / "vqvae" / "vqvae.pt"
    vqvae = load_vqvae(vq)
    rows = {}
    for s in seeds:
        d = out / f"seed{s}"
        t = time.time()
        r = run_train_policy(ds_dir, d, cfg.policy, method="semi", n_s=4, seed=s, vqvae_path=vq,
                             val_fraction=float(cfg.data.val_fraction),
                             undersample=OmegaConf.to_container(cfg.data.undersample), latents_dir=lat,
                             logger="none", progress=False)
        tt = time.time() - t
        pol = load_policy(r["checkpoint"], "semi")
        torch.set_num_threads(1)
        res = {}
        for name, kw in (("central", {}), ("val2000", {"route_seeds": validation_route_seeds(2000, 10)})):
            rr = evaluate_policy(pol, method="semi", towns=["central"], num_routes=10, max_steps=300,
                                 vqvae=vqvae, env_options={"bev_size": 64}, parallel=True, num_workers=2,
                                 seeds=(s,), **kw)
            ex = evaluate_policy(None, method="expert", towns=["central"], num_routes=10, max_steps=300,
                                 env_options={"bev_size": 64}, **kw)
            sm = summarize(rr + ex)["semi"]
            res[name] = {k: sm[k] for k in ("driving_score", "collided_routes", "avg_speed_kmh") if k in sm}
        torch.set_num_threads(2)
        rows[s] = {"chosen": r["chosen"], "train_s": round(tt), **res}
        print(s, rows[s], flush=True)
        (out / "seedvar.json").write_text(json.dumps(rows, indent=1))
