"""The town simulation's own cost: today's env code against the code it replaced, side by side.

Session 27 made the env step cheaper without changing a single bit of its states:

* ``TownRoad.step`` pre-filters highway-env's pairwise collision checks with one vectorised
  distance test (highway-env's ``Road.step`` makes n²/2 Python calls, each rejecting most pairs
  by that same test);
* ``prediction.conflict_in_window`` computes the disc distances of the time pairs within the
  window only, with squared distances, instead of the full ``[..., T, T, 3, 3]`` array of norms;
* ``TrafficVehicle._gap_in_path`` tests all nearby cars at once;
* ``TownRoad.neighbour_vehicles`` builds each lane's search roads once;
* the BEV looks its two grids up with one index, draws only the cars that can reach a pixel
  (a rectangle test instead of a circle around the view), and gathers the palette channels-first;
* session 29: the traffic's IDM ``act`` / ``acceleration`` and lane-keeping
  ``steering_control`` clip scalars with ``min``/``max`` instead of ``np.clip``
  (``envs/exact_control.py``; the ``previous`` code then is session 26's traffic with
  highway-env's own methods).

This script drives each town's route with the expert (``DrivingEnv(expert=True)``: the env and
the expert, what collection pays; evaluation pays the same traffic without the expert) with the
``previous`` code patched in and with today's ``current`` code, alternately ``reps`` times, and
reports ms per step and their ratio. Every run hashes every observation: the two variants must
give the same hash, or the script fails (the speed-up would not be the same simulation).

    python benchmarks/bench_sim.py                  # writes benchmarks/results/bench_sim.*
    python benchmarks/bench_sim.py towns=[central] steps=100 reps=2 out=/tmp/b

Keys and defaults: ``BenchSimConfig`` below. Times are the process's CPU time
(``time.process_time``), less sensitive to a shared host than wall time (both in the JSON).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from highway_env.road.lane import CircularLane, SineLane, StraightLane  # noqa: E402
from highway_env.road.regulation import RegulatedRoad  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.controller import ControlledVehicle  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402
from semi_torchrl.envs import bev, traffic  # noqa: E402
from semi_torchrl.envs import expert as expert_mod  # noqa: E402
from semi_torchrl.envs.driving_env import DrivingEnv  # noqa: E402
from semi_torchrl.envs.exact_control import ExactClipIDM  # noqa: E402
from semi_torchrl.envs.exact_lanes import ExactCircularLane, ExactSineLane, ExactStraightLane  # noqa: E402
from semi_torchrl.envs.prediction import BODY_RADIUS, body_discs  # noqa: E402
from semi_torchrl.envs.towns import eval_towns  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass
class BenchSimConfig:
    towns: list[str] = field(default_factory=eval_towns)  # towns to drive
    steps: int = 300  # policy steps per drive (fewer when the expert's test ends before)
    seed: int = 1  # the route (a collection seed)
    reps: int = 5  # previous / current alternated this many times; medians reported
    out: str | None = None  # results folder (null: benchmarks/results)


def previous_conflict_in_window(p1, h1, p2, h2, times, window, margin=0.3):
    """Session 26's ``conflict_in_window``: the definition, every disc pair at every time pair."""
    a, b = body_discs(p1, h1), body_discs(p2, h2)
    d = np.linalg.norm(a[..., :, None, :, None, :] - b[..., None, :, None, :, :], axis=-1)
    close = (d < 2 * BODY_RADIUS + margin).any(axis=(-1, -2))
    near_t = np.abs(times[:, None] - times[None, :]) <= window + 1e-9
    return (close & near_t).any(-1)


def previous_gap_in_path(self, lane0, s0):
    """Session 26's ``TrafficVehicle._gap_in_path``: one nearby car at a time."""
    near = [v for v in self.road.vehicles if v is not self and np.abs(v.position - self.position).max() < 20.0]
    if not near:
        return None
    ahead = traffic.along_lanes(self.planned, s0, np.arange(1.0, 16.0))
    best = None
    for v in near:
        d = np.linalg.norm(ahead[:, None] - body_discs(v.position, np.asarray(v.heading))[None], axis=-1).min(1)
        hit = np.nonzero(d < 2.2)[0]
        if len(hit):
            g = float(hit[0] + 1.0) - self.LENGTH / 2 - BODY_RADIUS
            best = g if best is None else min(best, g)
    return best


def previous_lookup(self, points):
    """Session 26's ``WorldGrid.lookup``: boolean-mask indexing, one index per grid."""
    idx = np.floor((points - self.origin) / self.resolution).astype(np.int64)
    nx, ny = self.cells.shape
    ok = (idx[..., 0] >= 0) & (idx[..., 0] < nx) & (idx[..., 1] >= 0) & (idx[..., 1] < ny)
    out = np.zeros(points.shape[:-1], np.uint8)
    out[ok] = self.cells[idx[..., 0][ok], idx[..., 1][ok]]
    return out


def previous_boxes_mask(self, ego, boxes):
    """Session 26's ``BEVRasteriser._boxes_mask``: every car within a circle around the view."""
    if not boxes:
        return np.zeros((self.size, self.size), bool)
    if not hasattr(self, "_view_radius"):
        self._view_radius = float(np.hypot(self.forward, self.right).max()) + 6.0
    b = np.array([(v.x, v.y, v.heading, v.length, v.width) for v in boxes], float)
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    dx, dy = b[:, 0] - ego.x, b[:, 1] - ego.y
    f, r = dx * c + dy * s, -dx * s + dy * c
    near = np.hypot(f, r) < self._view_radius
    if not near.any():
        return np.zeros((self.size, self.size), bool)
    f, r, b = f[near], r[near], b[near]
    dh = b[:, 2] - ego.heading
    df, dr = self.forward[None] - f[:, None, None], self.right[None] - r[:, None, None]
    cd, sd = np.cos(dh)[:, None, None], np.sin(dh)[:, None, None]
    along, across = df * cd + dr * sd, -df * sd + dr * cd
    return ((np.abs(along) <= b[:, 3, None, None] / 2) & (np.abs(across) <= b[:, 4, None, None] / 2)).any(0)


def previous_classes(self, ego, others, brake_light=False):
    """Session 26's ``BEVRasteriser.classes``: the static and route grids looked up apart."""
    pts = self.world_points(ego.x, ego.y, ego.heading)
    cls = self.static.lookup(pts)
    if self.route is not None:
        cls[(self.route.lookup(pts) == bev.ROUTE) & (cls == bev.ROAD)] = bev.ROUTE
    cls[self._boxes_mask(ego, others)] = bev.VEHICLE
    half_l, half_w = ego.length / 2, ego.width / 2
    cls[(np.abs(self.forward) <= half_l) & (np.abs(self.right) <= half_w)] = bev.EGO
    if brake_light:
        depth = max(1.0, 2 * self.mpp)
        cls[(self.forward < -half_l + 1e-9) & (self.forward >= -half_l - depth)
            & (np.abs(self.right) <= half_w + self.mpp)] = bev.BRAKE_LIGHT
    return cls


def previous_render(self, ego, others, brake_light=False):
    """Session 26's ``BEVRasteriser.render``: the palette gathered [H, W, 3], then transposed."""
    return np.ascontiguousarray(bev.PALETTE[self.classes(ego, others, brake_light)].transpose(2, 0, 1))


_PREVIOUS = {  # (owner, attribute): session 26's code
    # session 29: highway-env's own IDM / lane-keeping methods, with np.clip on scalars
    (ExactClipIDM, "act"): IDMVehicle.act,
    (ExactClipIDM, "acceleration"): IDMVehicle.acceleration,
    (ExactClipIDM, "steering_control"): ControlledVehicle.steering_control,
    # session 30: highway-env's own lane coordinates (np.dot, np.linalg.norm)
    (ExactStraightLane, "local_coordinates"): StraightLane.local_coordinates,
    (ExactSineLane, "local_coordinates"): SineLane.local_coordinates,
    (ExactCircularLane, "local_coordinates"): CircularLane.local_coordinates,
    (traffic.TownRoad, "step"): RegulatedRoad.step,
    (traffic, "conflict_in_window"): previous_conflict_in_window,
    (expert_mod, "conflict_in_window"): previous_conflict_in_window,
    (traffic.TrafficVehicle, "_gap_in_path"): previous_gap_in_path,
    (bev.WorldGrid, "lookup"): previous_lookup,
    (bev.BEVRasteriser, "_boxes_mask"): previous_boxes_mask,
    (bev.BEVRasteriser, "classes"): previous_classes,
    (bev.BEVRasteriser, "render"): previous_render,
}


@contextlib.contextmanager
def previous_code() -> Iterator[None]:
    """Session 26's code patched in: highway-env's own IDM and lane-keeping methods, lane
    coordinates and ``Road.step`` (through ``RegulatedRoad.step``), the full conflict test, one car at a time in the path test, the
    search roads rebuilt on every ``neighbour_vehicles`` call, and the BEV's lookups, car filter
    and palette as they were."""
    cached = traffic.TownRoad._search_offsets

    def rebuilt(self, lane_index):
        self._offsets.clear()
        return cached(self, lane_index)

    patches = {**_PREVIOUS, (traffic.TownRoad, "_search_offsets"): rebuilt}
    saved = {k: getattr(*k) for k in patches}
    for (owner, name), fn in patches.items():
        setattr(owner, name, fn)
    try:
        yield
    finally:
        for (owner, name), fn in saved.items():
            setattr(owner, name, fn)


def drive(town: str, seed: int, steps: int, policy: Callable[[dict], np.ndarray] | None = None,
          confounded: bool = False) -> dict:
    """The expert (or ``policy(obs)``) drives route ``seed``: CPU and wall ms per step, and a hash
    of every observation and of the crash flags of every car."""
    env = DrivingEnv(town, expert=True, max_steps=steps, confounded=confounded)
    obs, _ = env.reset(seed=seed)
    h = hashlib.sha256()
    n, cpu, wall = 0, 0.0, 0.0
    while True:
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        c0, w0 = time.process_time(), time.perf_counter()
        obs, _, term, trunc, _ = env.step(obs["expert_action"] if policy is None else policy(obs))
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        h.update(bytes(int(v.crashed) for v in env.sim.road.vehicles))
        n += 1
        if term or trunc:
            break
    return {"steps": n, "cpu_ms": 1e3 * cpu / n, "wall_ms": 1e3 * wall / n, "hash": h.hexdigest(),
            "env": env}


def bev_ms(env: DrivingEnv, poses: list, reps: int) -> dict[str, list[float]]:
    """The BEV alone on ``poses`` (the drive's ego and car boxes): CPU ms a frame, previous and
    current code alternately, ``reps`` times each."""
    out: dict[str, list[float]] = {"previous": [], "current": []}
    for _ in range(reps):
        for name in ("previous", "current"):
            with previous_code() if name == "previous" else contextlib.nullcontext():
                c0 = time.process_time()
                for ego, others in poses:
                    env.bev.render(ego, others)
                out[name].append(1e3 * (time.process_time() - c0) / len(poses))
    return out


def bench_town(town: str, seed: int, steps: int, reps: int) -> dict:
    runs: dict[str, list[dict]] = {"previous": [], "current": []}
    for _ in range(reps):  # alternating, so neither side always runs first
        with previous_code():
            runs["previous"].append(drive(town, seed, steps))
        runs["previous"][-1].pop("env")
        runs["current"].append(drive(town, seed, steps))
        env = runs["current"][-1].pop("env")  # the last one's traffic gives the BEV's poses
    hashes = {r["hash"] for rs in runs.values() for r in rs}
    if len(hashes) != 1:
        raise RuntimeError(f"{town}: the previous and current env code gave different states "
                           f"({len(hashes)} observation hashes over {2 * reps} drives)")
    row = {"town": town, "steps": runs["current"][0]["steps"], "hash": hashes.pop()}
    for name, rs in runs.items():
        row[f"{name}_cpu_ms"] = statistics.median(r["cpu_ms"] for r in rs)
        row[f"{name}_cpu_ms_reps"] = [r["cpu_ms"] for r in rs]
        row[f"{name}_wall_ms_reps"] = [r["wall_ms"] for r in rs]
    # Each rep's previous and current drives ran one after the other, so their ratio is free of
    # the host's drift between reps (rural's reps drifted by 40 % within one run, session 27).
    pairs = [p["cpu_ms"] / c["cpu_ms"] for p, c in zip(runs["previous"], runs["current"], strict=True)]
    row["speedup_reps"] = pairs
    row["speedup"] = statistics.median(pairs)
    row["speedup_of_medians"] = row["previous_cpu_ms"] / row["current_cpu_ms"]
    ego, others = env.vehicle_boxes()
    poses = [(type(ego)(ego.x + dx, ego.y, ego.heading + 0.01 * dx, ego.length, ego.width), others)
             for dx in np.linspace(-20.0, 20.0, 100)]
    bev = bev_ms(env, poses, reps)
    row["bev_previous_ms_reps"], row["bev_current_ms_reps"] = bev["previous"], bev["current"]
    row["bev_previous_ms"] = statistics.median(bev["previous"])
    row["bev_current_ms"] = statistics.median(bev["current"])
    row["bev_speedup"] = statistics.median(p / c for p, c in zip(bev["previous"], bev["current"], strict=True))
    row["bev_share"] = row["bev_current_ms"] / row["current_cpu_ms"]  # of today's step
    return row


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_sim", argv, schema=BenchSimConfig)
    args: BenchSimConfig = OmegaConf.to_object(cfg)
    if args.reps < 1 or args.steps < 1:
        raise ValueError(f"reps and steps must be >= 1, got reps={args.reps}, steps={args.steps}")
    out = Path(args.out) if args.out else RESULTS
    rows = []
    for town in args.towns:
        rows.append(bench_town(town, args.seed, args.steps, args.reps))
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()
                          if not k.endswith("_reps")}), flush=True)
    meta = {"command": "python benchmarks/bench_sim.py " + " ".join(sys.argv[1:]), "machine": machine(),
            "config": OmegaConf.to_container(cfg)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_sim.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# bench_sim", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}", "",
        f"The expert drives route seed {args.seed} of each town ({args.steps} steps at most), with the "
        f"previous (session 26) and the current env code (traffic and BEV) alternately, {args.reps}× each; medians of "
        "the CPU time per step (every rep, and wall times, in the JSON). Speed-up: the median over reps "
        "of previous / current within a rep (the two drives of a rep ran back to back, so the host's "
        "drift between reps cancels); min–max over reps beside it. Same states: every drive of a "
        "town gave the same hash of every observation.", "",
        "BEV: the rasteriser alone on 100 poses of the town (the drive's last traffic, the ego "
        "panned 40 m), previous and current alternately; its share of today's step.", "",
        "| town | steps | previous ms/step | current ms/step | speed-up | (reps) | same states "
        "| BEV previous ms | BEV current ms | BEV speed-up | BEV share of a step |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['town']} | {r['steps']} | {r['previous_cpu_ms']:.2f} | {r['current_cpu_ms']:.2f} | "
                     f"{r['speedup']:.2f}× | {min(r['speedup_reps']):.2f}–{max(r['speedup_reps']):.2f} | yes | "
                     f"{r['bev_previous_ms']:.3f} | {r['bev_current_ms']:.3f} | {r['bev_speedup']:.2f}× | "
                     f"{100 * r['bev_share']:.1f} % |")
    (out / "bench_sim.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    run_recipe(main)
