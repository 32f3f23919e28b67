"""Why does a policy crash? Its pedals beside the expert's, by the expert's reason to brake.

Session 7's diagnosis of issue #10 as a command (DESIGN.md, "the policies never brake while
moving"). The expert drives (with the collection recipe's DART noise, so the states are the
data's kind of states) on evaluation routes of a town that no test of the main job uses; the
policy runs beside it on the same observations, open loop, and never acts. Every frame is
classed by what bound the expert's command (``ExpertDriver.last_reason``: the free road, the
leader in its path, a conflict to yield to), by moving (> 1 m/s) or standing still, and by the
expert's brake. A policy that fits its data brakes where the expert brakes in every class; the
main job's SEMI policy brakes only at a standstill.

The expert's own braking is summarised too: how long its hard-brake bursts last while moving
(a one-frame spike is a label no net can predict from the frame).

    python benchmarks/brake_diagnosis.py checkpoint=RUN/policy/policy_semi.pt vqvae=RUN/vqvae/vqvae.pt
    python benchmarks/brake_diagnosis.py checkpoint=null routes=2      # the expert's braking only
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402
from semi_torchrl.envs.action import ACCEL_MAX, BRAKE_MAX  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.rollout import expert_step, make_eval_env, prepare_policy  # noqa: E402
from semi_torchrl.trainers import load_policy, load_policy_vqvae, load_vqvae  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
BINS = ((0.0, 0.05), (0.05, 0.3), (0.3, 0.7), (0.7, 1.01))
MOVING = 1.0  # m/s


@dataclass
class BrakeDiagnosisConfig:
    checkpoint: str | None = None  # policy_<method>.pt (null: the expert's braking only)
    vqvae: str | None = None  # the policy's VQ-VAE (a fine-tuning method's own is used when stored)
    method: str = "semi"
    town: str = "central"
    routes: int = 4  # evaluation routes past the first `skip` (those no main-job test drives)
    skip: int = 10  # the main job evaluates the first 10 routes of each town
    max_steps: int = 500
    noise: float = 0.1  # DART std on the expert's executed action (the collection recipe's)
    seed: int = 0  # noise seed
    # The labels' learnability: an MLP on the expert's own privileged inputs (speed, leader gap
    # and speed, yield gap, curve speed, limit), fitted on these many collection episodes
    # (the last quarter held out); 0: skip
    privileged_episodes: int = 24
    out: str | None = None  # results folder (null: benchmarks/results)


def _bursts(brake: np.ndarray, speed: np.ndarray, route: np.ndarray) -> dict:
    """Runs of consecutive moving frames with expert brake ≥ 0.3."""
    runs, cur, onsets, hard = [], 0, 0, 0
    for k in range(len(brake)):
        on = brake[k] >= 0.3 and speed[k] > MOVING
        if on:
            hard += 1
            if k > 0 and route[k - 1] == route[k] and brake[k - 1] < 0.05:
                onsets += 1
        if on and (cur == 0 or route[k - 1] == route[k]):
            cur += 1
        elif cur:
            runs.append(cur)
            cur = int(on)
    if cur:
        runs.append(cur)
    r = np.asarray(runs)
    return {"hard_moving_frames": hard, "bursts": len(runs), "mean_burst_frames": float(r.mean()) if len(r) else None,
            "single_frame_share": float((r == 1).mean()) if len(r) else None,
            "from_no_brake_share": onsets / hard if hard else None}


def privileged_fit(town: str, episodes: int, max_steps: int, noise: float, seed: int) -> dict:
    """Can the expert's pedals be predicted from its own state? MLP (64, 64), 4000 Adam steps."""
    from semi_torchrl.envs.driving_env import DrivingEnv

    rng = np.random.default_rng(seed)
    X, Y, ep_of = [], [], []
    for ep in range(episodes):
        env = DrivingEnv(town, expert=True, max_steps=max_steps, bev_size=16)
        obs, _ = env.reset(seed=9000 + ep)  # collection-style seeds, none an evaluation route
        for _ in range(max_steps):
            X.append(obs["expert_state"].copy())
            Y.append(obs["expert_action"][:2].copy())
            ep_of.append(ep)
            act = np.clip(obs["expert_action"] + rng.normal(0.0, noise, 3), [0, 0, -1], [1, 1, 1])
            obs, _, term, trunc, _ = env.step(act.astype(np.float32))
            if term or trunc:
                break
    X, Y = torch.tensor(np.asarray(X), dtype=torch.float32), torch.tensor(np.asarray(Y))
    ep_of = torch.tensor(ep_of)
    train = ep_of < max(1, int(0.75 * episodes))
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 2), torch.nn.Sigmoid())
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    xt, yt = X[train], Y[train]
    for _ in range(4000):
        i = torch.randint(len(xt), (64,))
        loss = ((net(xt[i]) - yt[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = {"frames": len(X), "train_frames": int(train.sum())}
    with torch.no_grad():
        for name, m in (("train", train), ("held_out", ~train)):
            p, e, v = net(X[m]), Y[m], X[m][:, 0] * 14
            hard = (e[:, 1] >= 0.3) & (v > MOVING)
            out[name] = {"hard_moving_frames": int(hard.sum()),
                         "expert_brake": float(e[hard, 1].mean()) if hard.any() else None,
                         "predicted_brake": float(p[hard, 1].mean()) if hard.any() else None,
                         "predicted_throttle": float(p[hard, 0].mean()) if hard.any() else None,
                         "mse_throttle_brake": [float(x) for x in ((p - e) ** 2).mean(0)]}
    return out


def main(argv: Sequence[str]) -> dict:
    cfg = compose_config(CONFIGS, "brake_diagnosis", argv, schema=BrakeDiagnosisConfig)
    a: BrakeDiagnosisConfig = OmegaConf.to_object(cfg)
    if a.routes < 1 or a.max_steps < 1:
        raise ValueError(f"routes and max_steps must be >= 1, got {a.routes} and {a.max_steps}")
    torch.set_num_threads(1)
    policy = vq = None
    if a.checkpoint:
        policy = load_policy(a.checkpoint, a.method)
        vq = load_policy_vqvae(a.checkpoint) or (load_vqvae(a.vqvae) if a.vqvae else None)
    seeds = eval_route_seeds(a.town, a.skip + a.routes)[a.skip:]
    rng = np.random.default_rng(a.seed)
    rec: dict[str, list] = {k: [] for k in ("reason", "speed", "expert", "policy", "route")}
    for i, rs in enumerate(seeds):
        env = make_eval_env(a.town, int(rs), method=a.method if policy else "expert", vqvae=vq,
                            max_steps=a.max_steps, expert=True)
        actor = prepare_policy(policy, a.method, env) if policy else None
        driver = env.expert  # TorchRL envs forward unknown attributes to the wrapped DrivingEnv
        td = env.reset()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(a.max_steps):
                expert = td["expert_action"].numpy().copy()
                rec["reason"].append(driver.last_reason)
                rec["speed"].append(float(td["speed"]))
                rec["expert"].append(expert)
                rec["route"].append(i)
                if actor is not None:
                    td = actor(td)
                    rec["policy"].append(td["action"].numpy().copy())
                td = expert_step(td, env, rng, a.noise)
                if td is None:
                    break
        env.close()
    reason, speed = np.asarray(rec["reason"]), np.asarray(rec["speed"])
    E = np.asarray(rec["expert"])
    P = np.asarray(rec["policy"]) if rec["policy"] else None
    rows = []
    for why in ("leader", "yield", "free"):
        for state, m0 in (("moving", speed > MOVING), ("standstill", speed <= MOVING)):
            for lo, hi in BINS:
                m = m0 & (reason == why) & (E[:, 1] >= lo) & (E[:, 1] < hi)
                if m.sum():
                    row = {"reason": why, "state": state, "expert_brake": [lo, min(hi, 1.0)], "frames": int(m.sum()),
                           "expert_throttle": float(E[m, 0].mean()), "expert_brake_mean": float(E[m, 1].mean())}
                    if P is not None:
                        row |= {"policy_throttle": float(P[m, 0].mean()), "policy_brake": float(P[m, 1].mean())}
                    rows.append(row)
    command = lambda x: ACCEL_MAX * x[:, 0] - BRAKE_MAX * x[:, 1]  # noqa: E731  pedals -> m/s²
    dec = (speed > MOVING) & (command(E) < -1.0)
    summary = {"frames": len(speed), "decelerating_moving_frames": int(dec.sum()),
               "expert_command_ms2": float(command(E)[dec].mean()) if dec.any() else None,
               "policy_command_ms2": float(command(P)[dec].mean()) if P is not None and dec.any() else None,
               "expert_bursts": _bursts(E[:, 1], speed, np.asarray(rec["route"]))}
    if a.privileged_episodes > 0:
        summary["privileged_fit"] = privileged_fit(a.town, a.privileged_episodes, a.max_steps, a.noise, a.seed)
    meta = run_meta("benchmarks/brake_diagnosis.py", config=OmegaConf.to_container(cfg),
                    route_seeds=[int(s) for s in seeds])
    f = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    b = summary["expert_bursts"]
    lines = ["# brake_diagnosis", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}", "",
             f"Town {a.town}, {a.routes} evaluation routes past the first {a.skip}, ≤ {a.max_steps} frames, the expert "
             f"driving with DART noise {a.noise}; the policy (`{a.checkpoint}`) beside it, open loop.", "",
             "| expert's reason | state | expert brake | frames | expert throttle / brake | policy throttle / brake |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        pol = f"{f(r.get('policy_throttle'))} / {f(r.get('policy_brake'))}"
        lines.append(f"| {r['reason']} | {r['state']} | {r['expert_brake'][0]:.2f}–{r['expert_brake'][1]:.2f} | "
                     f"{r['frames']} | {r['expert_throttle']:.2f} / {r['expert_brake_mean']:.2f} | {pol} |")
    lines += ["", f"Moving frames where the expert decelerates (net command < −1 m/s²): "
              f"{summary['decelerating_moving_frames']}; expert {f(summary['expert_command_ms2'])} m/s², policy "
              f"{f(summary['policy_command_ms2'])} m/s².  ",
              f"The expert's hard braking while moving (brake ≥ 0.3): {b['hard_moving_frames']} frames in "
              f"{b['bursts']} bursts, {f(b['mean_burst_frames'])} frames long on average, "
              f"{f(b['single_frame_share'])} of them a single frame; {f(b['from_no_brake_share'])} of those frames "
              "start from no brake at all."]
    pf = summary.get("privileged_fit")
    if pf:
        t, h = pf["train"], pf["held_out"]
        lines += ["", f"Privileged fit (an MLP on the expert's own state, {pf['frames']} frames of "
                  f"{a.privileged_episodes} episodes, the last quarter held out), moving frames with expert brake "
                  f"≥ 0.3: predicted brake {f(t['predicted_brake'])} (train, expert {f(t['expert_brake'])}, "
                  f"n = {t['hard_moving_frames']}) / {f(h['predicted_brake'])} (held out, expert "
                  f"{f(h['expert_brake'])}, n = {h['hard_moving_frames']}); predicted throttle there "
                  f"{f(t['predicted_throttle'])} / {f(h['predicted_throttle'])}. A label the expert's own state "
                  "cannot predict, a BEV policy cannot either."]
    write_results(a.out or RESULTS, "brake_diagnosis", {"meta": meta, "summary": summary, "rows": rows}, lines)
    print("\n".join(lines))
    return {"summary": summary, "rows": rows}


if __name__ == "__main__":
    run_recipe(main)
