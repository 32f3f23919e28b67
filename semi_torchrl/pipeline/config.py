"""Typed configs of every recipe and benchmark: the one source of defaults.

Why dataclasses registered in hydra's ConfigStore: a YAML preset then only *overrides*
(``recipes/configs/<recipe>/<preset>.yaml`` starts from ``/schema/<recipe>``), so a default
lives in exactly one place, an unknown key or a wrong type is refused by hydra before
anything runs, and ``--help`` lists every key with its default. Where a section configures a
library object, its fields and defaults are read off that object (``VQVAEConfig``,
``VQTrainConfig``, ``PolicyTrainConfig``, the policy nets' keyword defaults), so the library
and the recipes cannot disagree; the fields a stage fills in from the data (the input
shapes, the method, the seed, the codebook size) are left out of the YAML sections.
"""

from __future__ import annotations

import inspect
import typing
from dataclasses import MISSING, dataclass, field, fields, make_dataclass
from typing import Any

from semi_torchrl.data.collection import collect
from semi_torchrl.data.undersampling import BRAKE_THRESHOLD, STEER_THRESHOLD
from semi_torchrl.distributed.ray import RayOptions
from semi_torchrl.modules.policy import CNNNet, SEMINet
from semi_torchrl.modules.vqvae import VQVAEConfig
from semi_torchrl.pipeline.ranges import RANGES
from semi_torchrl.trainers.bc import PolicyTrainConfig
from semi_torchrl.trainers.vqvae import VQTrainConfig

__all__ = [
    "CollectSection", "DataSection", "RaySection", "UndersampleSection", "VQVAESection", "PolicySection",
    "DaggerSection", "EvalSection", "ReportSection", "SemiBCConfig", "CollectConfig", "TrainVQVAEConfig",
    "TrainPolicyConfig", "EvaluateConfig", "SummarizeConfig", "ShowTownsConfig", "TeleopConfig",
]


def _subset(cls: type, name: str, drop: tuple[str, ...]) -> type:
    """A dataclass with ``cls``'s fields and defaults minus ``drop`` (filled in by a stage)."""
    hints = typing.get_type_hints(cls)
    spec = []
    for f in fields(cls):
        if f.name in drop:
            continue
        default = (field(default_factory=f.default_factory) if f.default_factory is not MISSING
                   else field(default=f.default))
        spec.append((f.name, hints[f.name], default))
    cls_ = make_dataclass(name, spec)
    cls_.__module__ = __name__  # for pickling and hydra's error messages
    return cls_


def _kw(fn: Any, name: str) -> Any:
    """A keyword default of a library callable (lists for sequences: OmegaConf's type)."""
    d = inspect.signature(fn).parameters[name].default
    return list(d) if isinstance(d, tuple) else d


# ----------------------------------------------------------------------- shared sections
VQVAEModelSection = _subset(VQVAEConfig, "VQVAEModelSection", ())
VQTrainSection = _subset(VQTrainConfig, "VQTrainSection", ("seed", "vqvae"))
PolicyTrainSection = _subset(PolicyTrainConfig, "PolicyTrainSection",
                             ("method", "seed", "num_codes", "policy"))
# ``ray``: where backend=ray runs (semi_torchrl.distributed.RayOptions: address, num_workers,
# num_cpus_per_worker, route_batch, max_retries, start_timeout_s, num_gpus_per_worker)
RaySection = _subset(RayOptions, "RaySection", ())


@dataclass
class VQVAESection:
    """``vqvae``: the model (Eq. 1 network) and its training loop."""

    model: VQVAEModelSection = field(default_factory=VQVAEModelSection)  # type: ignore[valid-type]
    train: VQTrainSection = field(default_factory=VQTrainSection)  # type: ignore[valid-type]


@dataclass
class SEMINetSection:
    """SEMIPolicy kwargs (latent methods); latent_shape and n_s come from the data."""

    # The recipes' net: SEMINet with a conv stem over the latent grid (the paper's MLP compressor:
    # `policy.net.conv=[] policy.net.compressor=[512,256]`, the paper preset). With DAgger it drives
    # better (central DS 45.8 vs the MLP's 33.2 after one round), trains ~3x faster; BC alone stalls.
    compressor: list[int] = field(default_factory=lambda: [256])
    head_hidden: list[int] = field(default_factory=lambda: _kw(SEMINet, "head_hidden"))
    conv: list[int] = field(default_factory=lambda: [64, 64])  # conv stem widths ([]: none, the MLP over 16k inputs)
    use_speed: bool = _kw(SEMINet, "use_speed")
    speed_scale: float = _kw(SEMINet, "speed_scale")
    # sigmoid | clamp (straight-through; modules/policy.py). clamp: the seed-1 main job's round-2
    # policy retrained with 3 seeds drove central DS 67.6 (sigmoid 51.5), 67.2 on validation (49.9);
    # median cruise brake 0.009 (0.037); benchmarks/results/evidence_clamp_heads.md
    head_output: str = "clamp"


@dataclass
class CNNNetSection:
    """CNNPolicy kwargs (method=cnn); image_size comes from the data."""

    channels: list[int] = field(default_factory=lambda: _kw(CNNNet, "channels"))
    compressor: list[int] = field(default_factory=lambda: _kw(CNNNet, "compressor"))
    head_hidden: list[int] = field(default_factory=lambda: _kw(CNNNet, "head_hidden"))
    use_speed: bool = _kw(CNNNet, "use_speed")
    speed_scale: float = _kw(CNNNet, "speed_scale")
    head_output: str = "clamp"  # as the latent methods' (one recipe for every method; SEMINetSection)


@dataclass
class PolicySection:
    """``policy``: the nets of the latent methods and of the CNN baseline, and BC training."""

    net: SEMINetSection = field(default_factory=SEMINetSection)
    cnn: CNNNetSection = field(default_factory=CNNNetSection)
    train: PolicyTrainSection = field(default_factory=PolicyTrainSection)  # type: ignore[valid-type]


@dataclass
class PerturbSection:
    """``collect.perturb``: recovery perturbations of the executed action (``data/dart.py``)."""

    # 0.01 (10 % of frames perturbed): SEMI in `central`, 2 seeds x 10 routes, DS 27.2 -> 35.6 and
    # 18 -> 13 collided routes; 0.02 crawled (8 km/h); docs/DESIGN.md, "Expert and data"
    prob: float = 0.01  # chance per frame that one starts (0: off)
    steps: int = 10  # frames each lasts (2 s at 5 Hz)
    throttle: float = 0.5  # added to the expert's throttle meanwhile (the brake is released)
    steer: float = 0.0  # pushed onto the steer meanwhile, the sign drawn per perturbation
    brake: float = 0.0  # > 0: half the perturbations hold the car back (throttle 0, brake >= this)


@dataclass
class CollectSection:
    """Expert demonstrations (``semi_torchrl.data.collect``)."""

    # 40k in 250-frame episodes vs 20k in 500: SEMI in `central` DS 32.8 -> 40.9 (3 seeds), no
    # train/held-out gap (0.09 / 0.09, was 0.06 / 0.14); docs/DESIGN.md, "More and shorter episodes"
    frames: int = 40_000  # at least this many frames (whole episodes); ~3.6 min with 2 workers
    towns: list[str] = field(default_factory=lambda: ["central"])  # training town(s)
    seed: int = 0  # collection seed (evaluation seeds are refused)
    num_workers: int = 2  # collector processes; the data do not depend on it
    # Measured (16k frames, 3 routes/town): SEMI avg timesteps 42 (noise 0) -> 85 (noise 0.1).
    noise: float = 0.1  # DART std of the executed action (labels stay the expert's): recovery data
    # recovery perturbations (data/dart.py): brake released + throttle added for `steps` frames
    perturb: PerturbSection = field(default_factory=PerturbSection)
    # shorter episodes than a test's 2500 frames: more starts, routes and traffic draws per dataset
    episode_len: int | None = _kw(collect, "episode_len")  # frames per episode at most (null: the town cap)
    env_options: dict[str, Any] = field(default_factory=dict)  # more make_env options (not max_steps)


@dataclass
class UndersampleSection:
    """Rare-event undersampling (§3.3): rare = brake > brake_threshold or |steer| > steer_threshold."""

    brake_threshold: float = BRAKE_THRESHOLD
    steer_threshold: float = STEER_THRESHOLD  # 0.4: binds at 1 : 3 in central (data/undersampling.py)
    abundant_per_rare: float = 3.0  # paper: rare : abundant = 1 : 3
    # braking frames repeated until cruising : braking <= this (null: off; data/undersampling.py)
    brake_abundant_per_rare: float | None = None


@dataclass
class DataSection:
    val_fraction: float = 0.1  # the last 10 % of the episodes are held out for validation
    undersample: UndersampleSection | None = field(default_factory=UndersampleSection)  # null: off
    # keep | release: brake label 0 where the car stands still (same next state; data/labels.py)
    standstill_brake: str = "keep"
    # 1: the expert's recorded pedals; k > 1: throttle and brake labels averaged over the next
    # k frames of the episode (steer kept; data/labels.py, an option: not the paper's label)
    pedal_horizon: int = 1


@dataclass
class DaggerSection:
    """DAgger rounds after BC (``pipeline/dagger.py``): the policy drives collection-seed
    episodes, the expert labels them, the next policy trains on them + the dataset. Not the
    paper's method (pure BC: ``rounds: 0``, the paper preset)."""

    # conv-stem SEMI in central, 3 seeds x 10 routes: DS 20.2 (0 rounds), 45.8 (1); docs/DESIGN.md
    rounds: int = 2  # DAgger rounds after BC (0: behaviour cloning alone, the paper's method)
    frames: int = 10_000  # policy-driven frames per round (whole episodes)
    seed: int = 1000  # round r drives the episodes of collection seed `seed + r` (never an eval route)
    episode_len: int = 250  # frames per policy-driven episode at most
    num_workers: int = 2  # collector processes driving the policy; the data do not depend on it
    # which policy is evaluated (pipeline/select.py): last = the last round's; drive = the best of
    # BC and every round by driving score on select_routes validation routes of the training town,
    # run as evaluation runs (a main job's last round once drove worst of three: 22.1 vs 41.2)
    select: str = "drive"
    select_routes: int = 10  # validation routes per training town (eval.max_steps frames each at most)
    select_seed: int = 2000  # their collection seed: never an eval route, nor a round's or the dataset's
    # more candidates (pipeline/rounds.py): the last round's policy retrained on its data with each
    # of these seeds (~76 s each + its validation drive): the seed alone moves a policy by ~25 DS
    # points (central 63.3 / 74.6 / 65.0 for three seeds of one round-2 dataset); [] = none
    select_seeds: list[int] = field(default_factory=list)  # e.g. [11, 12]: the last round retrained, more candidates


@dataclass
class EvalSection:
    """Closed-loop evaluation (``semi_torchrl.evaluation.evaluate_policy``)."""

    towns: list[str] | None = None  # null: every evaluation town
    num_routes: int = 10  # paper: 10 pre-computed routes per town
    # later routes are ones no default was tuned on (docs/tuning.md); backend=local only past 0
    first_route: int = 0  # routes first_route .. first_route + num_routes - 1 of each town
    max_steps: int | None = 300  # episode cap per route (null: each town's own cap)
    expert: bool = True  # the privileged expert row (upper bound; route completion's reference)
    zero: bool = True  # the zero-action row (the floor a policy must beat)
    stop: bool = True  # the full-brake row (never crashes: what the paper's metrics reward)
    batch: int = 8  # routes stepped together in one SerialEnv (one encoder + policy call per step)
    batch_invariant: bool = True  # each route encoded/acted on alone: results independent of batch/workers/resume
    parallel: bool = True  # shard the routes over num_workers processes (each batched)
    num_workers: int = 2
    threads: int = 1  # torch threads while evaluating (the env is the bottleneck)
    device: str = "cpu"  # cpu | cuda | cuda:N: where the encoder and the policy run (the simulator: the CPU)
    env_options: dict[str, Any] = field(default_factory=dict)


@dataclass
class ReportSection:
    title: str = "SEMI behaviour cloning on the town suite (paper Table 2 layout)"
    video: bool = True  # one video per town of the trained policy (route 0)
    video_formats: list[str] = field(default_factory=lambda: ["gif", "mp4"])  # gif | mp4 (mp4: pip install semi-torchrl[video])
    video_max_steps: int | None = None  # null: eval.max_steps


@dataclass
class _Run:
    """Keys every training recipe has."""

    seed: int = 0  # training seed (VQ-VAE and policy); also the evaluation seed label
    # torch threads for training (VQ-VAE, encoding, BC; the process trains alone). 2 on a 2-core
    # box: 1.72x VQ-VAE images/s, 1.83x BC steps/s over 1 (benchmarks/results/bench_train.md).
    # Set 1 when several runs share the cores. Evaluation has its own `eval.threads`.
    threads: int = 2
    progress: bool = True  # tqdm bars
    logger: str = "csv"  # csv | tensorboard | wandb | mlflow | none (under <stage>/logs/; report videos too)
    plugins: list[str] = field(default_factory=list)  # modules to import first: their towns and methods (docs/extending.md)


# ----------------------------------------------------------------------- recipes
@dataclass
class SemiBCConfig(_Run):
    """The main job: collect -> vqvae -> encode -> policy -> evaluate -> report."""

    out_dir: str = "runs/semi_bc"  # one directory per run
    dataset_dir: str | None = None  # an existing dataset to reuse (collect then only checks it)
    vqvae_checkpoint: str | None = None  # an existing vqvae.pt to reuse (the vqvae stage then only checks it)
    method: str = "semi"  # a key of semi_torchrl.methods.METHODS
    n_s: int = 4  # frames per sequence (Table 1 Sequence_length); single-frame methods use 1
    bev_size: int = 64  # BEV pixels (collection and evaluation)
    backend: str = "local"  # local | ray: collect and evaluate on a Ray cluster (pip install -e .[ray]); same results
    ray: RaySection = field(default_factory=RaySection)  # type: ignore[valid-type]
    collect: CollectSection = field(default_factory=CollectSection)
    data: DataSection = field(default_factory=DataSection)
    vqvae: VQVAESection = field(default_factory=VQVAESection)
    policy: PolicySection = field(default_factory=PolicySection)
    dagger: DaggerSection = field(default_factory=DaggerSection)
    eval: EvalSection = field(default_factory=EvalSection)
    report: ReportSection = field(default_factory=ReportSection)


@dataclass
class CollectConfig(CollectSection):
    """recipes/collect.py: the collect section at the top level, plus its outputs."""

    out_dir: str = "data/central_20k"  # dataset.json + storage/ + contact_sheet.png
    progress: bool = True
    contact_sheet: int = 16  # frames in contact_sheet.png (0: none)
    threads: int = 1
    backend: str = "local"  # local | ray: collect on a Ray cluster (pip install -e .[ray]); same dataset
    ray: RaySection = field(default_factory=RaySection)  # type: ignore[valid-type]


@dataclass
class TrainVQVAEConfig(_Run):
    dataset_dir: str = "???"  # required: a dataset written by semi_torchrl.data.collect
    out_dir: str = "runs/vqvae"  # vqvae.pt, reconstructions.png, logs/
    val_fraction: float = 0.1  # the last 10 % of the episodes held out (validation, figures)
    vqvae: VQVAESection = field(default_factory=VQVAESection)


@dataclass
class TrainPolicyConfig(_Run):
    dataset_dir: str = "???"  # required: a dataset written by semi_torchrl.data.collect
    vqvae: str | None = None  # VQ-VAE checkpoint (train_vqvae's vqvae.pt); not for pixel methods
    method: str = "semi"
    n_s: int = 4
    out_dir: str = "runs/policy"  # policy_<method>.pt, figures, logs/, latents/
    latents_dir: str | None = None  # the encoded-dataset cache (null: <out_dir>/latents)
    data: DataSection = field(default_factory=DataSection)
    policy: PolicySection = field(default_factory=PolicySection)


@dataclass
class EvaluateConfig:
    checkpoints: list[str] = field(default_factory=list)  # policy_<method>.pt files
    plugins: list[str] = field(default_factory=list)  # modules to import first: their towns and methods (docs/extending.md)
    labels: list[str] | None = None  # row names, one per checkpoint (default: the method)
    vqvae: Any | None = None  # one VQ-VAE path, or a list aligned with checkpoints
    towns: list[str] | None = None  # null: every evaluation town
    num_routes: int = 10  # routes per town (paper: 10)
    first_route: int = 0  # routes first_route .. first_route + num_routes - 1 (docs/tuning.md)
    max_steps: int | None = None  # episode cap; null: each town's own cap (paper: 2500)
    expert: bool = False  # add the privileged expert row (upper bound; route completion's reference)
    zero: bool = False  # add the zero-action row (the floor a policy must beat)
    stop: bool = False  # add the full-brake row (never crashes: what the paper's metrics reward)
    confounded: bool = False  # brake-light confounder in the BEV
    density: float = 1.0  # traffic density multiplier
    bev_size: int | None = None  # null: inferred from each policy
    env_options: dict[str, Any] = field(default_factory=dict)
    batch: int = 8  # routes stepped together in one SerialEnv
    batch_invariant: bool = True  # each route encoded/acted on alone (evaluation/invariant.py)
    parallel: bool = False  # shard the routes over num_workers processes (each batched)
    num_workers: int = 2
    backend: str = "local"  # local | ray: evaluate on a Ray cluster (pip install -e .[ray]); same results
    ray: RaySection = field(default_factory=RaySection)  # type: ignore[valid-type]
    retry_failed: bool = False  # re-run routes recorded as failed in routes.jsonl
    video: bool = True  # one video per town of the first row's policy (route 0)
    video_formats: list[str] = field(default_factory=lambda: ["gif", "mp4"])  # gif | mp4 (mp4: pip install semi-torchrl[video])
    video_max_steps: int | None = None  # null: max_steps
    plots: bool = False  # also draw <metric>.png (0.75 s of matplotlib; report.md has the numbers)
    threads: int = 1
    device: str = "cpu"  # cpu | cuda | cuda:N: where the encoder and the policy run (the simulator: the CPU)
    out_dir: str = "outputs/evaluate"
    title: str = "Closed-loop evaluation (paper Table 2 layout)"


@dataclass
class SummarizeConfig:
    dataset_dir: str = "???"  # required: a dataset written by recipes/collect.py
    json: bool = False  # print the summary as JSON
    brake_threshold: float = field(default_factory=lambda: BRAKE_THRESHOLD)  # rare: brake above
    steer_threshold: float = field(default_factory=lambda: STEER_THRESHOLD)  # rare: |steer| above
    contact_sheet: str | None = None  # also write a grid of random frames to this PNG
    n: int = 16  # frames in the contact sheet
    verify: str = "full"  # check the files against their commits' hashes: full (every block), cheap, none


@dataclass
class ShowTownsConfig:
    out_dir: str = "docs/images"  # map_<town>.png and bev_<town>.png per town, bev_confounded.png
    towns: list[str] | None = None  # null: every evaluation town
    maps: bool = True  # the whole-map drawings (matplotlib) with the evaluation routes
    num_routes: int = 10  # evaluation routes drawn per map
    route_m: float = 400.0  # metres of each route drawn (routes chain destinations without end)
    frames: int = 5  # BEV frames per strip
    every: int = 12  # policy steps between two frames of a strip (12: 2.4 s at 5 Hz)


@dataclass
class TeleopConfig:
    town: str = "central"
    out_dir: str = "data/teleop"  # same dataset format as recipes/collect.py
    frames: int = 2000
    seed: int = 0  # collection seed (evaluation seeds are refused)
    scale: int = 8  # window pixels per BEV pixel
    bev_size: int = 64


for _schema in (_Run, CollectConfig, EvaluateConfig, SummarizeConfig, ShowTownsConfig, TeleopConfig):
    _schema.RANGES = RANGES  # compose_config checks every number against it before anything runs
# table2's schema and the registry of every schema: pipeline/recipe_configs.py
