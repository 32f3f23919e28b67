"""The stages after BC: DAgger rounds, retrained candidates of the last round, and the selection
of the evaluated policy (``recipes/semi_bc.py`` and ``benchmarks/table2.py`` run them through
``pipeline/stages.py``, which re-exports them).

Why retrained candidates (``dagger.select_seeds``, docs/DESIGN.md, "Which policy is evaluated"): the
training seed alone moves a round's policy by ~25 driving-score points on fixed data (``central``
63.3 / 74.6 / 65.0 for seeds 1 / 11 / 12 of one round-2 dataset with the clamp heads), and the
held-out loss cannot tell those policies apart. Each extra seed trains the last round's policy
again on the same data and joins the ``select`` stage, which keeps whichever drives best on
the validation routes.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from semi_torchrl.data.storage import read_metadata
from semi_torchrl.pipeline.context import backend_of, env_options, eval_vqvae, latents_dir
from semi_torchrl.pipeline.dagger import drive_and_label
from semi_torchrl.pipeline.select import select_by_driving, selects
from semi_torchrl.pipeline.training import run_train_policy
from semi_torchrl.trainers import load_policy
from semi_torchrl.trainers.latents import cache_holds
from semi_torchrl.utils.config import ConfigError, to_plain
from semi_torchrl.utils.stages import Stages

__all__ = ["num_rounds", "retrain_seeds", "retrain_name", "selects_of", "train_stage", "dagger_round",
           "retrain_round", "select_policy", "post_bc_stages", "prune_round_data", "StageFn"]

StageFn = Callable[[DictConfig, Path, dict[str, Any]], dict[str, Any]]


def num_rounds(cfg: DictConfig) -> int:
    """``dagger.rounds``, checked (0: none; the section is absent from older configs)."""
    d = cfg.get("dagger")
    if d is None:
        return 0
    for key in ("rounds", "frames", "episode_len", "seed", "num_workers", "select_routes", "select_seed"):
        v = d.get(key, 1)  # select_*: absent from configs older than them
        low = 0 if key in ("rounds", "seed", "select_seed") else 1
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ConfigError(f"dagger.{key} must be an int >= {low}, got {v!r}")
    return int(d.rounds)


def selects_of(cfg: DictConfig) -> bool:
    """True when a ``select`` stage picks the evaluated policy (``dagger.select``, checked)."""
    d = cfg.get("dagger")
    try:
        return d is not None and selects(d.get("select", "last"), rounds=num_rounds(cfg), round_seed=int(d.seed),
                                         select_seed=int(d.select_seed), collect_seed=int(cfg.collect.seed))
    except ValueError as err:
        raise ConfigError(str(err)) from None


def retrain_seeds(cfg: DictConfig) -> list[int]:
    """``dagger.select_seeds``, checked: distinct ints other than ``seed``, only with a selection."""
    d = cfg.get("dagger")
    seeds = list(to_plain(d.get("select_seeds")) or []) if d is not None else []
    if not seeds:
        return []
    if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds) or len(set(seeds)) < len(seeds):
        raise ConfigError(f"dagger.select_seeds must be distinct ints >= 0, got {seeds!r}")
    if int(cfg.seed) in seeds:
        raise ConfigError(f"dagger.select_seeds {seeds!r} holds the run's own seed {int(cfg.seed)}: that policy "
                          "is the last round's, already a candidate")
    if not selects_of(cfg):
        raise ConfigError(f"dagger.select_seeds {seeds!r} needs dagger.select=drive and dagger.rounds >= 1 "
                          "(the retrained policies are selection candidates)")
    return seeds


def retrain_name(seed: int) -> str:
    """The stage (and candidate) name of the last round retrained with training seed ``seed``."""
    return f"retrain_seed{int(seed)}"


def train_stage(cfg: DictConfig, res: dict[str, Any], dataset: str | Path, out: Path, *, seed: int,
                latents: Path | None, reuse: tuple[Path, int] | None = None) -> dict[str, Any]:
    """The BC policy of Eq. 2 on ``dataset`` into ``out``: every stage that trains one calls this."""
    vq = res.get("vqvae")
    return run_train_policy(
        dataset, out, cfg.policy, method=str(cfg.method), n_s=int(cfg.n_s), seed=int(seed),
        vqvae_path=vq["checkpoint"] if vq else None, val_fraction=float(cfg.data.val_fraction),
        undersample=to_plain(cfg.data.undersample), latents_dir=latents if vq else None,
        logger=str(cfg.logger), progress=bool(cfg.progress), standstill_brake=str(cfg.data.standstill_brake),
        pedal_horizon=cfg.data.pedal_horizon, latents_reuse=reuse)


def dagger_round(cfg: DictConfig, out: Path, res: dict[str, Any], r: int) -> dict[str, Any]:
    """DAgger round ``r`` (``pipeline/dagger.py``): the previous policy drives, the expert
    labels, a new policy trains on those episodes + the previous round's dataset."""
    prev = res["policy"] if r == 1 else res[f"dagger{r - 1}"]
    src = res["collect"]["dataset_dir"] if r == 1 else prev["dataset_dir"]
    d, vq = out / f"dagger{r}", res.get("vqvae")
    backend, ray = backend_of(cfg)  # where the policy drives (the dataset does not depend on it)
    info = drive_and_label(src, d / "dataset", load_policy(prev["checkpoint"], str(cfg.method)),
                           method=str(cfg.method), policy_checkpoint=prev["checkpoint"],
                           vqvae=eval_vqvae(res, prev), frames=int(cfg.dagger.frames),
                           seed=int(cfg.dagger.seed) + r, episode_len=int(cfg.dagger.episode_len),
                           n_s=int(cfg.n_s), env_options=env_options(cfg, res["collect"]["bev_size"]),
                           num_workers=int(cfg.dagger.num_workers), progress=bool(cfg.progress),
                           backend=backend, ray=ray)
    meta = read_metadata(info.path)
    # the copied episodes' latents are the previous dataset's: only the policy's frames are encoded
    reuse = None
    if vq:  # a pixel method has no VQ-VAE and no latents
        prev_latents = latents_dir(res) if r == 1 else out / f"dagger{r - 1}" / "latents"
        if cache_holds(prev_latents, src):
            reuse = (prev_latents, int(meta["policy_frames"]))
    trained = train_stage(cfg, res, info.path, d / "policy", seed=int(cfg.seed), latents=d / "latents",
                          reuse=reuse)
    # the round's latents are named in its result so that a redo of the round sets them aside too
    latents = {"latents": str(d / "latents")} if vq else {}
    return trained | latents | {"dataset_dir": str(info.path), "dagger": {
        "round": r, "frames": info.frames, "policy_frames": meta["policy_frames"],
        "policy_episodes": meta["policy_episodes"], "policy_crashed": meta["policy_crashed"]}}


def retrain_round(cfg: DictConfig, out: Path, res: dict[str, Any], seed: int) -> dict[str, Any]:
    """The last round's policy trained again on that round's dataset with training seed ``seed``
    (its latents are already cached there): one more ``select`` candidate."""
    r = num_rounds(cfg)
    last, d = res[f"dagger{r}"], out / f"dagger{r}"
    trained = train_stage(cfg, res, last["dataset_dir"], d / retrain_name(seed), seed=seed, latents=d / "latents")
    return trained | {"dataset_dir": last["dataset_dir"], "retrain": {"round": r, "seed": int(seed)}}


def select_policy(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """``dagger.select=drive`` (``pipeline/select.py``): BC, every round's policy and every
    retrained one drive the same validation routes of the training town, the expert beside them;
    the best driver is the one evaluated. Runs where the evaluation runs (``backend``,
    ``eval.parallel``/``num_workers``)."""
    names = ["policy", *(f"dagger{r}" for r in range(1, num_rounds(cfg) + 1)),
             *(retrain_name(s) for s in retrain_seeds(cfg))]
    shared = eval_vqvae(res, {"checkpoint": None})  # one pretrained VQ-VAE object: pickled once per worker
    cands = {n: (load_policy(res[n]["checkpoint"], str(cfg.method)), eval_vqvae(res, res[n], shared)) for n in names}
    e, (backend, ray) = cfg.eval, backend_of(cfg)
    return select_by_driving(
        cands, out / "select" / "routes.jsonl", towns=read_metadata(res["collect"]["dataset_dir"])["towns"],
        method=str(cfg.method), n_s=int(cfg.n_s), num_routes=int(cfg.dagger.select_routes),
        seed=int(cfg.dagger.select_seed), max_steps=e.max_steps,
        env_options=env_options(cfg, res["collect"]["bev_size"]), parallel=bool(e.parallel),
        num_workers=int(e.num_workers), batch=int(e.batch), batch_invariant=bool(e.batch_invariant),
        device=str(e.get("device", "cpu")), backend=backend, ray=ray)


def post_bc_stages(cfg: DictConfig) -> list[tuple[str, StageFn]]:
    """The stages after ``policy``, in the order they run, as (stage name, ``fn(cfg, out, res)``):
    DAgger rounds 1..R, the last round retrained with each ``dagger.select_seeds`` seed, then
    ``select`` when ``dagger.select=drive``. Both entry points (``recipes/semi_bc.py``,
    ``benchmarks/table2.py``) loop over this list, so they cannot build these stages differently;
    the names match ``stages.validate``'s stage configs."""
    out: list[tuple[str, StageFn]] = [
        (f"dagger{r}", lambda cfg, o, res, r=r: dagger_round(cfg, o, res, r)) for r in range(1, num_rounds(cfg) + 1)]
    out += [(retrain_name(s), lambda cfg, o, res, s=s: retrain_round(cfg, o, res, s)) for s in retrain_seeds(cfg)]
    if selects_of(cfg):
        out.append(("select", select_policy))
    return out


def prune_round_data(out: str | Path) -> int:
    """Delete the DAgger rounds' datasets and latents of the *finished* run in ``out`` (every
    ``dagger<r>/dataset`` and ``dagger<r>/latents``); returns the bytes freed.

    Why: each round copies the previous round's frames into a new dataset and caches their
    latents again, so a run of table2's ``reduced_dagger`` preset leaves ~1 GB behind, ~30 GB per
    suite, and one table2 run filled a 100 GB disk that way. Once the run's ``report`` stage is done
    nothing reads them (the chosen policy's checkpoint, kept under ``dagger<r>/policy``, and the
    routes' results are what the table and a re-run reuse). A run that is not finished is left
    alone: its next round or ``select`` may still need them.
    """
    out = Path(out)
    if not (out / "stages" / "report.json").is_file():
        raise ValueError(f"prune_round_data: {str(out)!r} is not a finished run (no report stage marker)")
    freed, gone = 0, sorted(out.glob("dagger*/dataset")) + sorted(out.glob("dagger*/latents"))
    Stages(out, echo=False).forget_outputs(gone)  # first: a re-run must not redo the rounds for them
    for d in gone:
        freed += sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
        shutil.rmtree(d)
    return freed
