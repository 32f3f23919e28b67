"""Seed-level statistics of Table 2: the seed test, towns apart, the confusion recovery fraction.

A training seed is the unit that was trained: its routes share one policy (and, with
``data_per_seed``, one dataset), so next to the two-level bootstrap of
:mod:`~semi_torchrl.evaluation.paired` every comparison also gets a test that takes the seed
as the sample.

* **Seed test**: per seed, the mean over its tests of the paired difference a − b (tests where
  both have the metric); a two-sided one-sample t-test of those means, df = seeds − 1, and
  their t interval (:func:`~semi_torchrl.evaluation.stats.paired_t_test`).
* **Claim**: a difference is claimed only where the bootstrap interval excludes 0 *and* the
  seed test gives p < 0.05 (:func:`claim`); otherwise "no claim".
* **Towns apart**: Total (every town), the training town(s) and the unseen towns pooled
  (:func:`town_groups`; training towns: ``envs.towns.train_towns``).
* **Recovery fraction** (driving score, both suites): for a row M,
  ``(M_conf − SW_conf) / (SW_clean − SW_conf)``: 1 = M on the confounded suite drives as SW
  does on the clean one, 0 = no better than SW confounded.  The suites are paired by test
  (town, route, seed): their runs of a seed share the route seeds (checked).  Bootstrap: the
  crossed weights of ``paired.resample_weights`` on the common tests, so the fraction is the
  ratio of the weighted sums of the two paired differences; seed-level: Fieller's interval on
  the per-seed means (t, df = seeds − 1).  Where either interval of SW's own loss
  ``SW_clean − SW_conf`` reaches 0 or below, the fraction is "not measurable".
* **Power** (:func:`~semi_torchrl.evaluation.stats.seeds_for_power`): the seeds a seed-level
  paired t-test (α 0.05, power 0.8) needs to detect SEMI − SW = ½ · SW's confounded loss,
  the SD being the observed seed-level SD of SEMI − SW (each suite's).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from semi_torchrl.evaluation.crossed import N_RESAMPLES, Grid, bootstrap, mean_stat
from semi_torchrl.evaluation.driving_score import score_routes
from semi_torchrl.evaluation.metrics import HIGHER_IS_BETTER, RouteResult
from semi_torchrl.evaluation.paired import BASELINE, _clean, summary
from semi_torchrl.evaluation.rollout import BASELINES, reference_results
from semi_torchrl.evaluation.stats import SeedTest, paired_t_test, seeds_for_power, t_quantile

TOTAL, UNSEEN = "Total", "unseen"
REFERENCE_ROW = "sw"  # the confounded loss is SW's: the same sequence model, unmasked
Key = tuple[str, int, int]


def _value(r: RouteResult, metric: str) -> float | None:
    v = None if r.failed else getattr(r, metric)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def seed_differences(rows: Sequence[RouteResult], a: str, b: str, metric: str = "driving_score",
                     towns: Iterable[str] | None = None) -> dict[int, float]:
    """``{seed: mean over its tests of a − b}`` on the tests (in ``towns``) both have."""
    keep = None if towns is None else set(towns)
    by = {r.key: _value(r, metric) for r in rows if keep is None or r.town in keep}
    out: dict[int, list[float]] = {}
    for r in rows:
        if r.method != a or (keep is not None and r.town not in keep):
            continue
        va, vb = by[r.key], by.get((r.town, r.route, r.seed, b))
        if va is not None and vb is not None:
            out.setdefault(r.seed, []).append(va - vb)
    return {s: sum(d) / len(d) for s, d in sorted(out.items())}


def seed_test(rows: Sequence[RouteResult], a: str, b: str, metric: str = "driving_score",
              towns: Iterable[str] | None = None, confidence: float = 0.95) -> SeedTest:
    """The seed-level paired t-test of a − b (module docstring); ``rows`` already scored
    (``score_routes``) when ``metric`` is a driving score."""
    return paired_t_test(seed_differences(rows, a, b, metric, towns).values(), confidence)


def claim(interval: Mapping[str, Any], test: SeedTest | Mapping[str, Any], *,
          higher_is_better: bool = True, alpha: float = 0.05, name: str = BASELINE) -> str:
    """"<name> better" / "<name> worse" where the bootstrap ``interval`` of name − row excludes
    0 and the seed test's p < ``alpha``; otherwise "no claim"."""
    p = test.p if isinstance(test, SeedTest) else test.get("p")
    lo, hi = interval.get("low"), interval.get("high")
    if p is None or not p < alpha or lo is None or hi is None:
        return "no claim"
    if lo > 0 or hi < 0:
        return f"{name} {'better' if (lo > 0) == higher_is_better else 'worse'}"
    return "no claim"


def town_groups(towns: Iterable[str], train: Iterable[str] | None = None) -> dict[str, tuple[str, ...]]:
    """``{"Total": every town, <training town> (or "training"): those trained on, "unseen": the
    others}``, a group left out when it is empty or the same as the Total."""
    if train is None:
        from semi_torchrl.envs.towns import train_towns
        train = train_towns()
    towns, train = tuple(sorted(set(towns))), set(train)
    seen, unseen = tuple(t for t in towns if t in train), tuple(t for t in towns if t not in train)
    out = {TOTAL: towns}
    if seen and unseen:
        out[seen[0] if len(seen) == 1 else "training"] = seen
        out[UNSEEN] = unseen
    return out


def add_seed_tests(s: dict[str, Any], scored: Sequence[RouteResult], *, towns: Iterable[str] | None = None,
                   alpha: float = 0.05) -> dict[str, Any]:
    """Each paired entry of ``paired.summary``'s dict ``s`` gets ``seed_level`` (the seed test
    on ``scored``, restricted to ``towns``) and ``claim`` (:func:`claim`); ``s`` returned."""
    base, conf = s["settings"]["baseline"], s["settings"]["confidence"]
    for other, entry in s["paired"].items():
        for k, e in entry.items():
            t = seed_test(scored, base, other, k, towns, conf)
            e["seed_level"] = _clean(t.to_dict())
            e["claim"] = claim(e["mean_difference"], t, higher_is_better=HIGHER_IS_BETTER[k],
                               alpha=alpha, name=base)
    return s


def _scored(results: Sequence[RouteResult]) -> list[RouteResult]:
    return score_routes(list(results), reference_results(results))


def suite_summary(results: Sequence[RouteResult], *, train: Iterable[str] | None = None,
                  alpha: float = 0.05, **kw: Any) -> dict[str, Any]:
    """``paired.summary`` (``kw``) of every town, with the seed tests, and under ``towns`` the
    same (without power and performance profiles) for the training town and the unseen towns
    (:func:`town_groups`)."""
    scored = _scored(results)
    out = add_seed_tests(summary(results, **kw), scored, alpha=alpha)
    groups = town_groups({r.town for r in results if r.method not in BASELINES}, train)
    out["towns"] = {"groups": {g: list(t) for g, t in groups.items()}}
    for g, ts in list(groups.items())[1:]:
        sub = [r for r in results if r.town in ts]
        s = add_seed_tests(summary(sub, **kw | {"power_against": None, "profiles": False}), scored,
                           towns=ts, alpha=alpha)
        out["towns"][g] = {k: s[k] for k in ("design", "headline", "iqm", "optimality_gap", "paired",
                                             "skipped")}
    return out


# ---------------------------------------------------------------- confusion


def fieller(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> dict[str, Any]:
    """Fieller's interval of mean(a) / mean(b) from paired samples (t, df = n − 1); bounded
    only where the denominator's own t interval excludes 0 (else low = high = None)."""
    a, b, n = np.asarray(a, float), np.asarray(b, float), len(a)
    if n < 2 or len(b) != n:
        return {"low": None, "high": None, "bounded": False}
    ma, mb, c = a.mean(), b.mean(), np.cov(a, b, ddof=1) / n
    t2 = t_quantile(0.5 + confidence / 2.0, n - 1) ** 2
    qa, qb, qc = mb * mb - t2 * c[1, 1], ma * mb - t2 * c[0, 1], ma * ma - t2 * c[0, 0]
    if qa <= 0:
        return {"low": None, "high": None, "bounded": False}
    r = math.sqrt(max(qb * qb - qa * qc, 0.0))
    return {"low": float((qb - r) / qa), "high": float((qb + r) / qa), "bounded": True}


def _by_test(rows: Sequence[RouteResult], method: str, metric: str) -> dict[Key, float | None]:
    return {r.key[:3]: _value(r, metric) for r in rows if r.method == method}


def _check_routes(clean: Sequence[RouteResult], confounded: Sequence[RouteResult]) -> None:
    seeds = {r.key: r.route_seed for r in clean if r.route_seed is not None}
    for r in confounded:
        if (c := seeds.get(r.key)) is not None and r.route_seed is not None and c != r.route_seed:
            raise ValueError(f"test {r.key}: route seed {c} on the clean suite, {r.route_seed} on "
                             "the confounded one; the recovery fraction pairs the suites by test")


def _columns(grid: Grid, *cols: Mapping[Key, float | None]) -> list[np.ndarray]:
    return [np.asarray([math.nan if (v := c.get(k)) is None else v for k in grid.cells]) for c in cols]


def _seed_means(grid: Grid, v: np.ndarray) -> np.ndarray:
    t = v.reshape(-1, len(grid.seeds))  # cells are town, route, seed: a seed is a column
    keep = np.isfinite(t).any(axis=0)
    return np.nanmean(t[:, keep], axis=0) if keep.any() else np.zeros(0)


def confusion(clean: Sequence[RouteResult], confounded: Sequence[RouteResult], *,
              methods: Sequence[str] | None = None, reference_row: str = REFERENCE_ROW,
              baseline: str = BASELINE, metric: str = "driving_score",
              train: Iterable[str] | None = None, n_resamples: int = N_RESAMPLES, seed: int = 0,
              confidence: float = 0.95, alpha: float = 0.05, power: float = 0.8) -> dict[str, Any]:
    """Per town group: SW's confounded loss, every row's recovery fraction and the seeds the
    seed test needs (module docstring), JSON-ready. ``methods``: the rows M (None: every
    learned row of the confounded suite but ``reference_row``)."""
    _check_routes(clean, confounded)
    sc, sf = _scored(clean), _scored(confounded)
    ref_c, ref_f = _by_test(sc, reference_row, metric), _by_test(sf, reference_row, metric)
    if not ref_c or not ref_f:
        return {"skipped": f"no {reference_row} rows on the {'clean' if not ref_c else 'confounded'} suite"}
    if methods is None:
        methods = [m for m in dict.fromkeys(r.method for r in sf)
                   if m not in BASELINES and m != reference_row]
    opts = {"n_resamples": n_resamples, "seed": seed, "confidence": confidence}
    out: dict[str, Any] = {
        "metric": metric, "reference_row": reference_row, "settings": opts | {"alpha": alpha, "power": power},
        "definition": f"(M_conf - {reference_row}_conf) / ({reference_row}_clean - {reference_row}_conf)",
        "groups": {}, "skipped": []}
    rows_m = {m: _by_test(sf, m, metric) for m in methods}
    for m, by in rows_m.items():
        if not by:
            out["skipped"].append(f"{m}: no confounded rows")
        elif (miss := sorted(set(ref_f) ^ set(by))):
            raise ValueError(f"{m} and {reference_row} were not run on the same confounded tests: "
                             f"{miss[:5]} held by only one")
    for g, towns in town_groups({k[0] for k in ref_f}, train).items():
        keys = sorted(k for k in set(ref_c) & set(ref_f) if k[0] in towns)
        if not keys:
            continue
        grid = Grid.of(keys)
        vc, vf = _columns(grid, ref_c, ref_f)
        loss = vc - vf
        boot = bootstrap(mean_stat(loss), grid, **opts)
        st = paired_t_test(_seed_means(grid, loss), confidence)
        ok = bool(boot["low"] > 0 and st.low > 0)  # both intervals above 0 (NaN: not)
        entry = out["groups"][g] = {
            "towns": list(towns), "n_tests": int(np.isfinite(loss).sum()), "n_seeds": len(grid.seeds),
            "means": {f"{reference_row}_clean": float(np.nanmean(vc)), f"{reference_row}_confounded":
                      float(np.nanmean(vf))},
            "loss": {"bootstrap": boot, "seed_level": st.to_dict()}, "measurable": ok, "fraction": {}}
        for m, by in rows_m.items():
            if not by:
                continue
            (vm,) = _columns(grid, by)
            num, den = vm - vf, loss
            use = np.isfinite(num) & np.isfinite(den)
            num, den = np.where(use, num, np.nan), np.where(use, den, np.nan)
            entry["means"][f"{m}_confounded"] = float(np.nanmean(np.where(use, vm, np.nan)))
            if not ok:
                entry["fraction"][m] = {"value": None, "reason": f"not measurable: an interval of "
                                        f"{reference_row}'s confounded loss reaches 0"}
                continue
            n0, d0 = np.nan_to_num(num), np.nan_to_num(den)
            with np.errstate(invalid="ignore", divide="ignore"):
                frac = bootstrap(lambda w, n0=n0, d0=d0: np.where((dw := w @ d0) != 0, (w @ n0) / dw, np.nan),
                                 grid, **opts)
            entry["fraction"][m] = {"value": frac["value"], "bootstrap": frac, "n_tests": int(use.sum()),
                                    "fieller": fieller(_seed_means(grid, num), _seed_means(grid, den), confidence)}
        entry["power"] = _confusion_power(sc, sf, baseline, reference_row, metric, towns,
                                          boot["value"], alpha, power)
    return _clean(out)


def _confusion_power(sc: Sequence[RouteResult], sf: Sequence[RouteResult], a: str, b: str, metric: str,
                     towns: Sequence[str], loss: float, alpha: float, power: float) -> dict[str, Any]:
    """Seeds for a seed test of a − b to detect ½ · ``loss``, with each suite's seed-level SD."""
    out: dict[str, Any] = {"effect": 0.5 * loss, "alpha": alpha, "power": power,
                           "test": "two-sided paired t-test over seeds (exact noncentral t)"}
    for suite, rows in (("confounded", sf), ("clean", sc)):
        sd = paired_t_test(seed_differences(rows, a, b, metric, towns).values()).sd
        ok = math.isfinite(sd) and sd > 0 and loss > 0
        out[suite] = {"sd": sd, "seeds": seeds_for_power(0.5 * loss, sd, alpha, power) if ok else None,
                      **({} if ok else {"reason": "no positive loss or no seed-level SD"})}
    return out


def row_losses(clean: Sequence[RouteResult], confounded: Sequence[RouteResult], *,
               rows: Sequence[str] | None = None, **kw: Any) -> dict[str, Any]:
    """Every learned row's own confounded loss (its clean − its confounded score, paired by test),
    with both intervals per town group: whether the confounder hurts that row at all (the proof
    that a suite confounds comes before any method comparison). ``kw``: :func:`confusion`'s."""
    if rows is None:
        rows = [m for m in dict.fromkeys(r.method for r in confounded)
                if m not in BASELINES and any(r.method == m for r in clean)]
    out = {}
    for m in rows:
        c = confusion(clean, confounded, reference_row=m, methods=[], **kw)
        out[m] = {g: {"clean": e["means"][f"{m}_clean"], "confounded": e["means"][f"{m}_confounded"],
                      "loss": e["loss"], "established": e["measurable"], "n_tests": e["n_tests"],
                      "n_seeds": e["n_seeds"]} for g, e in c.get("groups", {}).items()}
    return out


def row_losses_markdown(losses: Mapping[str, Any], metric: str = "driving score", scale: float = 1.0) -> list[str]:
    """The Markdown table of :func:`row_losses`: a loss is established where both its bootstrap
    and its seed-level interval lie above 0 (for a rate such as ``blocked``, a negative loss is
    a rise on the confounded suite: read the sign)."""
    md = [f"## The confounder's cost to each row (clean − confounded, {metric})", "",
          "Paired by (town, route, seed). Established (bold) where the crossed bootstrap interval and "
          "the seed-level t interval both lie above 0.", "",
          "| Row | Towns | clean | confounded | Loss [95 % bootstrap CI] | Seed-level t CI, p | Tests (seeds) |",
          "|---|---|---|---|---|---|---|"]
    for m, groups in losses.items():
        for g, e in groups.items():
            b, t = e["loss"]["bootstrap"], e["loss"]["seed_level"]
            x = lambda v: None if v is None else v * scale  # noqa: E731  (a share shown in %)
            val = f"{_f(x(b['value']))} [{_f(x(b['low']))}, {_f(x(b['high']))}]"
            md.append(f"| {m} | {g} | {_f(x(e['clean']))} | {_f(x(e['confounded']))} | "
                      f"{f'**{val}**' if e['established'] else val} | [{_f(x(t['low']))}, {_f(x(t['high']))}], "
                      f"p = {_f(t['p'], '{:.3f}')} | {e['n_tests']} ({e['n_seeds']}) |")
    return md + [""]


def _f(x: Any, fmt: str = "{:.1f}") -> str:
    return "–" if x is None else fmt.format(x)


def confusion_markdown(c: Mapping[str, Any]) -> list[str]:
    """The Markdown section of :func:`confusion`'s dict."""
    if "groups" not in c:
        return ["## Causal confusion", "", f"Not computed: {c.get('skipped')}.", ""]
    ref, st = c["reference_row"], c["settings"]
    conf = round(100 * st["confidence"])
    md = [f"## Causal confusion: recovery of {ref}'s confounded loss ({c['metric']})", "",
          f"Recovery fraction {c['definition']}: 1 = the row on the confounded suite drives as {ref} "
          f"on the clean one, 0 = no better than {ref} confounded. Paired by (town, route, seed) "
          f"across the suites; bootstrap: {st['n_resamples']} crossed seed × route resamples "
          f"(seed {st['seed']}); seed-level: Fieller's {conf} % interval on the per-seed means. "
          f"Not measurable where an interval of {ref}'s loss reaches 0. Definitions: "
          "`semi_torchrl.evaluation.seed_level` module docstring.", "",
          f"| Towns | {ref} clean | {ref} confounded | Loss [{conf} % bootstrap CI] | "
          f"Loss, seed-level t CI, p | Tests (seeds) |", "|---|---|---|---|---|---|"]
    for g, e in c["groups"].items():
        lb, ls = e["loss"]["bootstrap"], e["loss"]["seed_level"]
        md.append(f"| {g} | {_f(e['means'][f'{ref}_clean'])} | {_f(e['means'][f'{ref}_confounded'])} | "
                  f"{_f(lb['value'])} [{_f(lb['low'])}, {_f(lb['high'])}] | [{_f(ls['low'])}, "
                  f"{_f(ls['high'])}], p = {_f(ls['p'], '{:.3f}')} | {e['n_tests']} ({e['n_seeds']}) |")
    md += ["", f"| Towns | Row | Confounded | Recovery [{conf} % bootstrap CI] | Seed-level Fieller CI |",
           "|---|---|---|---|---|"]
    for g, e in c["groups"].items():
        for m, fr in e["fraction"].items():
            mean = _f(e["means"].get(f"{m}_confounded"))
            if fr.get("value") is None:
                md.append(f"| {g} | {m} | {mean} | {fr['reason']} | – |")
                continue
            b, fi = fr["bootstrap"], fr["fieller"]
            fs = f"[{_f(fi['low'], '{:.2f}')}, {_f(fi['high'], '{:.2f}')}]" if fi["bounded"] else "unbounded"
            md.append(f"| {g} | {m} | {mean} | {_f(b['value'], '{:.2f}')} [{_f(b['low'], '{:.2f}')}, "
                      f"{_f(b['high'], '{:.2f}')}] | {fs} |")
    md += ["", f"Seeds a seed-level paired t-test (two-sided α = {st['alpha']}, power {st['power']}) needs "
           f"to detect semi − {ref} = ½ · {ref}'s confounded loss, with the observed seed-level SD of "
           f"semi − {ref}:", "", "| Towns | Effect | SD (confounded) | Seeds | SD (clean) | Seeds |",
           "|---|---|---|---|---|---|"]
    for g, e in c["groups"].items():
        p = e["power"]
        md.append(f"| {g} | {_f(p['effect'])} | " + " | ".join(
            f"{_f(p[s]['sd'])} | {_f(p[s]['seeds'], '{}') if 'reason' not in p[s] else 'n/a: ' + p[s]['reason']}"
            for s in ("confounded", "clean")) + " |")
    return md + [""] + [f"Skipped: {x}" for x in c["skipped"]] + ([""] if c["skipped"] else [])
