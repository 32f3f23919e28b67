"""scipy and rliable behind Table 2's statistics: the t distribution, IQM, probability of
improvement, optimality gap and performance profiles, and the files that report them.

Two kinds of check.  Against the libraries: the crossed bootstrap's weighted statistics equal
rliable's functions on the tests repeated by their weights (so a resample is what rliable would
compute on it).  Regression pins: ``OLD_*`` are the outputs of the implementation this one
replaced (a hand-written incomplete beta inverted by bisection, and the project's own IQM and
probability of improvement), computed on the fixed input below before the change; they are
what the committed results files were made with, not metrics of any model.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from rliable import metrics as rly
from scipy import stats as sps

from semi_torchrl.evaluation import stats
from semi_torchrl.evaluation.aggregates import (
    PROFILE_TAUS,
    iqm,
    iqm_stat,
    optimality_gap,
    optimality_gap_stat,
    performance_profile,
    performance_profile_stat,
    poi_stat,
    probability_of_improvement,
)
from semi_torchrl.evaluation.crossed import Grid
from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.evaluation.seed_level import confusion, fieller, suite_summary

ROOT = Path(__file__).resolve().parents[1]
TOWNS, SEEDS = ("central", "grid"), (0, 1, 2)

# pre-scipy/rliable implementation's outputs on the inputs of test_scalar_statistics_...
OLD_T_QUANTILE = [12.706204736172367, 4.302652729749752, 3.1824463052844294, 1.4052118464155683,
                  -2.2281388519868415, 3.385184866830059]
OLD_T_CDF = [0.09175170953613689, 0.6081183539800405, 0.9968002318268379, 0.2882191204413433]
OLD_PAIRED_T = {"t": 2.2981927988846085, "p": 0.10516251126883212, "low": -0.6011880745689746,
                "high": 3.7261880745689746}
OLD_POWER = [0.1792544565826428, 0.28099206351795114, 0.2931756065141762, 0.8077775012794437]
OLD_SEEDS_FOR_POWER = [34, 15, 23, 161]
OLD_FIELLER = (0.5369664362557008, 0.7438668245591356)
OLD_IQM, OLD_POI = [5.0, 1.8333333333333333], [0.5416666666666667, 0.45833333333333337]
# ... and on the suites of test_table2_statistics_equal_the_former_implementation (200 resamples)
OLD_SUMMARY = {
    ("iqm", "semi", "driving_score"): (50.9, 39.99, 64.0),
    ("iqm", "semi", "collision_rate"): (0.16666666666666666, 0.0, 1.5041666666666675),
    ("iqm", "sw", "driving_score"): (36.666666666666664, 27.52000000000001, 50.13333333333333),
    ("poi", "sw", "collision_rate"): (0.5069444444444444, 0.25, 0.75),
    ("poi", "sw", "driving_score"): (0.7708333333333333, 0.5541666666666669, 1.0),
    ("poi", "sw", "timesteps"): (0.5, 0.25, 0.75),
}
OLD_SEED_P = {"collision_rate": 0.8398718461949126, "driving_score": 0.01897817735929121, "timesteps": 1.0}
OLD_CONFUSION = {"loss_p": 0.0014760155646608738, "fraction": (1.360576923076923, 0.6049382716049383,
                 2.6392361111111136), "fieller": (0.5364999128510736, 2.2647928880225043), "seeds": 6}


def row(town, route, seed, method, dist, crash=0):
    return RouteResult(town=town, route=route, seed=seed, method=method, frames=100,
                       collision_frames=crash, collided=bool(crash), timesteps=100 - 3 * crash,
                       similarity=80.0 + (7 * route + 3 * seed) % 11, avg_speed_kmh=10.0 + (route + seed) % 4,
                       collision_rate=float(crash) * (1.0 + 0.5 * seed), route_seed=1000 + route,
                       max_steps=100, distance_m=float(dist), vehicle_collision=crash, offroad=0,
                       blocked=False, min_speed=False)


def suite(shift):
    """2 towns x 2 routes x 3 seeds of sw and semi (a few crashes), expert (100 m) and stop (0 m)."""
    out = []
    for ti, t in enumerate(TOWNS):
        for r in range(2):
            out += [row(t, r, 0, "expert", 100), row(t, r, 0, "stop", 0)]
            for s in SEEDS:
                base = (13 * r + 29 * s + 41 * ti) % 37
                out.append(row(t, r, s, "sw", 40 + base - shift, crash=int((r + s + ti) % 3 == 0)))
                out.append(row(t, r, s, "semi", 45 + (base * 7) % 31, crash=int((r + 2 * s) % 4 == 1)))
    return out


def test_scalar_statistics_equal_the_former_implementation_and_scipy():
    qs = [(0.975, 1), (0.975, 2), (0.975, 3), (0.9, 7.5), (0.025, 10), (0.999, 30)]
    assert [stats.t_quantile(p, df) for p, df in qs] == pytest.approx(OLD_T_QUANTILE, rel=1e-10)
    assert stats.t_quantile(0.9, 7.5) == sps.t.ppf(0.9, 7.5)
    cdfs = [(-2.0, 2), (0.3, 3), (4.5, 5), (-0.7, 1.5)]
    assert [stats.t_cdf(t, df) for t, df in cdfs] == pytest.approx(OLD_T_CDF, rel=1e-10)
    t = stats.paired_t_test([1.5, -0.25, 3.0, 2.0])
    assert (t.t, t.p, t.low, t.high) == pytest.approx(tuple(OLD_PAIRED_T.values()), rel=1e-10)
    scipy_t = sps.ttest_1samp([1.5, -0.25, 3.0, 2.0], 0.0)
    assert (t.t, t.p) == pytest.approx((scipy_t.statistic, scipy_t.pvalue), rel=1e-12)
    # the old power was a trapezoid integral: within 1e-6 at df = 2 (n = 3), 1e-9 elsewhere
    power = [stats.paired_t_power(n, d) for n, d in ((3, 1.0), (5, 0.8), (10, 0.5), (34, 0.5))]
    assert power == pytest.approx(OLD_POWER, abs=1e-6) and power[1:] == pytest.approx(OLD_POWER[1:], abs=1e-9)
    sizes = [stats.seeds_for_power(e, sd) for e, sd in ((5.0, 10.0), (0.8, 1.0), (7.5, 12.0), (2.0, 9.0))]
    assert sizes == OLD_SEEDS_FOR_POWER
    f = fieller([20.0, 14.0, 25.0, 18.0], [30.0, 22.0, 35.0, 31.0])
    assert (f["low"], f["high"]) == pytest.approx(OLD_FIELLER, rel=1e-10)
    assert [iqm([8, 1, 7, 2, 6, 3, 5, 4, 9.5]), iqm([0.5, 3, 2])] == pytest.approx(OLD_IQM, rel=1e-12)
    x, y = {"a": [1, 3, 5], "b": [2, 2]}, {"a": [2, 3], "b": [1, 2, 4]}
    assert [probability_of_improvement(x, y), probability_of_improvement(x, y, higher_is_better=False)] \
        == pytest.approx(OLD_POI, rel=1e-12)
    with pytest.raises(ValueError, match="0 < p < 1"):
        stats.t_quantile(0.0, 3)


def test_weighted_statistics_equal_rliable_on_the_repeated_tests():
    """A resample's integer weights = repeating each test that often; rliable on the repeats."""
    rng = np.random.default_rng(3)
    g = Grid(("a", "b"), ((0, 1, 2), (0, 1)), (0, 1))  # 10 cells, towns of 6 and 4
    vx = np.round(rng.uniform(0, 100, 10))  # rounded: ties, as in real driving scores
    vy = np.round(rng.uniform(0, 100, 10))
    vx[3] = np.nan  # a failed test drops out of that method only
    w = rng.integers(0, 4, size=(6, 10)).astype(float)
    w[0] = 1.0
    town, ok = g.town_of_cell(), np.isfinite(vx)
    for b, wb in enumerate(w):
        def rep(v, keep, wb=wb):
            return np.repeat(v[keep], wb[keep].astype(int))

        assert iqm_stat(vx)(w)[b] == pytest.approx(rly.aggregate_iqm(rep(vx, ok)), rel=1e-12)
        assert optimality_gap_stat(vx)(w)[b] == pytest.approx(
            rly.aggregate_optimality_gap(rep(vx, ok), 100.0), rel=1e-12)
        assert performance_profile_stat(vx)(w)[b] == pytest.approx(
            (rep(vx, ok)[:, None] > PROFILE_TAUS).mean(axis=0), rel=1e-12)
        by_town = [(rep(vx, ok & (town == t)), rep(vy, town == t)) for t in (0, 1)]
        want = np.mean([rly.probability_of_improvement(-a[:, None], -b_[:, None]) for a, b_ in by_town])
        assert poi_stat(g, vx, vy, False)(w)[b] == pytest.approx(want, rel=1e-12)
    # the point values are rliable's own
    assert optimality_gap([50, 120, 70]) == pytest.approx(100 - (50 + 100 + 70) / 3)
    assert performance_profile([0, 50, 100], np.array([0.0, 50.0])).tolist() == pytest.approx([2 / 3, 1 / 3])
    with pytest.raises(ValueError, match="no optimality-gap threshold for metric 'collision_rate'"):
        optimality_gap([1.0], "collision_rate")


def test_table2_statistics_equal_the_former_implementation():
    clean, conf = suite(0), suite(12)
    s = suite_summary(conf, n_resamples=200, seed=0, train=("central",))
    for (kind, m, k), want in OLD_SUMMARY.items():
        e = s["iqm"][m][k] if kind == "iqm" else s["paired"][m][k]["probability_of_improvement"]
        assert (e["value"], e["low"], e["high"]) == pytest.approx(want, rel=1e-10), (kind, m, k)
    assert {k: e["seed_level"]["p"] for k, e in s["paired"]["sw"].items()} == pytest.approx(OLD_SEED_P, rel=1e-10)
    c = confusion(clean, conf, n_resamples=200, seed=0, train=("central",))["groups"]["Total"]
    fr = c["fraction"]["semi"]
    assert c["loss"]["seed_level"]["p"] == pytest.approx(OLD_CONFUSION["loss_p"], rel=1e-10)
    assert (fr["value"], fr["bootstrap"]["low"], fr["bootstrap"]["high"]) == pytest.approx(OLD_CONFUSION["fraction"])
    assert (fr["fieller"]["low"], fr["fieller"]["high"]) == pytest.approx(OLD_CONFUSION["fieller"], rel=1e-10)
    assert c["power"]["confounded"]["seeds"] == OLD_CONFUSION["seeds"]
    # new: the optimality gap (every row and town group) and the Total's profile, references included
    gap = {m: e["driving_score"]["value"] for m, e in s["optimality_gap"].items()}
    assert gap["expert"] == 0.0 and gap["stop"] == 100.0 and 0 < gap["semi"] < 100
    assert gap["semi"] == pytest.approx(100 - s["headline"]["semi"]["driving_score"]["value"])
    assert set(s["towns"]["central"]["optimality_gap"]) == {"expert", "stop", "sw", "semi"}
    prof = s["performance_profile"]
    assert set(prof) == {"expert", "stop", "sw", "semi"} and not s["towns"]["central"].get("performance_profile")
    e = prof["semi"]["driving_score"]
    assert len(e["tau"]) == len(e["value"]) == len(e["low"]) == 101
    assert all(lo <= v <= hi for lo, v, hi in zip(e["low"], e["value"], e["high"], strict=True))
    assert prof["expert"]["driving_score"]["value"][99] == 1.0 and max(prof["stop"]["driving_score"]["value"]) == 0.0


def test_table2_stats_files_report_the_gap_and_link_the_profile_plot(tmp_path):
    spec = importlib.util.spec_from_file_location("table2_stats", ROOT / "benchmarks" / "table2_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    paths = mod.write_stats({"confounded": suite(12)}, tmp_path, "table2_x_stats", n_resamples=50)
    assert paths["profile"].name == "table2_x_stats_profile.png" and paths["profile"].stat().st_size > 1000
    md = paths["markdown"].read_text()
    assert "](table2_x_stats_profile.png)" in md and "Optimality gap, Total" in md
    assert "| stop | 100.0 [100.0, 100.0] |" in md and "| expert | 0.0 [0.0, 0.0] |" in md
