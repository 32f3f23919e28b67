"""The stages of the paper's Fig. 2 as functions of the main-job config, for the recipes.

``recipes/semi_bc.py`` calls them top to bottom inside ``semi_torchrl.utils.stages.Stages``
(resume: a finished stage is reused; a different config is refused); ``benchmarks/table2.py``
calls the same functions to share one dataset and one VQ-VAE across its runs. Each takes
``(cfg, out, res)``: the main-job config (``SemiBCConfig``), the run directory and the
results of the stages before it, and returns a JSON-able result.

One output directory per run::

    <out_dir>/
      config.yaml     the resolved config of the last invocation
      stages.jsonl    stage log: start / done / reused / failed, with wall times
      stages/         one marker per finished stage (config + result)
      timings.md      this invocation's stage times
      dataset/        demonstrations (unless dataset_dir= reuses another one)
      vqvae/          vqvae.pt, reconstructions.png, logs/, latents/ (the dataset encoded once)
      policy/         policy_<method>.pt, masked_reconstructions.png, saliency.png, logs/
      eval/           routes.jsonl (one line per finished route; a re-run resumes)
      report/         report.md, results.json, <metric>.png, <method>_<town>.gif/.mp4 (logs/: wandb, mlflow)

The stage results name their files by path; the markers store those inside the run directory
relative to it and ``Stages`` hands them back resolved in the directory it was opened on, so a
copied or moved run directory works on its own files (``utils/stages.py``). Each ``*.pt`` has a
``*.pt.json`` sidecar that every load checks (``trainers/checkpoint.py``), and a reuse checks the
files a marker recorded: a damaged output redoes its stage and the stages after it.

Each stage's config (``stage_configs``) is its own settings *plus those of every stage it
depends on*, so changing, say, the VQ-VAE settings of a finished run is reported against the
VQ-VAE stage and everything after it; ``validate`` raises every config error before any
stage runs, so a mistake fails at once, not after an hour.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from semi_torchrl.data.dart import Perturbation
from semi_torchrl.data.labels import check_label_options
from semi_torchrl.data.storage import METADATA_FILE, verify_dataset
from semi_torchrl.distributed import collect_with, evaluate_rows
from semi_torchrl.envs.towns import MAX_EVAL_ROUTES, eval_route_seeds, eval_towns, get_town
from semi_torchrl.evaluation.report import load_results, write_report
from semi_torchrl.evaluation.rollout import BASELINES, reference_results
from semi_torchrl.evaluation.video import record_videos
from semi_torchrl.evaluation.video_files import check_video_formats
from semi_torchrl.methods import get_method
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.pipeline.context import backend_of, env_options, eval_vqvae, latents_dir
from semi_torchrl.pipeline.ranges import RANGES
from semi_torchrl.pipeline.rounds import (
    dagger_round,
    num_rounds,
    post_bc_stages,
    retrain_name,
    retrain_round,
    retrain_seeds,
    select_policy,
    selects_of,
    train_stage,
)
from semi_torchrl.pipeline.summary import evaluated_name, notes, print_results, summarize
from semi_torchrl.pipeline.training import (
    check_method,
    open_dataset,
    policy_train_config,
    run_train_vqvae,
    vqvae_train_config,
)
from semi_torchrl.trainers import load_policy, load_vqvae
from semi_torchrl.trainers.latents import encode_cached
from semi_torchrl.trainers.monitor import check_logger
from semi_torchrl.utils.config import ConfigError, require_file, to_plain
from semi_torchrl.utils.device import check_device
from semi_torchrl.utils.errors import DamagedFileError
from semi_torchrl.utils.loggers import close_logger, make_video_logger
from semi_torchrl.utils.ranges import check_ranges
from semi_torchrl.utils.stages import register_dir_check

# A reused stage's dataset (collect, a DAgger round) is checked by its own commits' hashes, a
# sample of blocks per column (milliseconds): its memmaps are too large to hash on every reuse.
register_dir_check(METADATA_FILE, lambda d: verify_dataset(d, "cheap"))

__all__ = ["stage_configs", "validate", "collect", "train_vqvae", "encode", "train_policy",
           "dagger_round", "retrain_round", "retrain_name", "retrain_seeds", "select_policy", "post_bc_stages", "final_policy", "check_first_route", "evaluate", "report", "summarize", "print_results"]


def _towns(node: Any) -> list[str]:
    towns = list(to_plain(node) or []) or eval_towns()
    for t in towns:
        try:
            get_town(t)
        except ValueError as err:
            raise ConfigError(f"eval.towns: {err}") from None
    return towns


def _resolved(path: Any) -> str | None:
    return str(Path(path).resolve()) if path else None


# Keys that say where or how fast a stage runs: left out of the stage identity, so changing them
# reuses finished stages. The routes, metrics and statistics do not change with them, nor, with
# eval.batch_invariant (the default), a route's floats; with it false the eval
# keys can change those at full model size, and so a drive (CPU kernels change with the batch's
# row count: evaluation/invariant.py).
_EXECUTION_KEYS = {"collect": ("num_workers",), "eval": ("batch", "parallel", "num_workers", "threads", "device"),
                   "train": ("device",)}


# Keys added after runs existed, with the value that computes what those runs computed: at that
# value a key is left out of the stage identity, so the runs from before it are still reused
# (batch_invariant: runs made before it was the default evaluated batched, at false).
# (`perturb` enters as the dataset records it, `_perturb_identity`: None when off.)
_NEUTRAL: dict[str, Any] = {"perturb": None, "brake_abundant_per_rare": None, "standstill_brake": "keep",
                             "pedal_horizon": 1, "lr_schedule": "constant", "batch_invariant": False,
                             "first_route": 0,
                             "class_weight_scale": lambda v: all(float(f) == 1.0 for f in v.values())}


def _is_neutral(key: str, value: Any) -> bool:
    if key not in _NEUTRAL:
        return False
    neutral = _NEUTRAL[key]
    return bool(neutral(value)) if callable(neutral) else value == neutral


def _identity(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without its keys at their neutral value (``_NEUTRAL``)."""
    return {k: v for k, v in d.items() if not _is_neutral(k, v)}


def _perturb_identity(node: Any) -> dict[str, Any] | None:
    """``collect.perturb`` in its dataset-config form (``Perturbation.to_config``: None when off,
    ``brake`` only when on), so the stage key follows exactly what the data depend on."""
    try:
        return Perturbation.from_config(to_plain(node)).to_config()
    except ValueError as err:
        raise ConfigError(f"collect: {err}") from None


def _what(node: Any, section: str) -> dict[str, Any]:
    return _identity({k: v for k, v in to_plain(node).items() if k not in _EXECUTION_KEYS[section]})


def _trained(node: Any) -> dict[str, Any]:
    """A vqvae/policy section without its execution keys (``train.device``)."""
    d = to_plain(node)
    d = d | {"model": _identity(d["model"])} if "model" in d else d
    return d | {"train": _what(d["train"], "train")} if "train" in d else d


def stage_configs(cfg: DictConfig) -> dict[str, dict[str, Any]]:
    """The config each stage depends on (its own keys + its upstream stages'), in order."""
    m = get_method(check_method(str(cfg.method)))
    data = {"dataset_dir": _resolved(cfg.dataset_dir)}
    if cfg.dataset_dir is None:
        c = _what(cfg.collect, "collect") | {"perturb": _perturb_identity(cfg.collect.perturb)}
        data["collect"] = _identity(c) | {"bev_size": cfg.bev_size}
    split = {**data, "val_fraction": cfg.data.val_fraction}
    if cfg.vqvae_checkpoint:
        vq = {**split, "vqvae_checkpoint": _resolved(cfg.vqvae_checkpoint)}
    else:
        vq = {**split, "seed": cfg.seed, "vqvae": _trained(cfg.vqvae)}
    und = to_plain(cfg.data.undersample)
    und = _identity(und) if und else und
    pol = {**(vq if m.needs_vqvae else split), "method": m.name, "n_s": cfg.n_s,
           "undersample": und, "policy": _trained(cfg.policy)}
    if m.finetune_encoder:  # a run from before oreo fine-tuned is not silently reused
        pol["finetune_encoder"] = True
    pol = _identity(pol | {"standstill_brake": str(cfg.data.standstill_brake),
                           "pedal_horizon": cfg.data.pedal_horizon})
    rounds = num_rounds(cfg)
    # round r depends on rounds 1..r only, so asking for more rounds reuses the finished ones
    dg = to_plain(cfg.get("dagger")) or {}
    what = {k: v for k, v in dg.items() if k not in ("rounds", "num_workers") and not k.startswith("select")}
    dag: dict[str, dict[str, Any]] = {}
    for r in range(1, rounds + 1):
        dag[f"dagger{r}"] = {**(dag.get(f"dagger{r - 1}") or pol), "dagger": what, "round": r}
    last = dag[f"dagger{rounds}"] if rounds else pol
    seeds = retrain_seeds(cfg)  # the last round retrained with other seeds: more candidates
    for seed in seeds:
        dag[retrain_name(seed)] = {**last, "retrain_seed": seed}
    if selects_of(cfg):  # the evaluated policy is the best driver of BC + every round (+ retrains)
        dag["select"] = last = {**last, "select": {k: dg[k] for k in ("select_routes", "select_seed")}
                                 | {k: to_plain(cfg.eval[k]) for k in ("max_steps", "env_options")}
                                 | ({"batch_invariant": True} if cfg.eval.batch_invariant else {})
                                 | ({"retrain_seeds": seeds} if seeds else {})}
    ev = {**last, "eval": _what(cfg.eval, "eval") | {"towns": _towns(cfg.eval.towns)}}
    out = {"collect": data}
    if m.needs_vqvae:
        out |= {"vqvae": vq, "encode": vq}
    return out | {"policy": pol, **dag, "evaluate": ev, "report": {**ev, "report": to_plain(cfg.report)}}


def validate(cfg: DictConfig) -> dict[str, dict[str, Any]]:
    """Every config error the stages would hit, raised before any of them runs: the ranges of
    the numbers, the names (method, towns, logger, backend), the paths that must exist and the
    BEV size against a given dataset (a run at another size than config.yaml says is refused)."""
    check_ranges(cfg, RANGES)  # compose_config did for the command line; table2 builds configs too
    configs = stage_configs(cfg)  # method, eval towns, collect.perturb
    check_first_route(cfg.eval.get("first_route", 0), cfg.eval.num_routes, backend_of(cfg)[0])
    try:
        check_device(cfg.eval.get("device", "cpu"))
    except ValueError as err:
        raise ConfigError(f"eval.{err}") from None
    try:  # an unknown name, or its package (pip extra) missing
        check_logger(str(cfg.logger))
    except ValueError as err:
        raise ConfigError(f"logger={cfg.logger}: {err}") from None
    try:
        if cfg.report.video:
            check_video_formats(list(cfg.report.video_formats))
    except ValueError as err:
        raise ConfigError(f"report.video_formats: {err}") from None
    try:
        check_label_options(str(cfg.data.standstill_brake), cfg.data.pedal_horizon)
    except ValueError as err:
        raise ConfigError(f"data: {err}") from None
    bev = int(cfg.bev_size)
    if cfg.dataset_dir:
        _, _, frames = open_dataset(cfg.dataset_dir)
        held = int(frames.get("pixels").shape[-1])
        if held != bev:
            raise ConfigError(f"bev_size={bev} but dataset_dir {cfg.dataset_dir} holds {held}-px frames: "
                              f"set bev_size={held} or collect a {bev}-px dataset")
    else:
        try:
            for t in cfg.collect.towns:
                get_town(t)
        except ValueError as err:
            raise ConfigError(f"collect: {err}") from None
    if cfg.vqvae_checkpoint:
        require_file("vqvae_checkpoint", cfg.vqvae_checkpoint)
        try:
            vqvae = load_vqvae(cfg.vqvae_checkpoint)
        except DamagedFileError:  # its own one line and exit code, as from every other entry point
            raise
        except (OSError, ValueError) as err:
            raise ConfigError(f"vqvae_checkpoint: {err}") from None
    else:
        vqvae = VQVAE(VQVAEConfig(**vqvae_train_config(cfg.vqvae, int(cfg.seed)).vqvae))
    try:
        vqvae.latent_shape((bev, bev))
    except ValueError as err:
        raise ConfigError(f"bev_size={bev} does not fit the VQ-VAE: {err}") from None
    policy_train_config(cfg.policy, method=str(cfg.method), n_s=int(cfg.n_s), seed=int(cfg.seed),
                        vqvae=vqvae, image_size=(bev, bev))
    return configs


# ------------------------------------------------------------------------ the stages
def collect(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Expert demonstrations in the training town (§4.2), or a check of ``dataset_dir``."""
    if cfg.dataset_dir:
        path = Path(cfg.dataset_dir)
    else:
        c, path = cfg.collect, out / "dataset"
        options = {"bev_size": int(cfg.bev_size), **to_plain(c.env_options)}
        backend, ray = backend_of(cfg)
        try:
            collect_with(backend, path, ray=ray, towns=list(c.towns), frames=int(c.frames),
                         seed=int(c.seed), num_workers=int(c.num_workers), env_options=options,
                         episode_len=None if c.episode_len is None else int(c.episode_len),
                         noise=float(c.noise), perturb=to_plain(c.perturb), progress=bool(cfg.progress))
        except ValueError as err:
            if "different config" in str(err) or "not a dataset" in str(err):
                raise ConfigError(f"collect: {err}") from None
            raise
    _, info, frames = open_dataset(path)
    return {"dataset_dir": str(path), "frames": info.frames, "episodes": info.episodes,
            "bev_size": int(frames.get("pixels").shape[-1])}


def train_vqvae(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """The VQ-VAE of Eq. 1 (Fig. 2, green arrow), or a check of ``vqvae_checkpoint``."""
    if cfg.vqvae_checkpoint:
        load_vqvae(cfg.vqvae_checkpoint)
        return {"checkpoint": str(cfg.vqvae_checkpoint), "reused": True}
    return run_train_vqvae(res["collect"]["dataset_dir"], out / "vqvae",
                           vqvae_train_config(cfg.vqvae, int(cfg.seed)),
                           val_fraction=float(cfg.data.val_fraction), logger=str(cfg.logger),
                           progress=bool(cfg.progress))


def encode(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Every frame encoded once by the frozen encoder (z_e and its codes; cached)."""
    lat = encode_cached(res["collect"]["dataset_dir"], res["vqvae"]["checkpoint"], latents_dir(res),
                        device=str(cfg.vqvae.train.device))
    return {"latents": str(latents_dir(res)), "frames": int(lat.shape[0])}


def train_policy(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Masks from the first frame (red arrow) + the BC policy of Eq. 2 (blue arrow)."""
    latents = latents_dir(res) if res.get("vqvae") else None
    return train_stage(cfg, res, res["collect"]["dataset_dir"], out / "policy", seed=int(cfg.seed), latents=latents)


def final_policy(cfg: DictConfig, res: dict[str, Any]) -> dict[str, Any]:
    """The policy stage result that is evaluated: the ``select`` stage's choice, else the last
    DAgger round's, else the BC policy's."""
    return res[evaluated_name(res)]


def _rows(cfg: DictConfig, policy_ckpt: str) -> list[tuple[str, Any]]:
    """The trained policy, then the reference rows switched on in ``eval`` (expert, zero, stop)."""
    rows: list[tuple[str, Any]] = [(str(cfg.method), load_policy(policy_ckpt, str(cfg.method)))]
    return rows + [(name, None) for name in BASELINES if cfg.eval[name]]


def check_first_route(first_route: Any, num_routes: Any, backend: str) -> int:
    """``first_route`` (``eval.first_route``, recipes/evaluate.py's ``first_route``) checked:
    its routes exist, and the backend can drive them (the Ray path plans routes from 0)."""
    first, n = int(first_route), int(num_routes)
    if first + n > MAX_EVAL_ROUTES:
        raise ConfigError(f"first_route={first} + num_routes={n}: a town has {MAX_EVAL_ROUTES} evaluation routes")
    if first and backend == "ray":
        raise ConfigError(f"first_route={first}: backend=ray evaluates routes from 0 only; use backend=local")
    return first


def evaluate(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Closed-loop tests (§5.1): the trained policy, then the expert, zero and stop rows, on
    evaluation routes ``eval.first_route`` .. ``eval.first_route + eval.num_routes - 1``."""
    final = final_policy(cfg, res)
    vqvae = eval_vqvae(res, final)
    e = cfg.eval
    backend, ray = backend_of(cfg)
    first = check_first_route(e.get("first_route", 0), e.num_routes, backend)
    rows = []
    for method, policy in _rows(cfg, final["checkpoint"]):
        print(f"[evaluate] {method} on {_towns(e.towns)}, {e.num_routes} route(s) each"
              + (f" from route {first}" if first else "")
              + (f" (Ray, {ray.num_workers} workers)" if backend == "ray" else ""), flush=True)
        rows.append(dict(
            policy=policy, method=method, towns=_towns(e.towns), num_routes=int(e.num_routes), first_route=first,
            max_steps=e.max_steps, vqvae=vqvae, seeds=(int(cfg.seed),),
            env_options=env_options(cfg, res["collect"]["bev_size"]), parallel=bool(e.parallel),
            num_workers=int(e.num_workers), batch=int(e.batch), batch_invariant=bool(e.batch_invariant),
            device=str(e.get("device", "cpu"))))
    results = evaluate_rows(rows, backend=backend, ray=ray, jsonl_path=out / "eval" / "routes.jsonl")
    return {"routes_jsonl": str(out / "eval" / "routes.jsonl"), "summary": summarize(results)}


def report(cfg: DictConfig, out: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Table 2 layout (Markdown + JSON + plots) and one video (report.video_formats) per town."""
    rep = out / "report"
    results = load_results(res["evaluate"]["routes_jsonl"])
    paths = write_report(results, rep, title=str(cfg.report.title), notes=notes(cfg, res),
                         reference=reference_results(results))
    videos = {}
    if cfg.report.video:
        final = final_policy(cfg, res)
        vqvae = eval_vqvae(res, final)
        policy = load_policy(final["checkpoint"], str(cfg.method))
        cap = cfg.report.video_max_steps or cfg.eval.max_steps
        log = make_video_logger(str(cfg.logger), rep / "logs", f"report_{cfg.method}")
        try:
            for town in _towns(cfg.eval.towns):
                files = record_videos(policy, town, eval_route_seeds(town, 1)[0], rep / f"{cfg.method}_{town}",
                                      method=str(cfg.method), formats=list(cfg.report.video_formats),
                                      logger=log, vqvae=vqvae, max_steps=cap,
                                      env_options=env_options(cfg, res["collect"]["bev_size"]))
                videos[town] = {fmt: str(path) for fmt, path in files.items()}
        finally:
            close_logger(log)
    return {"markdown": str(paths["markdown"]), "json": str(paths["json"]), "videos": videos}
