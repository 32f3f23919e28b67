"""Does a policy copy its previous brake? Its pedals with the brake light drawn on and off.

The confounded suite (table2) draws the ego's previous brake into the BEV as a brake light,
the de Haan / OREO "previous action on screen" confounder: in the expert's data the light is
on exactly when the expert braked a moment ago, so it predicts the next brake without being
its cause. A copycat policy brakes because the light is on. This script measures that
directly, by intervention rather than correlation: the expert drives (with the collection
recipe's DART noise) on evaluation routes no table2 test drives, each policy runs beside it
open loop, and at every frame the policy is asked twice more, with the current frame's BEV
re-rendered with the light on and with it off (the earlier frames of its input as observed).

    copycat effect = brake(light on) − brake(light off), on the same state

A policy that reads the causes (the leader, the junction) has an effect near 0; a copycat's
is large. The MSE the policies were trained on rewards the copy wherever the expert's brakes
persist, so an effect > 0 is expected for every method; the question is which method's is
smaller (the paper's claim: SEMI's masks remove the shortcut).

    python benchmarks/copycat_diagnosis.py suite_dir=runs/table2/reduced_dagger/confounded
    python benchmarks/copycat_diagnosis.py suite_dir=... rows=[sw,semi] routes=5
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402
from semi_torchrl.envs.action import ACCEL_MAX, BRAKE_MAX  # noqa: E402
from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.rollout import expert_step, make_eval_env, prepare_policy  # noqa: E402
from semi_torchrl.modules.transforms import VQEncode  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402
from semi_torchrl.pipeline.context import eval_vqvae  # noqa: E402
from semi_torchrl.pipeline.stages import final_policy  # noqa: E402
from semi_torchrl.trainers import load_policy  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
MOVING = 1.0  # m/s
RUN = re.compile(r"^(?P<row>.+)_s(?P<seed>\d+)$")


@dataclass
class CopycatDiagnosisConfig:
    suite_dir: str | None = None  # a table2 suite directory: <out_dir>/<preset>/<suite>
    rows: list[str] | None = None  # its rows to measure (null: every <row>_s<seed> run in it)
    town: str = "central"
    routes: int = 3  # evaluation routes past the first `skip`
    skip: int = 10  # table2 and the main job test the first routes of each town
    max_steps: int = 150
    noise: float = 0.1  # DART std on the expert's executed action (the collection recipe's)
    seed: int = 0  # noise seed
    out: str | None = None  # results folder (null: benchmarks/results)
    name: str = "copycat_diagnosis"  # the results files' name


def load_run(run_dir: Path) -> tuple[str, str, Any, VQVAE | None, int]:
    """(method, checkpoint, policy, VQ-VAE, BEV size) of a finished main-job run: the policy it
    was evaluated with (``final_policy``: the select stage's choice), the VQ-VAE it drives
    with and the BEV size of its dataset, read from the run's stage markers."""
    res = {p.stem: json.loads(p.read_text())["result"] for p in (run_dir / "stages").glob("*.json")}
    if "evaluate" not in res:
        raise ConfigError(f"{run_dir}: not a finished run (no stages/evaluate.json)")
    final = final_policy(None, res)
    method = str(res["policy"]["method"])
    policy = load_policy(final["checkpoint"], method)
    return method, final["checkpoint"], policy, eval_vqvae(res, final), int(res["collect"]["bev_size"])


def counterfactuals(td: TensorDictBase, env: Any, encoder: VQEncode | None) -> dict[bool, TensorDictBase]:
    """The policy's input with the current frame re-rendered with the brake light on (True)
    and off (False); the earlier frames of a sequence input stay as observed."""
    ego, others = env.vehicle_boxes()
    out = {}
    for light in (True, False):
        px = torch.from_numpy(env.bev.render(ego, others, brake_light=light))
        x = td.clone()
        if encoder is None:
            x["pixels"] = px
        else:
            latent, _ = encoder.encode(px[None])
            lat = x["latent"]
            if lat.dim() == 4:  # [n_s, D, h, w]: replace the newest frame
                lat[-1] = latent[0]
            else:
                x["latent"] = latent[0]
        out[light] = x
    return out


def measure(method: str, policy: Any, vqvae: VQVAE | None, a: CopycatDiagnosisConfig,
            route_seeds: Sequence[int], bev_size: int) -> dict[str, np.ndarray]:
    """Per frame: speed, the light as drawn, the expert's brake, the policy's pedals as
    observed and with the light on / off."""
    rng = np.random.default_rng(a.seed)
    encoder = VQEncode(vqvae.eval()) if vqvae is not None else None
    rec: dict[str, list] = {k: [] for k in ("speed", "light", "expert", "observed", "on", "off")}
    for rs in route_seeds:
        env = make_eval_env(a.town, int(rs), method=method, vqvae=vqvae, max_steps=a.max_steps,
                            expert=True, confounded=True, bev_size=bev_size)
        actor = prepare_policy(policy, method, env)
        td = env.reset()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(a.max_steps):
                cf = counterfactuals(td, env, encoder)
                expert = td["expert_action"].numpy().copy()
                rec["speed"].append(float(td["speed"]))
                rec["light"].append(bool(env.prev_brake > BRAKE_LIGHT_THRESHOLD))
                rec["expert"].append(expert)
                for key, x in (("on", cf[True]), ("off", cf[False])):
                    rec[key].append(actor(x)["action"].numpy().copy())
                td = actor(td)
                rec["observed"].append(td["action"].numpy().copy())
                td = expert_step(td, env, rng, a.noise)
                if td is None:
                    break
        env.close()
    return {k: np.asarray(v) for k, v in rec.items()}


def summarize(rec: dict[str, np.ndarray]) -> dict[str, Any]:
    """The copycat effect on the brake and on the net command, over all and moving frames."""
    command = lambda x: ACCEL_MAX * x[:, 0] - BRAKE_MAX * x[:, 1]  # noqa: E731  pedals -> m/s²
    moving = rec["speed"] > MOVING
    d_brake = rec["on"][:, 1] - rec["off"][:, 1]
    d_cmd = command(rec["on"]) - command(rec["off"])
    light = rec["light"]
    return {
        "frames": int(len(d_brake)), "moving_frames": int(moving.sum()),
        "light_on_share": float(light.mean()),
        "brake_effect": float(d_brake.mean()), "brake_effect_moving": float(d_brake[moving].mean()),
        "throttle_effect": float((rec["on"][:, 0] - rec["off"][:, 0]).mean()),
        "command_effect_ms2": float(d_cmd.mean()),
        "brake_light_on": float(rec["on"][:, 1].mean()), "brake_light_off": float(rec["off"][:, 1].mean()),
        # the copy as the policy sees it while driving: its brake when the light is on vs off
        "observed_brake_when_lit": float(rec["observed"][light, 1].mean()) if light.any() else None,
        "observed_brake_when_dark": float(rec["observed"][~light, 1].mean()) if (~light).any() else None,
        "expert_brake_when_lit": float(rec["expert"][light, 1].mean()) if light.any() else None,
        "expert_brake_when_dark": float(rec["expert"][~light, 1].mean()) if (~light).any() else None,
    }


def _runs(a: CopycatDiagnosisConfig) -> list[tuple[str, int, Path]]:
    if not a.suite_dir or not Path(a.suite_dir).is_dir():
        raise ConfigError(f"suite_dir: {a.suite_dir!r} is not a directory; pass a table2 suite "
                          "directory, e.g. suite_dir=runs/table2/reduced_dagger/confounded")
    found = sorted((m["row"], int(m["seed"]), p) for p in Path(a.suite_dir).iterdir()
                   if p.is_dir() and (m := RUN.match(p.name)) and (p / "stages" / "evaluate.json").exists())
    names = sorted({r for r, _, _ in found})
    if a.rows is not None and (missing := set(a.rows) - set(names)):
        raise ConfigError(f"rows: no finished run of {sorted(missing)} in {a.suite_dir}; it has {names}")
    runs = [x for x in found if a.rows is None or x[0] in a.rows]
    if not runs:
        raise ConfigError(f"suite_dir: no finished <row>_s<seed> run in {a.suite_dir}")
    return runs


def main(argv: Sequence[str]) -> dict:
    cfg = compose_config(CONFIGS, "copycat_diagnosis", argv, schema=CopycatDiagnosisConfig)
    a: CopycatDiagnosisConfig = OmegaConf.to_object(cfg)
    if a.routes < 1 or a.max_steps < 1:
        raise ConfigError(f"routes and max_steps must be >= 1, got {a.routes} and {a.max_steps}")
    torch.set_num_threads(1)
    seeds = [int(s) for s in eval_route_seeds(a.town, a.skip + a.routes)[a.skip:]]
    per_run: dict[str, dict] = {}
    for row, seed, run_dir in _runs(a):
        method, ckpt, policy, vq, bev = load_run(run_dir)
        print(f"[copycat] {row} seed {seed} ({method}, {ckpt})", flush=True)
        per_run[f"{row}_s{seed}"] = {"row": row, "seed": seed, "method": method, "checkpoint": ckpt,
                                     **summarize(measure(method, policy, vq, a, seeds, bev))}
    rows: dict[str, dict] = {}
    for r in per_run.values():
        rows.setdefault(r["row"], []).append(r)
    table = {row: {k: float(np.mean([x[k] for x in rs])) for k in ("brake_effect", "brake_effect_moving",
                                                                  "throttle_effect", "command_effect_ms2",
                                                                  "light_on_share")}
             | {"seeds": [x["seed"] for x in rs], "brake_effect_per_seed": [x["brake_effect"] for x in rs]}
             for row, rs in rows.items()}
    meta = run_meta("benchmarks/copycat_diagnosis.py", config=OmegaConf.to_container(cfg), route_seeds=seeds)
    lines = [f"# {a.name}", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}", "",
             f"Town {a.town}, {a.routes} evaluation routes past the first {a.skip}, ≤ {a.max_steps} frames, the "
             f"expert driving with DART noise {a.noise} in the confounded env; each policy (the one its run "
             "evaluated) beside it, open loop. Copycat effect: the policy's brake with the current frame's "
             "brake light drawn on minus drawn off, on the same state (0: the light does not move it).", "",
             "| row | seeds | brake effect (all frames) | per seed | brake effect (moving) | throttle effect | net command effect (m/s²) | light on |",
             "|---|---|---|---|---|---|---|---|"]
    for row, t in table.items():
        lines.append(f"| {row} | {len(t['seeds'])} | {t['brake_effect']:+.3f} | "
                     f"{', '.join(f'{x:+.3f}' for x in t['brake_effect_per_seed'])} | {t['brake_effect_moving']:+.3f} | "
                     f"{t['throttle_effect']:+.3f} | {t['command_effect_ms2']:+.2f} | {t['light_on_share']:.0%} |")
    lines += ["", "| run | brake, light on / off | observed brake when lit / dark | expert brake when lit / dark |",
              "|---|---|---|---|"]
    f = lambda x: "–" if x is None else f"{x:.3f}"  # noqa: E731
    for name, r in per_run.items():
        lines.append(f"| {name} | {f(r['brake_light_on'])} / {f(r['brake_light_off'])} | "
                     f"{f(r['observed_brake_when_lit'])} / {f(r['observed_brake_when_dark'])} | "
                     f"{f(r['expert_brake_when_lit'])} / {f(r['expert_brake_when_dark'])} |")
    write_results(a.out or RESULTS, a.name, {"meta": meta, "rows": table, "runs": per_run}, lines)
    print("\n".join(lines))
    return {"rows": table, "runs": per_run}


if __name__ == "__main__":
    run_recipe(main)
