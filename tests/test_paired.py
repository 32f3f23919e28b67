"""Paired statistics (Table 2's comparisons): pairing, stratified bootstrap, rliable definitions, power."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from semi_torchrl.evaluation.metrics import RouteResult, aggregate_all
from semi_torchrl.evaluation.paired import (
    Grid,
    VarianceComponents,
    bootstrap,
    iqm,
    iqm_stat,
    mean_stat,
    minimum_detectable_effect,
    pair,
    poi_stat,
    probability_of_improvement,
    required_seeds_routes,
    summary,
    variance_components,
)
from semi_torchrl.evaluation.report import append_route_result

ROOT = Path(__file__).resolve().parents[1]
TOWNS = ("t0", "t1", "t2")


def route_result(town, route, seed, method, *, rate=0.0, frames=150, dist=100.0):
    """One synthetic test: a crash (rate > 0) ends the route one frame after its timesteps."""
    crashed = rate > 0
    return RouteResult(town=town, route=route, seed=seed, method=method, frames=frames,
                       collision_frames=int(crashed), collided=crashed,
                       timesteps=frames - 1 if crashed else frames, similarity=90.0,
                       avg_speed_kmh=10.0, collision_rate=float(rate), route_seed=1000 + route,
                       max_steps=150, distance_m=dist, vehicle_collision=int(crashed), offroad=0,
                       blocked=False, min_speed=False)



def synthetic(rng, effect=-2.0, routes=5, seeds=4, route_sd=1.0, seed_sd=0.3, noise_sd=1.0):
    """semi = sw + effect + route, seed and residual noise on the difference (known truth)."""
    out = []
    a = {(t, r): rng.normal(0, route_sd) for t in TOWNS for r in range(routes)}
    b = rng.normal(0, seed_sd, seeds)
    for t in TOWNS:
        for r in range(routes):
            for s in range(seeds):
                base = 10.0 + rng.normal(0, 1)
                d = effect + a[t, r] + b[s] + rng.normal(0, noise_sd)
                out += [route_result(t, r, s, "sw", rate=base),
                        route_result(t, r, s, "semi", rate=base + d)]
    return out


def test_bootstrap_ci_covers_the_true_difference():
    rng, hits, excl = np.random.default_rng(0), 0, 0
    for _ in range(40):
        g, a, b = pair(synthetic(rng), "semi", "sw")
        d = np.array([a[k].collision_rate - b[k].collision_rate for k in g.cells])
        ci = bootstrap(mean_stat(d), g, n_resamples=1000, seed=1)
        hits += ci["low"] <= -2.0 <= ci["high"]
        excl += ci["high"] < 0
    assert hits >= 32 and excl >= 36  # ~95 % nominal; few seeds make it a little narrow


def test_pairing_is_by_town_route_seed_and_refuses_mismatched_sets():
    rows = synthetic(np.random.default_rng(1), routes=2, seeds=2)
    g, a, b = pair(rows, "semi", "sw")
    assert g.cells == [(t, r, s) for t in TOWNS for r in range(2) for s in range(2)]
    assert all(a[k].key[:3] == b[k].key[:3] == k for k in g.cells)
    rows = [r for r in rows if not (r.method == "sw" and r.key[:3] == ("t1", 1, 0))]
    with pytest.raises(ValueError, match=r"missing from sw: \[\('t1', 1, 0\)\]; missing from semi: none"):
        pair(rows, "semi", "sw")
    with pytest.raises(ValueError, match="mismatched|not run on the same"):
        summary(rows + [route_result("t0", 0, 0, "expert", dist=100.0)], n_resamples=10)
    with pytest.raises(ValueError, match=r"no results for method\(s\) \['oreo'\]"):
        pair(rows, "semi", "oreo")


def test_iqm_matches_hand_computation_and_scipy_convention():
    assert iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5  # drop 2 per end: mean(3, 4, 5, 6)
    assert iqm([1, 2, 3, 4, 100]) == 3.0  # int(1.25) = 1 per end
    assert iqm([1, 2, 9]) == 4.0  # int(0.75) = 0: plain mean
    v = np.array([9.0, 1.0, 10.0, 5.0])
    w = np.array([[0.0, 2.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    assert iqm_stat(v)(w).tolist() == [iqm([1, 1, 5, 10]), iqm(v)] == [3.0, 7.0]


def test_probability_of_improvement_matches_hand_computation():
    x = {"A": [1, 2], "B": [3]}
    y = {"A": [2, 0], "B": [1, 5, 3]}
    # A: 0 + 1 + ½ + 1 over 4 = 0.625; B: 1 + 0 + ½ over 3 = 0.5; mean over tasks
    assert probability_of_improvement(x, y) == pytest.approx((0.625 + 0.5) / 2)
    assert probability_of_improvement(x, y, higher_is_better=False) == pytest.approx((0.375 + 0.5) / 2)
    # the weighted version on a grid (2 towns, 1 route, 2 seeds; B padded with NaN) agrees
    g = Grid(("A", "B"), ((0,), (0,)), (0, 1))
    vx, vy = np.array([1, 2, 3, np.nan]), np.array([2, 0, 1, 5])
    got = poi_stat(g, vx, vy, True)(np.ones((1, 4)))[0]
    assert got == pytest.approx((0.625 + probability_of_improvement({"B": [3]}, {"B": [1, 5]})) / 2)


def test_variance_components_exact_on_additive_table_and_mde_shrinks():
    g = Grid(("a", "b"), ((0, 1, 2), (0, 1)), (0, 1, 2))
    route = np.array([1.0, 2.0, 6.0, -1.0, 1.0])  # within-town deviations: -2, -1, 3; -1, 1
    seed = np.array([0.0, 1.0, -1.0])
    vc = variance_components(g, (route[:, None] + seed[None, :]).ravel())
    assert vc.residual == pytest.approx(0.0, abs=1e-12)
    assert vc.route == pytest.approx((4 + 1 + 9 + 1 + 1) / (5 - 2))
    assert vc.seed == pytest.approx(2.0 / 2)
    assert (vc.df_route, vc.df_seed, vc.df_residual) == (3, 2, 8)
    vc = VarianceComponents(0.0, 1.0, 0.5, 2.0, 10, 2, 28, 15, 3, 5)
    mdes = [minimum_detectable_effect(vc, n_routes=r) for r in (15, 30, 60, 120)]
    assert all(a > b for a, b in zip(mdes, mdes[1:], strict=False))
    assert minimum_detectable_effect(vc, n_seeds=10) < minimum_detectable_effect(vc)
    assert minimum_detectable_effect(vc) == pytest.approx(2.8016 * math.sqrt(1 / 15 + 0.5 / 3 + 2 / 45),
                                                          rel=1e-4)
    req = required_seeds_routes(vc, 1.0, seeds=(3, 5, 10, 20))
    rpt = [x["routes_per_town"] for x in req["by_seeds"]]
    assert rpt[0] is None and all(a >= b for a, b in zip(rpt[1:], rpt[2:], strict=False))
    assert req["min_seeds"] == 4 and req["cheapest"]["tests"] <= min(
        x["tests"] for x in req["by_seeds"] if x["tests"])
    best = req["cheapest"]  # the design it names does reach the effect
    assert minimum_detectable_effect(vc, best["routes_per_town"] * 5, best["seeds"]) <= 1.0


def test_summary_totals_match_table2_and_power_is_reported():
    rng = np.random.default_rng(2)
    rows = [route_result(t, r, s, m, rate=float(rng.random() < 0.4) * rng.uniform(0.5, 2),
                 frames=int(rng.integers(40, 151)), dist=float(rng.uniform(10, 100)))
            for t in TOWNS for r in range(3) for s in range(3) for m in ("semi", "sw")]
    expert = [route_result(t, r, 0, "expert", dist=120.0) for t in TOWNS for r in range(3)]
    s = summary(rows + expert, n_resamples=500)
    aggs = aggregate_all(rows, reference=expert)
    for m in ("semi", "sw"):
        for k in ("collision_rate", "similarity", "timesteps", "driving_score"):
            assert s["headline"][m][k]["value"] == pytest.approx(aggs[m]["Total"].weighted[k])
    cr = s["paired"]["sw"]["collision_rate"]
    assert cr["total_difference"]["value"] == pytest.approx(
        aggs["semi"]["Total"].weighted["collision_rate"] - aggs["sw"]["Total"].weighted["collision_rate"])
    assert cr["n_pairs"] == 27 and cr["mean_difference"]["low"] <= cr["mean_difference"]["value"]
    assert s["skipped"] == [f"semi - {m}: {m} did not run" for m in ("cnn", "oreo", "dropout")]
    p = s["power"]["collision_rate"]
    assert p["mde"] > 0 and p["components"]["df_seed"] == 2 and "per_test" in p["required"]
    assert s["power"]["total_collision_rate"]["mde"] > 0
    json.dumps(s, allow_nan=False)


def test_stats_file_of_a_tiny_run_directory(tmp_path):
    spec = importlib.util.spec_from_file_location("table2_stats", ROOT / "benchmarks" / "table2_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    suite = tmp_path / "tiny" / "clean"
    rng = np.random.default_rng(3)
    for row, m in (("semi", "semi"), ("sw", "sw"), ("semi_p03", "semi")):  # an ablation: a SEMI run
        for s in range(2):
            for t in TOWNS:
                for r in range(2):
                    append_route_result(suite / f"{row}_s{s}" / "eval" / "routes.jsonl",
                                        route_result(t, r, s, m, rate=float(rng.random() < 0.5)))
    for t in TOWNS:
        for r in range(2):
            append_route_result(suite / "baselines.jsonl", route_result(t, r, 0, "expert"))
    paths = mod.main([f"root={tmp_path / 'tiny'}", f"results={tmp_path / 'res'}", "resamples=200"])
    data = json.loads(paths["json"].read_text())
    assert paths["json"].name == "table2_tiny_stats.json" and data["meta"]["machine"]
    assert paths["plot"].name == "table2_tiny_stats_paired.png" and paths["plot"].stat().st_size > 0
    clean = data["suites"]["clean"]
    assert len(clean["routes"]) == 2 * 2 * 6 + 6 and set(clean["paired"]) == {"sw"}
    md = paths["markdown"].read_text()
    assert "Paired differences semi − compared row" in md and "Power" in md
    # the committed file alone reproduces its statistics
    again = mod.main([f"root={paths['json']}", f"results={tmp_path / 'res2'}", "resamples=200"])
    redo = json.loads(again["json"].read_text())["suites"]["clean"]
    assert redo["paired"] == clean["paired"] and redo["power"] == clean["power"]
    # a glob pattern names the same sources (e.g. every per-seed stats file of a preset)
    pattern = str(paths["json"].parent / "table2_tiny_s*.json")
    globbed = mod.main([f"root={pattern}", f"results={tmp_path / 'res5'}", "resamples=200", "preset=tiny"])
    assert json.loads(globbed["json"].read_text())["suites"]["clean"]["paired"] == clean["paired"]
    with pytest.raises(SystemExit, match="matches no file"):
        mod.main([f"root={tmp_path / 'none_*.json'}", f"results={tmp_path / 'res6'}"])
    # the ablation row is relabelled from its folder and paired with semi in its own file
    ab = json.loads(paths["ablations_json"].read_text())["suites"]["clean"]
    assert paths["ablations_json"].name == "table2_tiny_ablations.json" and set(ab["paired"]) == {"semi_p03"}
    assert ab["design"]["semi_p03"]["tests"] == 2 * len(TOWNS) * 2 and ab["power"] is None
    assert "SEMI ablations" in paths["ablations_markdown"].read_text()


def test_rows_of_a_later_run_are_merged_with_a_committed_stats_file(tmp_path):
    """root=<committed JSON>,<run dir>: new ablation rows pair with committed rows; a test both
    hold is kept once when it reproduces, and refused when it does not."""
    spec = importlib.util.spec_from_file_location("table2_stats", ROOT / "benchmarks" / "table2_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(5)
    rates = {(row, t, r, s): float(rng.random() < 0.5) for row in ("semi", "sw", "semi_p03")
             for t in TOWNS for r in range(2) for s in range(2)}

    def write(suite, rows, change=None):
        for row, m in rows:
            for (name, t, r, s), rate in rates.items():
                if name == row:
                    rate = change.get((name, t, r, s), rate) if change else rate
                    append_route_result(suite / f"{row}_s{s}" / "eval" / "routes.jsonl",
                                        route_result(t, r, s, m, rate=rate))
        for t in TOWNS:
            for r in range(2):
                append_route_result(suite / "baselines.jsonl", route_result(t, r, 0, "expert"))

    write(tmp_path / "old" / "pre" / "clean", [("semi", "semi"), ("sw", "sw")])
    committed = mod.main([f"root={tmp_path / 'old' / 'pre'}", f"results={tmp_path / 'res'}",
                          "resamples=200"])["json"]
    # a later run re-runs semi seed 0 (reproduced) beside the new ablation row
    write(tmp_path / "new" / "pre" / "clean", [("semi", "semi"), ("semi_p03", "semi")])
    paths = mod.main([f"root={committed},{tmp_path / 'new' / 'pre'}", f"results={tmp_path / 'res2'}",
                      "resamples=200"])
    ab = json.loads(paths["ablations_json"].read_text())
    clean = ab["suites"]["clean"]
    assert len(clean["routes"]) == 3 * 2 * 2 * len(TOWNS) + 2 * len(TOWNS)  # each test once
    assert set(clean["paired"]) == {"semi_p03"} and clean["design"]["semi_p03"]["tests"] == 2 * 2 * len(TOWNS)
    assert str(committed) in ab["meta"]["recomputed_from"] and "new" in ab["meta"]["root"]
    main = json.loads(paths["json"].read_text())["suites"]["clean"]
    old = json.loads(committed.read_text())["suites"]["clean"]
    assert main["paired"] == old["paired"]  # the main table is the committed one
    # a re-run that does not reproduce the committed rows is refused, naming the test
    key = ("semi", "t1", 1, 0)
    write(tmp_path / "bad" / "pre" / "clean", [("semi", "semi")], change={key: 1.0 - rates[key]})
    with pytest.raises(ValueError, match=r"clean/\('t1', 1, 0, 'semi'\).*collision_rate"):
        mod.main([f"root={committed},{tmp_path / 'bad' / 'pre'}", f"results={tmp_path / 'res3'}"])
    with pytest.raises(SystemExit, match="does not exist"):
        mod.main([f"root={tmp_path / 'nowhere'}", f"results={tmp_path / 'res4'}"])


def test_pair_runs_gives_a_minus_b_over_the_same_routes_and_names_a_missing_one(tmp_path):
    """benchmarks/diagnostics/pair_runs.py: two runs' rows renamed apart, paired; A drives farther -> A − B > 0."""
    spec = importlib.util.spec_from_file_location("pair_runs", ROOT / "benchmarks" / "diagnostics" / "pair_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    for t in TOWNS:
        for r in range(4):
            for path, dist in ((a, 100.0), (b, 50.0 + 10 * r)):
                append_route_result(path, route_result(t, r, 0, "expert", dist=100.0))
                append_route_result(path, route_result(t, r, 0, "semi", dist=dist))
    s = mod.main([f"a={a}", f"b={b}", "town=t1", f"out={tmp_path / 'p.json'}"])
    d = s["paired"]["run_b"]["driving_score"]
    assert d["n_pairs"] == 4 and d["mean_difference"]["value"] == pytest.approx(100 - 65.0)
    assert d["mean_difference"]["low"] > 0
    assert json.loads((tmp_path / "p.json").read_text())["stats"]["paired"]["run_b"]
    assert "A − B" in (tmp_path / "p.md").read_text()
    append_route_result(a, route_result("t0", 9, 0, "semi"))
    with pytest.raises(ValueError, match="not run on the same"):
        mod.pair_runs(str(a), str(b))
    c = tmp_path / "c.jsonl"  # a run without the method's rows: named, not a KeyError later
    append_route_result(c, route_result("t0", 0, 0, "expert"))
    with pytest.raises(ValueError, match=r"no 'semi' rows in .*c\.jsonl for town 't0'"):
        mod.pair_runs(str(a), str(c), town="t0")
    with pytest.raises(SystemExit, match="bad argument 'x=1'"):
        mod.main([f"a={a}", f"b={b}", "x=1"])
