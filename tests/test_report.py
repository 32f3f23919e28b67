"""Table 2 report: bolding, table shape, files, atomic writes, JSONL streaming, paper table."""

import json
import math

import pytest

from semi_torchrl.evaluation.metrics import RouteResult, aggregate_total
from semi_torchrl.evaluation.report import (
    PAPER_TABLE2,
    PAPER_TABLE2_COLUMNS,
    append_route_result,
    best_methods,
    load_results,
    paper_table2_markdown,
    render_table,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _row(method, town, route, ts, col, sim, spd):
    return {"town": town, "route": route, "seed": 0, "method": method, "frames": ts + 1,
            "collision_frames": int(col > 0), "collided": col > 0, "timesteps": ts,
            "similarity": sim, "avg_speed_kmh": spd, "collision_rate": col,
            "completion": None, "failed": False, "reason": ""}


# Hand-computed survival-weighted cells (see test_bolding_and_values).
FIXED = [
    _row("CNN", "Town1", 0, 100, 1.0, 90.0, 20.0),
    _row("CNN", "Town1", 1, 100, 1.0, 80.0, 30.0),
    _row("CNN", "Town2", 0, 50, 2.0, 60.0, 40.0),
    {**_row("CNN", "Town2", 1, 0, 0.0, None, None), "collision_rate": None,
     "failed": True, "reason": "policy raised RuntimeError"},
    _row("SEMI", "Town1", 0, 300, 0.0, 70.0, 10.0),
    _row("SEMI", "Town1", 1, 100, 1.0, 90.0, 10.0),
    _row("SEMI", "Town2", 0, 400, 0.0, 95.0, 15.0),
    _row("SEMI", "Town2", 1, 400, 0.0, 85.0, 15.0),
]


def _parse(md, heading):
    """{(metric label, method): [cells]} of the first table after ``heading``."""
    lines = md[md.index(heading):].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| Metric"))
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    rows, metric = {}, None
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip("|").split("|")]
        metric = cells[0].strip("*") or metric
        rows[(metric, cells[1])] = cells[2:]
    return header, rows


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    src = d / "fixed.json"
    src.write_text(json.dumps(FIXED))
    paths = write_report(src, d / "out", title="Fixed", notes="synthetic fixture")
    return d / "out", paths


def test_files_written(report):
    out, paths = report
    assert set(paths) == {"markdown", "json", "plot_collision_rate", "plot_similarity",
                          "plot_avg_speed_kmh", "plot_timesteps"}  # no completion in data
    for k, p in paths.items():
        assert p.exists() and p.parent == out
        if k.startswith("plot_"):
            assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 1000
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]

    def no_nan(c):
        raise AssertionError(f"non-strict JSON constant {c}")

    data = json.loads(paths["json"].read_text(), parse_constant=no_nan)
    assert len(data["routes"]) == len(FIXED) and data["columns"] == ["Town1", "Town2", "Total"]
    assert data["aggregates"]["SEMI"]["Total"]["weighted"]["similarity"] == pytest.approx(85.0)
    assert data["aggregates"]["CNN"]["Town2"]["n_failed"] == 1


def test_plots_false_writes_the_same_tables_and_no_png(report, tmp_path):
    """``plots=False`` (evaluate.py's default) drops only the PNGs: report.md and
    results.json are byte for byte those of the run that drew them."""
    out, paths = report
    bare = write_report(out.parent / "fixed.json", tmp_path, title="Fixed", notes="synthetic fixture",
                        plots=False)
    assert set(bare) == {"markdown", "json"} and not list(tmp_path.glob("*.png"))
    for k in bare:
        assert bare[k].read_bytes() == paths[k].read_bytes()


def test_bolding_and_values(report):
    md = report[1]["markdown"].read_text()
    header, rows = _parse(md, "## Table 2 (ours)")
    assert header == ["Metric", "Method", "Town1", "Town2", "Total"]
    assert len(rows) == 4 * 2  # 4 metrics x 2 methods
    # CNN Total: S=250 -> col (100+100+2*50)/250=1.2, sim 80, speed 28, ts 250/3
    # SEMI Total: S=1200 -> col 100/1200, sim 85, speed 13.33, ts 300
    assert rows[("Collision Rate(%)", "CNN")] == ["1.00", "2.00", "1.20"]
    assert rows[("Collision Rate(%)", "SEMI")] == ["**0.25**", "**0.00**", "**0.08**"]
    assert rows[("Similarity(%)", "CNN")] == ["**85.0**", "60.0", "80.0"]
    assert rows[("Similarity(%)", "SEMI")] == ["75.0", "**90.0**", "**85.0**"]
    assert rows[("Average Speed(km/h)", "CNN")] == ["**25.0**", "**40.0**", "**28.0**"]
    assert rows[("Average Speed(km/h)", "SEMI")] == ["10.0", "15.0", "13.3"]
    assert rows[("Average Timesteps", "CNN")] == ["100", "50", "83"]
    assert rows[("Average Timesteps", "SEMI")] == ["**200**", "**400**", "**300**"]


def test_ci_table_failures_and_paper_section(report):
    md = report[1]["markdown"].read_text()
    _, ci = _parse(md, "## Mean ± 95% CI")
    assert ci[("Similarity(%)", "CNN")][1] == "60.0 ± n/a"  # n = 1 in Town2
    # SEMI Town1 similarity: mean 80, sd 14.142, t(0.975,1)=12.706 -> hw 127.06
    assert ci[("Similarity(%)", "SEMI")][0] == "80.0 ± 127.1"
    assert ci[("Tests (ok/failed)", "CNN")] == ["2/0", "1/1", "3/1"]
    assert "CNN Town2 route 1 seed 0: policy raised RuntimeError" in md
    assert "synthetic fixture" in md and "Warning" not in md
    assert paper_table2_markdown() in md


def test_paper_table2_copied_and_bolded_like_the_paper():
    assert PAPER_TABLE2["timesteps"]["SEMI"] == (2047, 1148, 1303, 2009, 1352, 1572)
    assert PAPER_TABLE2["avg_speed_kmh"]["CNN"][1] == 7.68
    assert PAPER_TABLE2["similarity"]["SW"][-1] == 89.21
    _, rows = _parse(paper_table2_markdown(), "| Metric")
    bold = {(m, meth, PAPER_TABLE2_COLUMNS[j]) for (m, meth), cells in rows.items()
            for j, c in enumerate(cells) if c.startswith("**")}
    cols = PAPER_TABLE2_COLUMNS
    expected = {("Collision Rate(%)", "SEMI(Ours)", c) for c in cols}
    expected |= {("Similarity(%)", "OREO [5]", "Town1"), ("Similarity(%)", "CNN [18]", "Town1"),
                 ("Similarity(%)", "SW", "Town2"), ("Similarity(%)", "SW", "Town4"),
                 ("Similarity(%)", "SW", "Total"), ("Similarity(%)", "SEMI(Ours)", "Town3"),
                 ("Similarity(%)", "SEMI(Ours)", "Town5")}
    expected |= {("Average Speed(km/h)", "OREO [5]", c) for c in ("Town2", "Town3", "Town5")}
    expected |= {("Average Speed(km/h)", "CNN [18]", "Town4"),
                 ("Average Speed(km/h)", "CNN [18]", "Total"), ("Average Speed(km/h)", "SW", "Town1")}
    expected |= {("Average Timesteps", "SEMI(Ours)", c) for c in cols if c != "Town3"}
    expected |= {("Average Timesteps", "SW", "Town3")}
    assert bold == expected
    assert "| 0.60 |" in paper_table2_markdown()  # printed as in the paper


# Rounding slack of the paper's printed town values plus the printed Total.
SLACK = {"collision_rate": 0.011, "similarity": 0.06, "avg_speed_kmh": 0.06, "timesteps": 0.6}


@pytest.mark.parametrize("method", ["OREO", "CNN", "SW", "SEMI"])
def test_our_total_reproduces_paper_total(method):
    """One pseudo-route per town carrying the paper's town values -> our Total."""
    rs = []
    for j, town in enumerate(PAPER_TABLE2_COLUMNS[:5]):
        v = {m: PAPER_TABLE2[m][method][j] for m in PAPER_TABLE2}
        rs.append(RouteResult(town=town, route=0, seed=0, method=method,
                              timesteps=int(v["timesteps"]), similarity=v["similarity"],
                              avg_speed_kmh=v["avg_speed_kmh"], collision_rate=v["collision_rate"]))
    total = aggregate_total(rs).weighted
    for m, slack in SLACK.items():
        diff = abs(total[m] - PAPER_TABLE2[m][method][-1])
        if method == "SW" and m in ("collision_rate", "avg_speed_kmh"):
            assert diff > slack  # the paper's own SW Total is inconsistent with its towns
        else:
            assert diff <= slack, (m, total[m])


def test_jsonl_streaming_resume_and_truncation(tmp_path):
    p = tmp_path / "partial.jsonl"
    rs = [RouteResult.from_dict(r) for r in FIXED[:3]]
    for r in rs:
        append_route_result(p, r)
    redo = RouteResult.from_dict({**FIXED[0], "similarity": 11.0})
    append_route_result(p, redo)
    with open(p, "a") as f:
        f.write('{"town": "Town9", "rou')  # interrupted write
    with pytest.warns(UserWarning, match="truncated"):
        back = load_results(p)
    assert [r.key for r in back] == [rs[1].key, rs[2].key, redo.key]
    assert back[-1].similarity == 11.0
    p.write_text("{broken\n" + json.dumps(FIXED[0]) + "\n")
    with pytest.raises(ValueError, match="malformed"):
        load_results(p)


def test_interrupted_write_keeps_previous_report(tmp_path, monkeypatch):
    rs = [RouteResult.from_dict(r) for r in FIXED]
    paths = write_report(rs, tmp_path, title="v1")
    before = paths["json"].read_text()

    def boom(obj, f, **kw):
        f.write('{"half": ')
        raise RuntimeError("killed")

    monkeypatch.setattr(json, "dump", boom)
    with pytest.raises(RuntimeError, match="killed"):
        write_report(rs, tmp_path, title="v2")
    assert paths["json"].read_text() == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        write_report([], tmp_path, title="x")
    with pytest.raises(ValueError, match="unknown metric"):
        render_table({"speed": {"A": [1.0]}}, ["Town1"])
    with pytest.raises(ValueError, match="unknown metric"):
        best_methods({"A": 1.0}, "sim")
    with pytest.raises(ValueError, match="columns"):
        render_table({"similarity": {"A": [1.0, 2.0]}}, ["Town1"])
    assert best_methods({"A": math.nan, "B": None}, "similarity") == set()


def test_mismatch_warning_compares_untrained_rows_on_routes_only():
    from semi_torchrl.evaluation.report import report_markdown

    def rows(method, seeds, routes=(0, 1)):
        return [RouteResult.from_dict({**_row(method, "Town1", r, 100, 0.0, 90.0, 20.0), "seed": s})
                for s in seeds for r in routes]

    learned = rows("semi", (0, 1, 2)) + rows("sw", (0, 1, 2))
    md = report_markdown(learned + rows("expert", (0,)) + rows("stop", (0,)), title="t")
    assert "Warning" not in md  # one expert run per route beside three training seeds is fine
    assert "Warning" in report_markdown(learned + rows("sw", (3,)), title="t")  # another seed
    assert "Warning" in report_markdown(learned + rows("expert", (0,), routes=(0,)), title="t")
