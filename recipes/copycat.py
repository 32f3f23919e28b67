"""The copycat probe: does each policy of a table2 suite copy its previous brake?

    python recipes/copycat.py suite_dir=runs/table2/reduced_dagger/confounded
    python recipes/copycat.py suite_dir=... rows=[sw,semi] routes=4 out_dir=runs/copycat
    python recipes/copycat.py --help          # every key, its default and meaning

For every finished ``<row>_s<seed>`` main-job run of the suite it loads the policy that run was
evaluated with (the select stage's choice) and the VQ-VAE that run drove with (its own stage
markers: with table2's ``data_per_seed`` or ``vqvae_per_seed`` every seed has its own, under
``<suite_dir>/data_s<seed>/`` or ``vqvae_s<seed>/``, and each policy is probed with its
own), lets the expert drive evaluation routes that no table2 test drives (past the first
``skip`` of ``town``) in the confounded env, its light lit by the expert's own previous
command as in the collection (``light_source``), and measures by intervention how much the
brake light drawn on the current frame, and on every frame of a sequence policy's window, moves
the policy's brake (``semi_torchrl.evaluation.copycat``: brake(light on) − brake(light off) on
the same state).
Only a confounded suite's policies saw the light in training.

Writes ``<out_dir>/<name>.json`` (per run and per row, mean over seeds) and ``<name>.md``.
Keys and defaults: ``CopycatConfig`` below; presets ``configs/copycat/``.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from semi_torchrl.envs.driving_env import LIGHT_SOURCES  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.copycat import copycat_effect, mean_over_seeds  # noqa: E402
from semi_torchrl.methods import get_method  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402
from semi_torchrl.pipeline.context import eval_vqvae  # noqa: E402
from semi_torchrl.pipeline.stages import final_policy  # noqa: E402
from semi_torchrl.trainers import load_policy, load_policy_vqvae  # noqa: E402
from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import run_meta, write_results  # noqa: E402
from semi_torchrl.utils.stages import Stages  # noqa: E402

CONFIGS = Path(__file__).resolve().parent / "configs"
RUN = re.compile(r"^(?P<row>.+)_s(?P<seed>\d+)$")


@dataclass
class CopycatConfig:
    suite_dir: str = "???"  # required: a table2 suite directory, <out_dir>/<preset>/<suite>
    rows: list[str] | None = None  # its rows to measure (null: every <row>_s<seed> run in it)
    town: str = "central"
    routes: int = 3  # evaluation routes past the first `skip`
    skip: int = 10  # table2 and the main job test the first routes of each town
    max_steps: int = 150
    noise: float = 0.1  # DART std on the expert's executed action (the collection recipe's)
    light_source: str = "expert"  # what lights the lamp: expert (its previous label, the collection's) or action
    seed: int = 0  # noise seed
    # merged over each run's own evaluation env options: runs re-tested under another protocol
    # are probed as the rows they are compared with, e.g. +env_options.start_braked=false
    env_options: dict[str, Any] = field(default_factory=dict)
    threads: int = 1
    out_dir: str = "outputs/copycat"
    name: str = "copycat"  # the results files' name


def _rerooted(path: str, suite_dir: Path) -> str:
    """``path`` if it exists, else the same file under ``suite_dir`` when the suite has moved
    (a run's marker names a per-seed VQ-VAE outside the run, e.g. ``<old suite>/data_s1/...``)."""
    parts = Path(path).parts
    if Path(path).is_file():
        return path
    for i in range(1, len(parts)):  # the longest tail that names a file of the suite
        if (suite_dir / parts[i]).is_dir() and (cand := suite_dir.joinpath(*parts[i:])).is_file():
            return str(cand)
    return path


def load_run(run_dir: Path) -> tuple[str, str, Any, VQVAE | None, int, str | None]:
    """(method, checkpoint, policy, VQ-VAE, BEV size, VQ-VAE source) of a finished main-job run:
    the policy it was evaluated with, the VQ-VAE it drives with (None for a pixel method; the
    source names its file) and its dataset's BEV size, all from the run's own stage markers."""
    res = Stages(run_dir, echo=False).results()  # paths resolved in run_dir (a run may have moved)
    if "evaluate" not in res:
        raise ConfigError(f"{run_dir}: not a finished run (no stages/evaluate.json)")
    final = final_policy(None, res)
    method = str(res["policy"]["method"])
    policy = load_policy(final["checkpoint"], method)
    vq, source = None, None
    if get_method(method).needs_vqvae:
        if load_policy_vqvae(final["checkpoint"]) is not None:  # as eval_vqvae chooses
            source = f"{final['checkpoint']} (fine-tuned)"
        elif not (source := res.get("vqvae", {}).get("checkpoint")):
            raise ConfigError(f"{run_dir}: a {method} run without a vqvae stage result (stages/vqvae.json)")
        else:
            source = _rerooted(source, run_dir.parent)
            if not Path(source).is_file():
                raise ConfigError(f"{run_dir}: its VQ-VAE {source} (stages/vqvae.json) does not exist")
            res["vqvae"] = {**res["vqvae"], "checkpoint": source}
            with contextlib.suppress(ValueError):  # named as the suite is (results name no machine path)
                source = str(run_dir.parent / Path(source).resolve().relative_to(run_dir.parent.resolve()))
        vq = eval_vqvae(res, final)
    return method, final["checkpoint"], policy, vq, int(res["collect"]["bev_size"]), source


def run_env_options(run_dir: Path) -> dict[str, Any]:
    """The run's own evaluation env options (its evaluate stage's config: e.g. a 10 Hz control
    rate), so the probe feeds the policy frames at the rate it was trained on."""
    marker = Stages(run_dir, echo=False).done("evaluate") or {}
    return dict(marker.get("config", {}).get("eval", {}).get("env_options") or {})


def find_runs(suite_dir: str, rows: Sequence[str] | None) -> list[tuple[str, int, Path]]:
    """``(row, seed, run dir)`` of the suite's finished runs, ``rows`` only; ConfigError naming
    what the suite has when a row is missing."""
    if not Path(suite_dir).is_dir():
        raise ConfigError(f"suite_dir: {suite_dir!r} is not a directory; pass a table2 suite "
                          "directory, e.g. suite_dir=runs/table2/reduced_dagger/confounded")
    found = sorted((m["row"], int(m["seed"]), p) for p in Path(suite_dir).iterdir()
                   if p.is_dir() and (m := RUN.match(p.name)) and (p / "stages" / "evaluate.json").exists())
    names = sorted({r for r, _, _ in found})
    if rows is not None and (missing := set(rows) - set(names)):
        raise ConfigError(f"rows: no finished run of {sorted(missing)} in {suite_dir}; it has {names}")
    runs = [x for x in found if rows is None or x[0] in rows]
    if not runs:
        raise ConfigError(f"suite_dir: no finished <row>_s<seed> run in {suite_dir}")
    return runs


def _markdown(a: CopycatConfig, meta: dict, table: dict, per_run: dict) -> list[str]:
    def f(x: float | None) -> str:
        return "–" if x is None else f"{x:.3f}"

    lines = [f"# {a.name}", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}", "",
             f"Town {a.town}, {a.routes} evaluation routes past the first {a.skip}, ≤ {a.max_steps} frames, the "
             f"expert driving with DART noise {a.noise} in the confounded env (light_source={a.light_source}: "
             + ("the light shows the expert's previous command, as in the collection" if a.light_source == "expert"
                else "the light shows the executed, noisy action, the earlier design")
             + ")" + (f", env options {a.env_options} over each run's own" if a.env_options else "")
             + "; each policy (the one its run evaluated, with its own run's VQ-VAE) beside it, open loop. "
             "Copycat effect: the policy's brake with the current frame's brake light drawn on minus drawn "
             "off, on the same state (0: the light does not move it). Window effect: the same with the light "
             "drawn on / off in every frame of a sequence policy's window (the light's whole history; for a "
             "single-frame policy the same number).", "",
             "| row | seeds | brake effect (all frames) | per seed | brake effect (moving) | window effect "
             "| throttle effect | net command effect (m/s²) | light on |", "|---|---|---|---|---|---|---|---|---|"]
    for row, t in table.items():
        lines.append(f"| {row} | {len(t['seeds'])} | {t['brake_effect']:+.3f} | "
                     f"{', '.join(f'{x:+.3f}' for x in t['brake_effect_per_seed'])} | {t['brake_effect_moving']:+.3f} | "
                     f"{t['brake_effect_window']:+.3f} | "
                     f"{t['throttle_effect']:+.3f} | {t['command_effect_ms2']:+.2f} | {t['light_on_share']:.0%} |")
    lines += ["", "| run | brake, light on / off | observed brake when lit / dark | expert brake when lit / dark "
              "| VQ-VAE |", "|---|---|---|---|---|"]
    for name, r in per_run.items():
        vq = "–" if r["vqvae"] is None else f"`{r['vqvae']}`"
        lines.append(f"| {name} | {f(r['brake_light_on'])} / {f(r['brake_light_off'])} | "
                     f"{f(r['observed_brake_when_lit'])} / {f(r['observed_brake_when_dark'])} | "
                     f"{f(r['expert_brake_when_lit'])} / {f(r['expert_brake_when_dark'])} | {vq} |")
    return lines


def main(argv: Sequence[str]) -> dict:
    cfg = compose_config(CONFIGS, "copycat", argv, schema=CopycatConfig)
    if OmegaConf.is_missing(cfg, "suite_dir"):
        raise ConfigError("suite_dir is required: add suite_dir=<a table2 suite directory>")
    a: CopycatConfig = OmegaConf.to_object(cfg)
    if a.routes < 1 or a.max_steps < 1:
        raise ConfigError(f"routes and max_steps must be >= 1, got {a.routes} and {a.max_steps}")
    if a.light_source not in LIGHT_SOURCES:
        raise ConfigError(f"light_source must be one of {', '.join(LIGHT_SOURCES)}, got {a.light_source!r}")
    runs = find_runs(a.suite_dir, a.rows)
    torch.set_num_threads(a.threads)
    seeds = [int(s) for s in eval_route_seeds(a.town, a.skip + a.routes)[a.skip:]]
    per_run: dict[str, dict] = {}
    for row, seed, run_dir in runs:
        method, ckpt, policy, vq, bev, vq_source = load_run(run_dir)
        print(f"[copycat] {row} seed {seed} ({method}, {ckpt}" + (f", VQ-VAE {vq_source})" if vq_source else ")"),
              flush=True)
        effect = copycat_effect(policy, method, vq, a.town, seeds, bev_size=bev, max_steps=a.max_steps,
                                noise=a.noise, seed=a.seed, light_source=a.light_source,
                                env_options={**run_env_options(run_dir), **a.env_options})
        per_run[f"{row}_s{seed}"] = {"row": row, "seed": seed, "method": method, "checkpoint": ckpt,
                                     "vqvae": vq_source, **effect}
    table = mean_over_seeds(list(per_run.values()))
    # the command as typed (main(argv) may be called from Python, where sys.argv is someone else's)
    meta = run_meta("recipes/copycat.py", config=OmegaConf.to_container(cfg), route_seeds=seeds)
    meta["command"] = " ".join(["python recipes/copycat.py", *argv])
    lines = _markdown(a, meta, table, per_run)
    write_results(a.out_dir, a.name, {"meta": meta, "rows": table, "runs": per_run}, lines)
    print("\n".join(lines))
    return {"rows": table, "runs": per_run}


if __name__ == "__main__":
    run_recipe(main)
