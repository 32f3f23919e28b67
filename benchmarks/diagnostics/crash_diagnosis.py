"""How does a policy crash? Each crash's geometry, and what the expert beside it was doing.

Why: a collision rate says how often a policy crashes, not how; the main job's policies were
found to run into slower cars ahead (``benchmarks/results/crash_diagnosis.md``), which points
at what their data lacks. The policy drives evaluation routes in closed loop, with the
privileged expert running beside it on the same observations (it never acts). At each vehicle collision the
nearest other car is placed in the ego's frame and the crash is classed:

- ``rear-end``: the car ahead (> 2 m forward, < 2.2 m to the side), heading within 35°;
- ``from behind``: the same, behind the ego;
- ``crossing``: headings more than 35° apart (oncoming cars in a turn, crossing traffic);
- ``side-swipe``: the rest (side by side, same heading).

Beside the class: the ego's and the other car's speed, the expert's reason to brake
(``ExpertDriver.last_reason``) and its largest brake over the last 2 s, and the policy's. A
policy that crashes where the expert beside it brakes hard is in a state the expert's data
never shows (covariate shift); one that crashes where the expert does not brake drove into
it some other way.

    python benchmarks/diagnostics/crash_diagnosis.py checkpoint=RUN/policy/policy_semi.pt vqvae=RUN/vqvae/vqvae.pt
    python benchmarks/diagnostics/crash_diagnosis.py checkpoint=... towns=[central,grid] routes=10
    python benchmarks/diagnostics/crash_diagnosis.py checkpoint=... method=sw +env_options.confounded=true
    python benchmarks/diagnostics/crash_diagnosis.py --help     # every key, its default and meaning

Writes ``<out>/<name>.json`` (every route's outcome, each crash's geometry) and ``<name>.md``
(default ``benchmarks/results/crash_diagnosis.*``). Keys: ``CrashDiagnosisConfig`` below; its
preset ``benchmarks/configs/crash_diagnosis/``.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp  # noqa: E402

from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.rollout import make_eval_env, prepare_policy  # noqa: E402
from semi_torchrl.trainers import load_policy, load_policy_vqvae, load_vqvae  # noqa: E402
from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402

BENCHMARKS = Path(__file__).resolve().parents[1]
RESULTS = BENCHMARKS / "results"
CONFIGS = BENCHMARKS / "configs"
CLASSES = ("rear-end", "from behind", "crossing", "side-swipe")
LOOKBACK = 10  # frames (2 s at 5 Hz) over which the expert's and the policy's brakes are read


@dataclass
class CrashDiagnosisConfig:
    checkpoint: str = "???"  # policy_<method>.pt (required)
    vqvae: str | None = None  # the policy's VQ-VAE (a fine-tuning method's own is used when stored)
    method: str = "semi"
    towns: list[str] = field(default_factory=lambda: ["central", "grid"])
    routes: int = 10  # the first evaluation routes of each town (the main job's tests)
    max_steps: int = 300  # the main job's test cap
    # more make_env options, e.g. {confounded: true} for a policy of table2's confounded suite
    env_options: dict[str, Any] = field(default_factory=dict)
    out: str | None = None  # results folder (null: benchmarks/results)
    name: str = "crash_diagnosis"  # the results files' name


def classify(forward: float, lateral: float, heading_diff_deg: float) -> str:
    """The crash class of the other car at (forward, lateral) metres in the ego frame."""
    if heading_diff_deg > 35.0:
        return "crossing"
    if abs(lateral) < 2.2 and forward > 2.0:
        return "rear-end"
    if abs(lateral) < 2.2 and forward < -2.0:
        return "from behind"
    return "side-swipe"


def _partner(env: Any) -> dict:
    """The nearest other car in the ego's frame (metres, degrees, m/s)."""
    ego = env.ego
    others = [v for v in env.sim.road.vehicles if v is not ego]
    car = min(others, key=lambda v: float(np.hypot(*(v.position - ego.position))))
    rel, d = car.position - ego.position, ego.direction
    diff = abs((car.heading - ego.heading + np.pi) % (2 * np.pi) - np.pi) * 180 / np.pi
    return {"forward": float(rel @ d), "lateral": float(rel @ np.array([-d[1], d[0]])),
            "heading_diff_deg": float(diff), "ego_speed": float(ego.speed), "other_speed": float(car.speed)}


def drive(policy: Any, method: str, vqvae: Any, town: str, route_seed: int, max_steps: int,
          **env_options: Any) -> dict:
    """One closed-loop route with the expert beside the policy; the outcome and, at a crash,
    its geometry and the last 2 s of both drivers' brakes."""
    env = make_eval_env(town, int(route_seed), method=method, vqvae=vqvae, max_steps=max_steps, expert=True,
                        **env_options)
    actor, driver = prepare_policy(policy, method, env), env.expert  # forwarded to the DrivingEnv
    td, hist = env.reset(), []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            expert_brake = float(td["expert_action"][1])
            td = actor(td)
            hist.append((driver.last_reason, expert_brake, float(td["action"][1])))
            td = env.step(td)
            if td["next", "done"].item():
                break
            td = step_mdp(td)
    nxt = td["next"]
    row = {"town": town, "route_seed": int(route_seed), "frames": len(hist),
           "outcome": next((k for k in ("crashed", "offroad", "blocked") if bool(nxt[k])), "survived")}
    if row["outcome"] == "crashed":
        p = _partner(env)  # TorchRL forwards `ego` and `sim` to the wrapped DrivingEnv
        last = hist[-LOOKBACK:]
        row |= p | {"class": classify(p["forward"], p["lateral"], p["heading_diff_deg"]),
                    "expert_reason": Counter(h[0] for h in last).most_common(1)[0][0],
                    "expert_max_brake": max(h[1] for h in last), "policy_max_brake": max(h[2] for h in last)}
    env.close()
    return row


def main(argv: Sequence[str]) -> dict:
    """Drive every route of the config, write the results files; ``{"summary", "rows"}``."""
    cfg = compose_config(CONFIGS, "crash_diagnosis", argv, schema=CrashDiagnosisConfig)
    if OmegaConf.is_missing(cfg, "checkpoint"):
        raise ConfigError("checkpoint is required: add checkpoint=RUN/policy/policy_<method>.pt")
    a: CrashDiagnosisConfig = OmegaConf.to_object(cfg)
    if a.routes < 1 or a.max_steps < 1:
        raise ConfigError(f"routes and max_steps must be >= 1, got {a.routes} and {a.max_steps}")
    torch.set_num_threads(1)
    policy = load_policy(a.checkpoint, a.method)
    vq = load_policy_vqvae(a.checkpoint) or (load_vqvae(a.vqvae) if a.vqvae else None)
    rows = [drive(policy, a.method, vq, town, rs, a.max_steps, **a.env_options)
            for town in a.towns for rs in eval_route_seeds(town, a.routes)]
    crashes = [r for r in rows if r["outcome"] == "crashed"]
    summary = {"routes": len(rows), "outcomes": dict(Counter(r["outcome"] for r in rows)),
               "classes": {c: sum(r["class"] == c for r in crashes) for c in CLASSES},
               "expert_braked_hard": sum(r["expert_max_brake"] >= 0.3 for r in crashes),
               "policy_braked_hard": sum(r["policy_max_brake"] >= 0.3 for r in crashes)}
    meta = run_meta("benchmarks/diagnostics/crash_diagnosis.py", config=OmegaConf.to_container(cfg))
    n = len(crashes)
    lines = [f"# {a.name}", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}", "",
             f"Policy `{a.checkpoint}` ({a.method}) on {a.routes} evaluation routes of {', '.join(a.towns)}, ≤ "
             f"{a.max_steps} frames, the expert beside it. Outcomes: "
             + ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items()) + ".", "",
             "| crash class | crashes |", "|---|---|"]
    lines += [f"| {c} | {summary['classes'][c]} |" for c in CLASSES]
    lines += ["", f"In the last 2 s before the {n} crashes the expert beside the policy braked ≥ 0.3 in "
              f"{summary['expert_braked_hard']}, the policy in {summary['policy_braked_hard']}.", "",
              "| town | route seed | frame | class | forward / lateral m | heading diff ° | ego / other m/s | "
              "expert's reason | expert / policy max brake |", "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['town']} | {r['route_seed']} | {r['frames']} | {r['class']} | {r['forward']:.1f} / "
              f"{r['lateral']:.1f} | {r['heading_diff_deg']:.0f} | {r['ego_speed']:.1f} / {r['other_speed']:.1f} | "
              f"{r['expert_reason']} | {r['expert_max_brake']:.2f} / {r['policy_max_brake']:.2f} |" for r in crashes]
    write_results(a.out or RESULTS, a.name, {"meta": meta, "summary": summary, "rows": rows}, lines)
    print("\n".join(lines[:14]))
    return {"summary": summary, "rows": rows}


if __name__ == "__main__":
    run_recipe(main)
