"""Closed-loop evaluation throughput, side by side in one run, as ratios to the env's own rate.

What is timed (the same frames everywhere, so the ratios are costs, not different drives):

* ``env``: the gymnasium :class:`DrivingEnv` alone (``expert=True``), driving every route of
  the measurement with its own expert action (reset per route, stepped until its test ends):
  the cost floor of closed-loop evaluation (simulation, traffic, BEV, and the expert, which
  every row pays alike).
* ``batch=B`` (B in ``batches``): ``evaluate_policy`` of a full-size SEMI policy (``net``:
  ``paper``, ``SEMINet``'s own default, the MLP 16384 → 512 → 256 of the paper and table2's
  ``full`` preset; ``recipes``, the main job's default, ``SEMINetSection``: a conv stem, then
  256; n_s = 4) on a default-size VQ-VAE (``VQEncode`` + ``CatFrames`` on the env),
  B routes stepped together in one ``SerialEnv``, with ``batch_invariant=False`` (one
  encoder and one policy call for the batch; every row but ``invariant`` runs so). The policy's output is replaced by the
  expert's action after the network ran (``_ExpertAfterNet``), so every route drives exactly
  the frames of ``env`` (routes as long as real tests), and the ratio is what the policy, the encoder, TorchRL and the
  bookkeeping cost on top of the simulation (target: ≥ 0.8× the env's rate). Since the
  expert drives, "the same per-route results" checked below means the same frames driven, not
  the network's floats (those change with the row count: ``evaluation/invariant.py``).
* ``invariant``: batch ``invariant_batch`` (8, the recipes' default) with ``batch_invariant=True`` (each route encoded and
  acted on alone inside the batched step; the default of ``evaluate_policy`` and the recipes):
  what one-at-a-time floats cost.
* ``threads`` (> 1): the largest batch again with that many torch threads in-process (the
  main job's ``threads`` key): the simulation runs on one core, the network and encoder can
  use the second between steps; per-route results must equal the one-thread rows.
* ``workers``: the same with routes sharded over ``workers`` worker processes
  (``parallel=true``) at batch ``worker_batch``, against one such process (target: 2 ≥ 1.8× 1),
  wall time including the workers' start-up; ``startup_s`` is that start-up alone (a 1-frame
  evaluation on the same pool size). Workers fork from a forkserver that imports the libraries
  once per process, so the first pool's start-up (``first_pool_startup_s``, measured first) is
  reported apart from a later pool's.
* Where the time goes: every in-process row also reports the shares of its wall time spent
  inside the env, the VQ-VAE encoder and the network (``_Clock``), and the env's own seconds
  against the env-alone row's.
* ``ray`` (when ``ray=true`` and ray is installed): the same shards as Ray tasks on a local
  instance of ``workers`` CPUs, against the local processes.
* ``rows``: the main job's four rows (this policy, expert, zero, stop) on ``workers``
  processes, each row in its own pool (as the main job once ran them) against every row's shards in one
  pool (``evaluate_rows_local``, the main job's evaluate stage); both include the start-up, and
  the per-route results must be equal.

    python benchmarks/bench_eval.py                      # writes benchmarks/results/bench_eval.*
    python benchmarks/bench_eval.py routes=4 max_steps=30 batches=[1,2] out=runs/bench   # quick
    python benchmarks/bench_eval.py variants=[rows] out=runs/bench_eval_rows   # rows only
    python benchmarks/bench_eval.py --help

Keys and defaults: ``BenchEvalConfig`` below.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
import torchrl  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402

from semi_torchrl.envs.driving_env import DrivingEnv  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.evaluate import evaluate_policy, evaluate_rows_local  # noqa: E402
from semi_torchrl.modules.policy import SEMINet  # noqa: E402
from semi_torchrl.modules.transforms import VQEncode  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig  # noqa: E402
from semi_torchrl.pipeline.config import SEMINetSection  # noqa: E402
from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402

VARIANTS = ("batches", "threads", "workers", "rows", "invariant")
NETS = ("paper", "recipes")
RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass
class BenchEvalConfig:
    town: str = "central"  # the training town
    routes: int = 16  # evaluation routes driven per measurement
    max_steps: int = 300  # frame cap per route
    batches: list[int] = field(default_factory=lambda: [1, 4, 16])  # routes stepped together
    workers: int = 2  # processes of the sharded measurement (vs 1)
    worker_batch: int = 8  # batch inside each worker
    ray: bool = False  # also time the Ray path (needs `pip install -e .[ray]`)
    # also time the largest batch with this many torch threads in-process (the main job's
    # `threads` key; 0: skip): the env steps on one core, the network can use both between steps
    threads: int = 2
    # the batch of the `invariant` row (8: the recipes' eval.batch, what the main job runs)
    invariant_batch: int = 8
    out: str | None = None  # results folder (null: benchmarks/results)
    # the policy's network: paper (SEMINet's default MLP, table2 full) | recipes (the main job's)
    net: str = "paper"
    # which measurements beside `env` (the env alone, always): batches, threads, workers, rows,
    # invariant (not in the default list: its own results file, bench_eval_invariant.md)
    variants: list[str] = field(default_factory=lambda: ["batches", "threads", "workers", "rows"])
    # where the encoder and the network run (evaluate_policy's device): cpu | cuda | cuda:N
    device: str = "cpu"


class _ExpertAfterNet(nn.Module):
    """Runs the full SEMI network, then drives the expert's action (same frames as ``env``)."""

    def __init__(self, net: SEMINet) -> None:
        super().__init__()
        self.net = net
        self.in_shape = net.in_shape  # evaluate_policy reads n_s and checks shapes from it

    def forward(self, latent: torch.Tensor, speed: torch.Tensor, expert_action: torch.Tensor) -> torch.Tensor:
        t = time.perf_counter()
        out = self.net(latent, speed)
        if out.is_cuda:  # the kernels are queued: the network's time is when they have run
            torch.cuda.synchronize(out.device)
        CLOCK.s["net"] += time.perf_counter() - t
        return expert_action.to(out.dtype) + 0.0 * out


def make_bench_policy(vqvae: VQVAE, bev: int = 64, net: str = "paper") -> TensorDictModule:
    if net not in NETS:
        raise ValueError(f"net: unknown {net!r}; valid: {', '.join(NETS)}")
    with torch.no_grad():
        d, h, w = vqvae.encode(torch.zeros(1, 3, bev, bev)).shape[1:]
    kwargs = dataclasses.asdict(SEMINetSection()) if net == "recipes" else {}
    model = SEMINet((d, h, w), n_s=4, **kwargs)
    return TensorDictModule(_ExpertAfterNet(model).eval(), in_keys=["latent", "speed", "expert_action"],
                            out_keys=["action"])


def bench_env(town: str, seeds: Sequence[int], max_steps: int) -> tuple[int, float]:
    """(frames, seconds) of DrivingEnv alone on every route, driven by its expert."""
    env = DrivingEnv(town, max_steps=max_steps, expert=True)
    frames, start = 0, time.perf_counter()
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        while True:
            obs, _, term, trunc, _ = env.step(obs["expert_action"])
            frames += 1
            if term or trunc:
                break
    return frames, time.perf_counter() - start


class _Clock:
    """Seconds spent in this process inside the env (``DrivingEnv.step`` / ``reset``), the
    VQ-VAE encoder (``VQEncode.encode``) and the network (``_ExpertAfterNet``'s ``SEMINet``).

    Why: where batched evaluation's time goes must be known before anything is changed; the
    in-process rows report each share of their wall time, and the env's own seconds against
    the env-alone row's (interleaving ``batch`` routes makes the simulation itself slower).
    Worker rows run in other processes, so they get no shares.
    """

    KEYS = ("env", "encoder", "net")

    def __init__(self) -> None:
        self.s = dict.fromkeys(self.KEYS, 0.0)

    def wrap(self, owner: type, name: str, key: str) -> None:
        fn = getattr(owner, name)

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.s[key] += time.perf_counter() - t

        setattr(owner, name, timed)

    def shares(self, wall: float, env_alone_s: float | None = None) -> dict:
        out = {f"{k}_share": v / wall for k, v in self.s.items()}
        out["rest_share"] = 1.0 - sum(out.values())
        if env_alone_s:
            out["env_vs_alone"] = self.s["env"] / env_alone_s
        return out


CLOCK = _Clock()


def _install_clock() -> None:
    """Wrap the env and the encoder once, from ``main`` (importing this module patches nothing)."""
    if not getattr(DrivingEnv.step, "_bench_eval_clock", False):
        for owner, name, key in ((DrivingEnv, "step", "env"), (DrivingEnv, "reset", "env"),
                                 (VQEncode, "encode", "encoder")):
            CLOCK.wrap(owner, name, key)
        DrivingEnv.step._bench_eval_clock = True


def _timed(**kw) -> tuple[int, float, list]:
    CLOCK.s = dict.fromkeys(CLOCK.KEYS, 0.0)
    start = time.perf_counter()
    res = evaluate_policy(**kw)
    sec = time.perf_counter() - start
    if any(r.failed for r in res):
        raise RuntimeError(f"a route failed: {[r.reason for r in res if r.failed][:3]}")
    return sum(r.frames for r in res), sec, res


def bench_rows(kw: dict, workers: int, batch: int, env_rate: float) -> list[dict]:
    """The main job's four rows, each in its own pool, then all in one pool (same routes)."""
    rows = [kw, *({**kw, "policy": None, "method": m, "vqvae": None, "env_options": {}}
                  for m in ("expert", "zero", "stop"))]
    rows = [{**r, "parallel": True, "num_workers": workers, "batch": batch} for r in rows]
    start = time.perf_counter()
    each = [x for r in rows for x in evaluate_policy(**r)]
    s_each = time.perf_counter() - start
    start = time.perf_counter()
    one = evaluate_rows_local(rows)
    s_one = time.perf_counter() - start
    if [r.to_dict() for r in one] != [r.to_dict() for r in each]:
        raise RuntimeError("one pool gave other per-route results than a pool per row")
    n = sum(r.frames for r in one)
    return [{"run": f"4 rows, a pool of {workers} per row, batch={batch}", "frames": n, "seconds": s_each,
             "frames_s": n / s_each, "vs_env": n / s_each / env_rate},
            {"run": f"4 rows in one pool of {workers}, batch={batch}", "frames": n, "seconds": s_one,
             "frames_s": n / s_one, "vs_env": n / s_one / env_rate, "vs_pool_per_row": s_each / s_one}]


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_eval", argv, schema=BenchEvalConfig)
    args: BenchEvalConfig = OmegaConf.to_object(cfg)
    out = Path(args.out) if args.out else RESULTS
    _install_clock()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vqvae = VQVAE(VQVAEConfig()).eval()
    policy = make_bench_policy(vqvae, net=args.net)
    seeds = eval_route_seeds(args.town, args.routes)
    kw = dict(policy=policy, method="semi", towns=[args.town], num_routes=args.routes,
              max_steps=args.max_steps, vqvae=vqvae, env_options={"expert": True}, batch_invariant=False,
              device=args.device)
    evaluate_policy(**{**kw, "num_routes": 1, "max_steps": 5})  # warm caches (maps, kernels)
    frames, sec = bench_env(args.town, seeds, args.max_steps)
    env_rate = frames / sec
    rows = [{"run": "env (DrivingEnv alone)", "frames": frames, "seconds": sec, "frames_s": env_rate,
             "vs_env": 1.0}]
    print(json.dumps(rows[-1]), flush=True)
    if unknown := set(args.variants) - set(VARIANTS):
        raise ValueError(f"variants: unknown {sorted(unknown)}; valid: {', '.join(VARIANTS)}")
    ref = None
    for b in args.batches if "batches" in args.variants else []:
        n, s, res = _timed(batch=int(b), **kw)
        if n != frames:
            raise RuntimeError(f"batch {b} drove {n} frames, the env alone {frames}")
        ref = ref or [r.to_dict() for r in res]
        if [r.to_dict() for r in res] != ref:
            raise RuntimeError(f"batch {b} gave other per-route results than batch {args.batches[0]}")
        rows.append({"run": f"evaluate_policy batch={b}", "frames": n, "seconds": s,
                     "frames_s": n / s, "vs_env": n / s / env_rate, **CLOCK.shares(s, sec)})
        print(json.dumps(rows[-1]), flush=True)
    if args.threads > 1 and "threads" in args.variants and ref is not None:
        b = max(args.batches)
        torch.set_num_threads(int(args.threads))
        try:
            n, s, res = _timed(batch=int(b), **kw)
        finally:
            torch.set_num_threads(1)
        if [r.to_dict() for r in res] != ref:
            raise RuntimeError(f"{args.threads} threads gave other per-route results than 1 thread")
        rows.append({"run": f"evaluate_policy batch={b}, {args.threads} torch threads", "frames": n,
                     "seconds": s, "frames_s": n / s, "vs_env": n / s / env_rate,
                     **CLOCK.shares(s, sec)})
        print(json.dumps(rows[-1]), flush=True)
    if "invariant" in args.variants and ref is not None:
        b = args.invariant_batch
        n, s, res = _timed(**{**kw, "batch": int(b), "batch_invariant": True})
        if [r.to_dict() for r in res] != ref:
            raise RuntimeError("batch_invariant drove other frames than the plain batch")
        rows.append({"run": f"evaluate_policy batch={b}, batch_invariant", "frames": n, "seconds": s,
                     "frames_s": n / s, "vs_env": n / s / env_rate, **CLOCK.shares(s, sec)})
        print(json.dumps(rows[-1]), flush=True)
    if any("env_share" in r for r in rows):
        # the host drifts by up to ~10 % within a run: a second env-alone pass brackets the
        # in-process rows (compare its rate with the first; the shares are free of it)
        f2, s2 = bench_env(args.town, seeds, args.max_steps)
        rows.append({"run": "env (DrivingEnv alone), again after the in-process rows", "frames": f2,
                     "seconds": s2, "frames_s": f2 / s2, "vs_env": f2 / s2 / env_rate})
        print(json.dumps(rows[-1]), flush=True)
    shard = {}
    startup = {}
    cold = None
    if "workers" in args.variants and args.workers > 1:
        # The first pool of a process also starts the workers' forkserver, which imports torch,
        # torchrl and highway-env once (evaluation.workers); every later pool forks from it.
        start = time.perf_counter()
        evaluate_policy(**{**kw, "num_routes": args.workers, "max_steps": 1}, parallel=True,
                        num_workers=args.workers, batch=1)
        cold = time.perf_counter() - start
    for w in (1, args.workers) if "workers" in args.variants else ():
        start = time.perf_counter()
        evaluate_policy(**{**kw, "num_routes": w, "max_steps": 1}, parallel=True, num_workers=w, batch=1)
        startup[w] = time.perf_counter() - start
        n, s, _ = _timed(batch=args.worker_batch, parallel=True, num_workers=w, **kw)
        shard[w] = n / s
        name = (f"{w} worker processes" if w > 1 else "in-process (num_workers=1)")
        rows.append({"run": f"{name}, batch={args.worker_batch}", "frames": n,
                     "seconds": s, "frames_s": n / s, "vs_env": n / s / env_rate,
                     "vs_1_worker": n / s / shard[1], "startup_s": startup[w],
                     # the same without the workers' start-up (a long evaluation's rate)
                     "vs_1_worker_after_startup": n / (s - startup[w]) / shard[1]})
        print(json.dumps(rows[-1]), flush=True)
    if "rows" in args.variants:
        rows += bench_rows(kw, args.workers, args.worker_batch, env_rate)
    if args.ray and shard:
        from semi_torchrl.distributed import RayOptions, evaluate_ray  # optional extra

        # the same shards as the local workers: one task per worker's stripe of routes
        opts = RayOptions(num_workers=args.workers, route_batch=-(-args.routes // args.workers))
        start = time.perf_counter()  # includes starting the local Ray instance
        res = evaluate_ray([{**kw, "batch": args.worker_batch}], options=opts)
        s = time.perf_counter() - start
        n = sum(r.frames for r in res)
        rows.append({"run": f"ray, {args.workers} CPUs, batch={args.worker_batch}", "frames": n,
                     "seconds": s, "frames_s": n / s, "vs_env": n / s / env_rate,
                     "vs_local_workers": n / s / shard[args.workers]})
        print(json.dumps(rows[-1]), flush=True)
    meta = {
        "command": "python benchmarks/bench_eval.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "torch": torch.__version__, "torchrl": torchrl.__version__, "python": platform.python_version(),
        "config": OmegaConf.to_container(cfg),
        "targets": {"batched vs_env": ">= 0.8", f"{args.workers} workers vs 1": ">= 1.8"},
        "first_pool_startup_s": cold,
    }  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_eval.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# bench_eval", "", f"Command: `{meta['command'].strip()}`  ",
        f"Machine: {meta['machine']}, torch {meta['torch']}, torchrl {meta['torchrl']}; "
        f"encoder and network on `{args.device}`"
        + (f" ({torch.cuda.get_device_name(torch.device(args.device))})" if args.device != "cpu" else ""), "",
        f"`{args.town}`, {args.routes} evaluation routes, cap {args.max_steps} frames, the same "
        f"{frames} frames in every row (the expert's action after a full-size SEMI network, "
        f"net={args.net}, + VQ-VAE encoder: see the module docstring)"
        + (", except the two `4 rows` runs, which drive the policy's, the expert's, zero's and stop's "
           f"routes ({rows[-1]['frames']} frames each)." if "rows" in args.variants else "."), "",
        "| run | frames/s | × env alone | × its reference | worker start-up (s) | × in-process after start-up |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        rel = r.get("vs_1_worker", r.get("vs_local_workers", r.get("vs_pool_per_row")))
        up = r.get("startup_s")
        steady = r.get("vs_1_worker_after_startup")
        lines.append(f"| {r['run']} | {r['frames_s']:.0f} | {r['vs_env']:.2f} | "
                     f"{'–' if rel is None else format(rel, '.2f')} | "
                     f"{'–' if up is None else format(up, '.1f')} | "
                     f"{'–' if steady is None else format(steady, '.2f')} |")
    lines += ["", "Targets: batched evaluation ≥ 0.8× the env alone; 2 workers ≥ 1.8× one. × its reference: "
              "a worker row against in-process (num_workers=1), the Ray row against the local worker "
              "processes, the one-pool row against a pool per row."]
    inproc = [r for r in rows if "env_share" in r]
    if inproc:
        lines += ["", "Where an in-process row's time goes (timed inside: `DrivingEnv.step`/`reset`, "
                  "`VQEncode.encode`, the network; rest: TorchRL, `SerialEnv`, `CatFrames`, the "
                  "route bookkeeping). Env time × alone: the env's own seconds in the row over the "
                  "env-alone row's, on the same frames: the env's slow-down inside the loop plus the "
                  "host's drift (compare the two env-alone rows). The env's share is the drift-free "
                  "measure of the target 'policy, encoding and bookkeeping cost ≤ 20 %' (≥ 80 %), as "
                  "bench_env's share is of its 10 %; it counts the env's in-loop slow-down as env.", "",
                  "| run | env | encoder | net | rest | env time × alone |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['run']} | {r['env_share']:.1%} | {r['encoder_share']:.1%} | "
                  f"{r['net_share']:.1%} | {r['rest_share']:.1%} | {r['env_vs_alone']:.2f} |"
                  for r in inproc]
    if cold is not None:
        lines += ["", f"Worker start-up: {cold:.1f} s for the first pool of the process (its forkserver imports "
                  "torch, torchrl and highway-env once), the column's value for each later pool."]
    (out / "bench_eval.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    run_recipe(main)
