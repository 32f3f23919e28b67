"""Seed-level statistics: the paired t-test over seeds, the claim rule, towns apart, the
recovery fraction of SW's confounded loss and the seeds a seed test needs."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.evaluation.seed_level import (
    claim,
    confusion,
    fieller,
    row_losses,
    row_losses_markdown,
    seed_differences,
    seed_test,
    town_groups,
)
from semi_torchrl.evaluation.stats import paired_t_power, paired_t_test, seeds_for_power

ROOT = Path(__file__).resolve().parents[1]
TOWNS = ("central", "grid", "rural")  # the training town and two unseen ones


def row(town, route, seed, method, dist, *, route_seed=None):
    """A collision-free test: driving score = 100 · dist / the expert's 100 m."""
    return RouteResult(town=town, route=route, seed=seed, method=method, frames=100, timesteps=100,
                       similarity=90.0, avg_speed_kmh=10.0, collision_rate=0.0,
                       route_seed=1000 + route if route_seed is None else route_seed, max_steps=100,
                       distance_m=float(dist), vehicle_collision=0, offroad=0, blocked=False,
                       min_speed=False)


def suites(rng, *, loss=40.0, seeds=4, routes=2):
    """clean: sw 80 + noise; confounded: sw = clean − loss − noise, semi = sw clean (full
    recovery), oreo = sw confounded (none); the expert drives 100 m on every route."""
    clean, conf = [], []
    for t in TOWNS:
        for r in range(routes):
            clean.append(row(t, r, 0, "expert", 100))
            conf.append(row(t, r, 0, "expert", 100))
            for s in range(seeds):
                swc = 80.0 + rng.normal(0, 3)
                swf = swc - loss - rng.normal(0, 3)
                clean += [row(t, r, s, "sw", swc), row(t, r, s, "semi", swc + rng.normal(0, 3))]
                conf += [row(t, r, s, "sw", swf), row(t, r, s, "semi", swc), row(t, r, s, "oreo", swf)]
    return clean, conf


def test_each_rows_own_confounded_loss_is_established_only_where_both_intervals_agree():
    clean, conf = suites(np.random.default_rng(0))
    got = row_losses(clean, conf, n_resamples=300)
    assert list(got) == ["sw", "semi"]  # oreo ran on the confounded suite only
    sw, semi = got["sw"]["Total"], got["semi"]["Total"]
    assert sw["established"] and sw["loss"]["bootstrap"]["value"] == pytest.approx(sw["clean"] - sw["confounded"])
    assert sw["loss"]["bootstrap"]["value"] == pytest.approx(40.0, abs=3)
    assert not semi["established"]  # semi confounded drives as sw clean: about its own clean score
    md = "\n".join(row_losses_markdown(got))
    assert "| sw | Total |" in md and "**" in md and "| semi | unseen |" in md


def test_paired_t_test_matches_the_hand_computed_p_and_interval():
    t = paired_t_test([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, sd √(5/3), t = 2.5 / (sd / 2) = 3.873, df 3; the t CDF with 3 df in closed form
    x = 2.5 / (math.sqrt(5 / 3) / 2)
    cdf3 = 0.5 + (x / math.sqrt(3) / (1 + x * x / 3) + math.atan(x / math.sqrt(3))) / math.pi
    assert (t.n_seeds, t.df, t.mean) == (4, 3, 2.5) and t.t == pytest.approx(x)
    assert t.p == pytest.approx(2 * (1 - cdf3), rel=1e-9) and t.p == pytest.approx(0.030466, abs=1e-6)
    hw = 3.182446305 * math.sqrt(5 / 3) / 2  # t_{0.975, 3}
    assert (t.low, t.high) == (pytest.approx(2.5 - hw, rel=1e-8), pytest.approx(2.5 + hw, rel=1e-8))
    assert paired_t_test([2.0, 2.0]).p == 0.0 and paired_t_test([0.0, 0.0]).p == 1.0
    assert math.isnan(paired_t_test([1.0]).p)
    with pytest.raises(ValueError, match="non-finite"):
        paired_t_test([1.0, math.nan])


def test_seed_test_is_over_per_seed_means_and_the_claim_needs_both_tests():
    rows = [row(t, r, s, m, d) for t in TOWNS for r in range(2) for s in range(3)
            for m, d in (("semi", 50 + 2 * s + r), ("sw", 40))]
    for r in rows:
        r.driving_score = r.distance_m  # already scored
    assert seed_differences(rows, "semi", "sw") == {0: 10.5, 1: 12.5, 2: 14.5}
    assert seed_differences(rows, "semi", "sw", towns=["central"]) == {0: 10.5, 1: 12.5, 2: 14.5}
    t = seed_test(rows, "semi", "sw")
    assert t.p == pytest.approx(paired_t_test([10.5, 12.5, 14.5]).p) and t.p < 0.05
    assert claim({"low": 1.0, "high": 3.0}, t) == "semi better"
    assert claim({"low": -3.0, "high": -1.0}, t, higher_is_better=False) == "semi better"
    assert claim({"low": 1.0, "high": 3.0}, t, higher_is_better=False) == "semi worse"
    assert claim({"low": -1.0, "high": 3.0}, t) == "no claim"  # the interval reaches 0
    assert claim({"low": 1.0, "high": 3.0}, {"p": 0.2}) == "no claim"  # the seeds do not agree


def test_town_groups_put_the_training_town_apart():
    assert town_groups(TOWNS) == {"Total": TOWNS, "central": ("central",), "unseen": ("grid", "rural")}
    assert town_groups(["t0", "t1"]) == {"Total": ("t0", "t1")}  # no training town: the Total alone


def test_recovery_fraction_is_one_at_sw_clean_and_zero_at_sw_confounded():
    clean, conf = suites(np.random.default_rng(0))
    c = confusion(clean, conf, n_resamples=300)
    assert list(c["groups"]) == ["Total", "central", "unseen"]
    for e in c["groups"].values():
        assert e["measurable"] and e["loss"]["bootstrap"]["low"] > 0 and e["loss"]["seed_level"]["low"] > 0
        semi, oreo = e["fraction"]["semi"], e["fraction"]["oreo"]
        assert semi["value"] == pytest.approx(1.0) and oreo["value"] == pytest.approx(0.0, abs=1e-12)
        assert semi["bootstrap"]["low"] == pytest.approx(1.0) == semi["bootstrap"]["high"]
        assert semi["fieller"]["bounded"] and semi["fieller"]["low"] == pytest.approx(1.0)
        assert e["power"]["effect"] == pytest.approx(0.5 * e["loss"]["bootstrap"]["value"])
        assert e["power"]["confounded"]["seeds"] >= 2
    json.dumps(c, allow_nan=False)
    # no confounded loss: the fraction is not measurable, not a wild ratio
    sw_clean = {r.key: r for r in clean if r.method == "sw"}
    c = confusion(clean, [sw_clean.get(r.key, r) for r in conf], n_resamples=300)
    assert not c["groups"]["Total"]["measurable"]
    assert c["groups"]["Total"]["fraction"]["semi"]["value"] is None
    # the suites are paired by test: other route seeds are refused
    bad = [row(r.town, r.route, r.seed, r.method, r.distance_m, route_seed=7) for r in conf]
    with pytest.raises(ValueError, match="route seed 1000 on the clean suite, 7 on the confounded"):
        confusion(clean, bad, n_resamples=10)


def test_fieller_is_unbounded_when_the_denominator_is_not_significant():
    assert fieller([10.0, 11.0, 12.0], [10.0, 11.0, 12.0])["low"] == pytest.approx(1.0)
    # a constant denominator: the t interval of mean(a), divided by it (t_{0.975, 2} = 4.303)
    hw = 4.302652730 / math.sqrt(3)
    f = fieller([1.0, 2.0, 3.0], [2.0, 2.0, 2.0])
    assert (f["low"], f["high"]) == (pytest.approx((2 - hw) / 2), pytest.approx((2 + hw) / 2))
    assert fieller([1.0, 2.0, 3.0], [1.0, -1.0, 0.5]) == {"low": None, "high": None, "bounded": False}


def test_seeds_for_power_matches_the_textbook_paired_t_sizes():
    # G*Power, "Means: difference from constant (matched pairs)", two-tailed α 0.05, power 0.8:
    # d = 0.5 needs 34 pairs (actual power 0.8078), d = 0.8 needs 15
    assert seeds_for_power(5.0, 10.0) == 34 and seeds_for_power(0.8, 1.0) == 15
    assert paired_t_power(34, 0.5) == pytest.approx(0.8078, abs=1e-4)
    assert paired_t_power(33, 0.5) < 0.8 and paired_t_power(10, 0.0) == pytest.approx(0.05, abs=1e-4)
    with pytest.raises(ValueError, match="sd > 0"):
        seeds_for_power(1.0, 0.0)


def test_stats_file_reports_towns_apart_the_seed_test_and_the_confusion_block(tmp_path):
    spec = importlib.util.spec_from_file_location("table2_stats", ROOT / "benchmarks" / "table2_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    clean, conf = suites(np.random.default_rng(1), seeds=3, routes=1)
    paths = mod.write_stats({"clean": clean, "confounded": conf}, tmp_path, "table2_x_stats",
                            meta={"command": "test", "machine": "test"}, n_resamples=200)
    data = json.loads(paths["json"].read_text())
    e = data["suites"]["confounded"]["paired"]["sw"]["driving_score"]
    assert e["seed_level"]["df"] == 2 and e["claim"] in ("semi better", "no claim")
    assert set(data["suites"]["clean"]["towns"]) == {"groups", "central", "unseen"}
    assert data["confusion"]["groups"]["Total"]["fraction"]["semi"]["value"] == pytest.approx(1.0)
    md = paths["markdown"].read_text()
    for town in ("Total", "central", "unseen"):
        assert f"| sw | Driving Score | {town} |" in md and f"| semi | {town} |" in md
    assert "Causal confusion" in md and "| Total | semi |" in md and "no claim" in md


def test_stats_merge_keeps_the_rows_asked_for_and_names_an_absent_one(tmp_path):
    """``rows=`` merges some rows only (a row that has not run every seed yet would refuse the
    pairing), the reference rows always kept."""
    spec = importlib.util.spec_from_file_location("table2_stats", ROOT / "benchmarks" / "table2_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    clean, conf = suites(np.random.default_rng(1), seeds=3, routes=1)
    src = mod.write_stats({"clean": clean, "confounded": conf}, tmp_path / "a", "table2_x_stats",
                          meta={"command": "test", "machine": "test"}, n_resamples=50)["json"]
    out = mod.main([f"root={src}", f"results={tmp_path / 'b'}", "resamples=50", "rows=sw"])
    rows = {r["method"] for r in json.loads(out["json"].read_text())["suites"]["clean"]["routes"]}
    assert "sw" in rows and "semi" not in rows and rows - {"sw"} <= {"expert", "zero", "stop"}
    with pytest.raises(SystemExit, match=r"rows \['bogus'\] are in no source; they hold \["):
        mod.main([f"root={src}", f"results={tmp_path / 'c'}", "rows=bogus"])
