"""What ``benchmarks/table2.py`` writes about its runs besides the route tables: the compact
per-method summary of its JSON, and the training summary of its Markdown (why each row drives
as it does: the VQ-VAE's recall and semantics, each policy's chosen checkpoint)."""

from __future__ import annotations

from semi_torchrl.evaluation.metrics import aggregate_all
from semi_torchrl.evaluation.rollout import reference_results

__all__ = ["compact", "training_md"]


def compact(results: list) -> dict:
    """{method: {town|Total: {metric: value}}}: the paper's four survival-weighted as in the
    paper, driving score / route completion / success rate / distance plain means (completion
    against the suite's expert rows), infraction totals and per km, the driving score's sd."""
    out = {}
    for method, towns in aggregate_all(results, reference=reference_results(results)).items():
        out[method] = {t: {k: (None if v != v else v) for k, v in agg.weighted.items()} | {
            "infractions": agg.infractions, "n_tests": agg.n_tests, "n_failed": agg.n_failed}
            | {k: v for k, v in agg.to_dict().items() if k in ("infractions_per_km", "km_driven", "driving_score_std")}
            for t, agg in towns.items()}
    return out


def training_md(suite: str, sm: dict) -> list[str]:
    """Why the rows drive as they do: the suite's VQ-VAE and each policy's chosen checkpoint."""
    md = [f"### Training summary ({suite} suite)", ""]
    per_seed = sm.get("vqvae_per_seed") or {}
    for seed, v in (per_seed.items() if per_seed else [("", sm.get("vqvae") or {})]):
        if not v:
            continue
        fmt = lambda d: ", ".join(f"{k} {x:.3f}" for k, x in (d or {}).items())  # noqa: E731
        sem = v.get("semantics") or {}
        prec = f"precision {fmt(v['precision'])}; " if v.get("precision") else ""
        md += [f"VQ-VAE{f' of seed {seed[1:]}' if seed else ''} (held-out frames): recall {fmt(v.get('recall'))}; {prec}vehicle-specific codes on {sem.get('specificity', float('nan')):.3f} "
               f"of the vehicle cells; a semantic mask hides a vehicle {sem.get('removal_semantic', float('nan')):.3f} "
               f"of the time at p = {sem.get('mask_prob')} (cell dropout {sem.get('removal_dropout', float('nan')):.3f}).", ""]
    md += ["| run | DAgger round (its policy's episodes: crashed / driven) | steps | chosen step | held-out loss | last train loss | rare : abundant before → after |",
           "|---|---|---|---|---|---|---|"]
    for name, p in sm["policies"].items():
        ch, u, dg = p.get("chosen") or {}, p.get("undersample") or {}, p.get("dagger")
        vl = ch.get("val_loss")
        rt = p.get("retrain")  # job.dagger.select_seeds: the last round retrained with another seed
        rnd = (f"{dg['round']} ({dg['policy_crashed']} / {dg['policy_episodes']})" if dg
               else f"{rt['round']}, retrained with seed {rt['seed']}" if rt else "0 (BC)")
        md.append(f"| {name} | {rnd} | {p.get('steps')} | {ch.get('step')} | {'n/a' if vl is None else f'{vl:.4f}'} | "
                  f"{p.get('last_train_loss') or float('nan'):.4f} | 1 : {u.get('abundant_per_rare_before', float('nan')):.2f}"
                  f" → 1 : {u.get('abundant_per_rare_after', float('nan')):.2f} |")
    return md + [""]
