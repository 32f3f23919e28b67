"""What a main-job run reports in words: the per-method summary and the stage lines of
``report.md`` (data ratio, VQ-VAE recalls, train/val loss, chosen checkpoint), so a
reader can see why a policy drives as it does. Split from ``stages.py``, which runs the stages.
"""

from __future__ import annotations

import math
from typing import Any

from omegaconf import DictConfig

from semi_torchrl.data.dart import Perturbation
from semi_torchrl.evaluation.driving_score import INFRACTIONS, score_routes
from semi_torchrl.evaluation.rollout import reference_results
from semi_torchrl.utils.config import to_plain

__all__ = ["summarize", "notes", "print_results", "evaluated_name"]


def summarize(results: list) -> dict[str, dict[str, float]]:
    """Per method: mean timesteps / driving score / completion / distance / collision rate over
    its finished routes and its infraction totals (completion against the expert's rows)."""
    out: dict[str, dict[str, float]] = {}
    results = score_routes(results, reference_results(results))
    for method in dict.fromkeys(r.method for r in results):
        ok = [r for r in results if r.method == method and not r.failed]

        def mean(xs: list[float]) -> float:
            xs = [x for x in xs if x is not None and math.isfinite(x)]
            return sum(xs) / len(xs) if xs else math.nan

        counts = {k: [int(getattr(r, k)) for r in ok if getattr(r, k) is not None] for k in INFRACTIONS}
        out[method] = {
            "routes": len(ok),
            "failed": sum(r.method == method and r.failed for r in results),
            "timesteps": mean([r.timesteps for r in ok]),
            "driving_score": mean([r.driving_score for r in ok]),
            "route_completion": mean([r.route_completion for r in ok]),
            "distance_m": mean([r.distance_m for r in ok]),
            "collision_rate": mean([r.collision_rate for r in ok]),
            "collided_routes": sum(r.collided for r in ok),
            "avg_speed_kmh": mean([r.avg_speed_kmh for r in ok]),
        } | {k: sum(v) if v else None for k, v in counts.items()}  # infraction totals
        out[method] = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                       for k, v in out[method].items()}
    return out


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1f}"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _ratio(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"1 : {x:.2f}"


def _perturb(cfg: DictConfig) -> str:
    """The recovery perturbations in words (none when ``dataset_dir`` was given or they are off)."""
    if cfg.dataset_dir is not None or not (p := Perturbation.from_config(to_plain(cfg.collect.perturb))).active:
        return ""
    held = f", half of them hold-backs with brake ≥ {p.brake}" if p.brake else ""
    return (f"; recovery perturbations: start chance {p.prob} per frame, {p.steps} frames each, "
            f"throttle +{p.throttle}, steer ±{p.steer}{held}")


def _round_names(res: dict[str, Any]) -> list[str]:
    return sorted((k for k in res if k.startswith("dagger")), key=lambda k: int(k[6:]))


def evaluated_name(res: dict[str, Any]) -> str:
    """The stage whose policy is evaluated: the ``select`` stage's choice, else the last DAgger
    round, else ``policy`` (the one rule; ``stages.final_policy`` returns that stage's result)."""
    rounds = _round_names(res)
    return res["select"]["chosen"] if "select" in res else (rounds[-1] if rounds else "policy")


def _stage_summary(cfg: DictConfig, res: dict[str, Any]) -> list[str]:
    """One line per stage: what the data, the VQ-VAE and the policy were, so a reader can see
    why the policy drives as it does."""
    c, p = res["collect"], res["policy"]
    lines = [f"- **Data**: `{c['dataset_dir']}`: {c['frames']} frames, {c['episodes']} episodes "
             f"(DART noise {cfg.collect.noise}{_perturb(cfg)}); {p['split']['val_episodes']} held out for "
             "validation."]
    u = p.get("undersample")
    if u:
        lines.append(f"- **Undersampling** (rare = braking or steering): rare : abundant "
                     f"{_ratio(u['abundant_per_rare_before'])} before, {_ratio(u['abundant_per_rare_after'])} "
                     f"after (target {_ratio(u['target'])}); {u['kept']} of {u['candidates']} training "
                     "frames kept as sequence ends.")
        if u.get("abundant_per_brake_after") is not None:
            lines[-1] += (f" Braking : cruising {_ratio(u['abundant_per_brake_before'])} before, "
                          f"{_ratio(u['abundant_per_brake_after'])} after (target "
                          f"{_ratio(u.get('brake_target'))}; {u['unique_kept']} distinct end frames).")
        if p.get("standstill_brake", "keep") != "keep":
            lines[-1] += " Brake labels at a standstill released to 0 (data/labels.py)."
        if p.get("pedal_horizon", 1) != 1:
            lines[-1] += (f" Throttle and brake labels averaged over the next {p['pedal_horizon']} "
                          "frames (data/labels.py).")
    v = res.get("vqvae") or {}
    met = v.get("metrics") or {}
    if met:
        # 4 decimals: the recall target is 0.9, and a route recall of 0.8996 printed as 0.900 read as met
        rec = ", ".join(f"{k} {x:.4f}" for k, x in met.get("recall", {}).items())
        sem = met.get("semantics") or {}
        prec = ", ".join(f"{k} {x:.3f}" for k, x in met.get("precision", {}).items())
        lines.append(f"- **VQ-VAE** ({v.get('steps')} steps): held-out pixel recall per class: {rec}; "
                     + (f"precision: {prec}; " if prec else "") +
                     f"val perplexity {met.get('val_perplexity', float('nan')):.1f}.")
        if sem:
            lines.append(f"- **Code semantics** (held-out frames): {_pct(sem.get('specificity'))} of the "
                         f"vehicle cells carry a vehicle-specific code ({sem.get('codes_specific')} such "
                         f"codes); a semantic mask at p = {sem.get('mask_prob')} hides a given vehicle "
                         f"{_pct(sem.get('removal_semantic'))} of the time (cell dropout at the same rate: "
                         f"{_pct(sem.get('removal_dropout'))}).")
    elif v.get("reused"):
        lines.append(f"- **VQ-VAE**: reused `{v['checkpoint']}` (its `metrics.json` has the recalls).")
    rounds = _round_names(res)
    evaluated = evaluated_name(res)
    val, ch = p.get("val") or {}, p.get("chosen") or {}
    tr = p.get("last_train_loss")
    lines.append(
        f"- **Policy** ({p['steps']} steps): last train loss {tr:.4f} (masked when the method masks)"
        + (f"; held-out loss best {val['best_val_loss']:.4f}, last {val['last_val_loss']:.4f}" if val else "")
        + (f"; {'evaluated' if evaluated == 'policy' else 'chosen'} checkpoint: step {ch['step']}"
           + (f" (lowest held-out loss {ch['val_loss']:.4f})" if ch.get("val_loss") is not None else " (last)")
           if ch else "") + ".")
    for name in rounds:
        d, dv = res[name], res[name].get("val") or {}
        info = d["dagger"]
        lines.append(
            f"- **DAgger round {info['round']}**: the previous policy drove {info['policy_frames']} frames "
            f"({info['policy_episodes']} collection-seed episodes, {info['policy_crashed']} ended by a "
            f"collision), labelled by the expert; the next policy trained on {info['frames']} frames"
            + (f"; held-out loss best {dv['best_val_loss']:.4f}" if dv else "")
            + (f"; evaluated checkpoint: step {d['chosen']['step']}" if name == evaluated else "") + ".")
    for name in (k for k in res if k.startswith("retrain_seed")):  # dagger.select_seeds
        d, dv = res[name], res[name].get("val") or {}
        lines.append(
            f"- **Retrained** (`dagger.select_seeds`): round {d['retrain']['round']}'s data again with training "
            f"seed {d['retrain']['seed']}" + (f"; held-out loss best {dv['best_val_loss']:.4f}" if dv else "")
            + (f"; evaluated checkpoint: step {d['chosen']['step']}" if name == evaluated else "") + ".")
    if "select" in res:
        sel = res["select"]
        recs = "; ".join(f"{'BC' if n == 'policy' else n} {_fmt(r['driving_score'])} ({r['collided_routes']}/"
                         f"{r['routes']} collided, {_fmt(r['avg_speed_kmh'])} km/h)"
                         for n, r in sel["candidates"].items())
        lines.append(f"- **Selection** (`dagger.select=drive`): driving score on {sel['routes']} validation "
                     f"route{'s' if sel['routes'] != 1 else ''} per training town (collection seed {sel['seed']}, not evaluation routes; "
                     f"expert {_fmt(sel['expert']['driving_score'])}): {recs}. Evaluated: "
                     f"**{'BC' if evaluated == 'policy' else evaluated}**.")
    return lines


def notes(cfg: DictConfig, res: dict[str, Any]) -> str:
    s = res["evaluate"]["summary"]
    lines = [f"Run `{cfg.out_dir}` (method `{cfg.method}`, n_s {cfg.n_s}, seed {cfg.seed}).", ""]
    lines += _stage_summary(cfg, res)
    lines += ["", "Average timesteps (frames before the first collision; mean over routes). A policy "
              "that brakes to a halt also scores high here (the `stop` row), so read it with the "
              "driving score, route completion and speed:", ""]
    lines += [f"- {m}: {v['timesteps']:.1f} (driving score {_fmt(v.get('driving_score'))}, "
              f"completion {_fmt(v.get('route_completion'))} %, distance "
              f"{_fmt(v.get('distance_m'))} m, speed {_fmt(v['avg_speed_kmh'])} km/h, "
              f"{v['collided_routes']}/{v['routes']} routes collided, {v['failed']} failed)"
              for m, v in s.items() if v["timesteps"] is not None]
    return "\n".join(lines)


def print_results(res: dict[str, Any]) -> None:
    """One ``[result]`` line per evaluated row, then the report's path."""
    for m, v in res["evaluate"]["summary"].items():
        ts, ds, comp, kmh = (_fmt(v.get(k)) for k in ("timesteps", "driving_score",
                                                      "route_completion", "avg_speed_kmh"))
        print(f"[result] {m}: average timesteps {ts}, driving score {ds}, completion {comp} %, "
              f"speed {kmh} km/h")
    print(f"\nReport: {res['report']['markdown']}")
