"""benchmarks/table2.py runs on the main job's stages: shared dataset + VQ-VAE, resumable runs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _table2_module():
    """benchmarks/table2.py as a module (it is a script beside its sibling table2_stats)."""
    import importlib.util

    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("table2", ROOT / "benchmarks" / "table2.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def table2(*args: str) -> subprocess.CompletedProcess:
    # docs/examples on the path: the user town and method of plugins=[custom_town,custom_method]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "docs" / "examples"),
                                                         os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "benchmarks/table2.py", "--config-name", "smoke", *args],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_table2_smoke_shares_stages_and_resumes(tmp_path):
    """Also the extension points from outside the package: a town and a method registered by a
    user's modules (docs/examples, plugins=[...]) run on worker processes, and the new method
    reaches the paired statistics."""
    args = (f"out_dir={tmp_path / 'w'}", f"results={tmp_path / 'res'}", "suites=[clean]",
            "plugins=[custom_town,custom_method]", "methods=[cnn,semi,semi_last]", "seeds=[0]",
            "ablations=[semi_p03]", "job.eval.towns=[central,ladder]", "job.eval.parallel=true",
            "job.eval.num_workers=2")
    r = table2(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    suite = tmp_path / "w" / "smoke" / "clean"
    summary = json.loads((tmp_path / "res" / "table2_smoke.json").read_text())
    assert set(summary["suites"]["clean"]) == {"cnn", "semi", "semi_last", "expert", "zero", "stop"}
    stats = json.loads((tmp_path / "res" / "table2_smoke_stats.json").read_text())["suites"]["clean"]
    assert {"cnn", "semi_last"} <= set(stats["paired"]), stats["skipped"]
    assert stats["paired"]["semi_last"]["driving_score"]["n_pairs"] == 2  # 2 towns x 1 route x 1 seed
    assert stats["design"]["semi_last"]["towns"] == ["central", "ladder"]
    assert {r["town"] for r in stats["routes"] if r["method"] == "expert"} == {"central", "ladder"}
    assert {"driving_score", "route_completion", "distance_m", "infractions"} <= set(
        summary["suites"]["clean"]["semi"]["Total"])
    semi_stages = [json.loads(x) for x in (suite / "semi_s0" / "stages.jsonl").read_text().splitlines()]
    assert [e["stage"] for e in semi_stages if e["status"] == "done"] == [
        "collect", "vqvae", "encode", "policy", "evaluate", "report"]
    # the run reused the suite's dataset and VQ-VAE instead of making its own
    assert not (suite / "semi_s0" / "dataset").exists() and not (suite / "semi_s0" / "vqvae").exists()
    marker = json.loads((suite / "semi_s0" / "stages" / "vqvae.json").read_text())
    assert marker["result"]["checkpoint"] == str(suite / "vqvae" / "vqvae.pt")
    assert not (suite / "cnn_s0" / "stages" / "vqvae.json").exists()  # pixels: no VQ-VAE stage
    r = table2(*args)  # a re-run reuses every finished stage
    assert r.returncode == 0, r.stderr[-3000:]
    again = [json.loads(x) for x in (suite / "semi_s0" / "stages.jsonl").read_text().splitlines()]
    assert {e["status"] for e in again[len(semi_stages):]} == {"reused"}
    # the re-run reports what the experiment cost (the stages' own wall times), and why each
    # row drives as it does (the VQ-VAE's metrics, each policy's chosen checkpoint)
    rerun = json.loads((tmp_path / "res" / "table2_smoke.json").read_text())
    assert rerun["meta"]["compute_s"] == summary["meta"]["compute_s"] > rerun["meta"]["wall_time_s"]
    training = rerun["training"]["clean"]
    assert "vehicle" in training["vqvae"]["recall"] and set(training["policies"]) == {"cnn_s0", "semi_s0", "semi_last_s0", "semi_p03_s0"}
    assert training["policies"]["semi_s0"]["chosen"]["step"] >= 1
    assert "Training summary (clean suite)" in (tmp_path / "res" / "table2_smoke.md").read_text()
    # the ablation row: a SEMI run with its override, paired with the semi row on the same tests
    ab_cfg = json.loads((suite / "semi_p03_s0" / "stages" / "policy.json").read_text())
    assert "0.3" in json.dumps(ab_cfg["config"]) and "semi_p03" not in summary["suites"]["clean"]
    ab = json.loads((tmp_path / "res" / "table2_smoke_ablations.json").read_text())["suites"]["clean"]
    assert set(ab["paired"]) == {"semi_p03"} and ab["design"]["semi_p03"] == ab["design"]["semi"]
    assert {r["method"] for r in ab["routes"]} >= {"semi", "semi_p03", "expert"}


def test_bad_rows_exit_2_before_any_stage(tmp_path, capsys):
    """The command line's exit code and error line (run_recipe, as the script's __main__ runs
    it), in process: a bad row fails config validation, before any stage writes out_dir."""
    from semi_torchrl.utils.config import run_recipe

    mod = _table2_module()
    args = ("--config-name", "smoke", f"out_dir={tmp_path / 'w'}", f"results={tmp_path / 'res'}",
            "suites=[clean]", "methods=[cnn,semi]", "seeds=[0]", "ablations=[semi_p03]")
    for over, msg in (("ablations=[semi]", "is a method or baseline name"),
                      ("ablations=[semi_p5]", "unknown row 'semi_p5'"),
                      ("suites=[nowhere]", "unknown suite 'nowhere'")):
        with pytest.raises(SystemExit) as e:
            run_recipe(mod.main, [*args, over])
        assert e.value.code == 2 and msg in capsys.readouterr().err, over
    assert not (tmp_path / "w").exists() and not (tmp_path / "res").exists()


@pytest.mark.slow
def test_table2_data_and_vqvae_per_seed(tmp_path):
    """data_per_seed: seed s's runs share seed s's own dataset (collection seed collect.seed + s)
    and VQ-VAE; the suite collects and trains no other one. With job.dagger.rounds, each run
    adds its DAgger round and a select stage (dagger.select=drive), and evaluates the policy the
    selection chose."""
    r = table2(f"out_dir={tmp_path / 'w'}", f"results={tmp_path / 'res'}", "suites=[clean]",
               "methods=[sw]", "seeds=[0,1]", "data_per_seed=true", "job.dagger.rounds=1",
               "job.eval.towns=[central]",  # what it checks is training: one town keeps it short
               "job.dagger.frames=20", "job.dagger.episode_len=10",
               "job.dagger.select_routes=1",
               # in process (the round's and the evaluation's workers are the other test's and
               # test_dagger's): the data do not depend on them
               "job.dagger.num_workers=1", "job.eval.parallel=false", "job.collect.frames=150")
    assert r.returncode == 0, r.stderr[-3000:]
    suite = tmp_path / "w" / "smoke" / "clean"
    log = [json.loads(x) for x in (suite / "sw_s0" / "stages.jsonl").read_text().splitlines()]
    assert [e["stage"] for e in log if e["status"] == "done"] == [
        "collect", "vqvae", "encode", "policy", "dagger1", "select", "evaluate", "report"]
    assert not (suite / "vqvae").exists() and not (suite / "dataset").exists()
    for s in (0, 1):
        marker = json.loads((suite / f"sw_s{s}" / "stages" / "vqvae.json").read_text())
        assert marker["result"]["checkpoint"] == str(suite / f"data_s{s}" / "vqvae" / "vqvae.pt")
        meta = json.loads((suite / f"data_s{s}" / "dataset" / "dataset.json").read_text())
        assert meta["config"]["seed"] == s  # the smoke preset's collect.seed is 0
    a, b = (torch.load(suite / f"data_s{s}" / "vqvae" / "vqvae.pt", weights_only=False) for s in (0, 1))
    w = next(k for k in a["model"] if k.startswith("encoder."))  # seeded init: the seeds differ
    assert not torch.equal(a["model"][w], b["model"][w])
    training = json.loads((tmp_path / "res" / "table2_smoke.json").read_text())["training"]["clean"]
    assert set(training["vqvae_per_seed"]) == {"s0", "s1"}
    chosen = json.loads((suite / "sw_s1" / "stages" / "select.json").read_text())["result"]["chosen"]
    assert chosen in ("policy", "dagger1")
    dg = training["policies"]["sw_s1"]["dagger"]  # the evaluated policy's summary
    assert (dg is None) if chosen == "policy" else dg["round"] == 1
    md = (tmp_path / "res" / "table2_smoke.md").read_text()
    assert "VQ-VAE of seed 1" in md and ("| sw_s1 | 0 (BC)" if chosen == "policy" else "| sw_s1 | 1 (") in md


def test_every_table2_preset_composes():
    """Presets: reduced runs the five ablation rows on one VQ-VAE per suite, full and confusion
    give each seed its own data and VQ-VAE; every ablation row names a known override."""
    from semi_torchrl.pipeline.recipe_configs import ABLATION_ROWS, Table2Config
    from semi_torchrl.utils.config import compose_config

    configs = ROOT / "benchmarks" / "configs"
    got = {p.stem: compose_config(configs, "table2", ["--config-name", p.stem], default="reduced",
                                  schema=Table2Config) for p in sorted((configs / "table2").glob("*.yaml"))}
    assert {"reduced", "reduced_dagger", "full", "quick", "smoke"} <= set(got)
    dag = got["reduced_dagger"]  # the main job's recipe (conv stem + DAgger) on reduced's scale
    assert dag.job.dagger.rounds == 2 and list(dag.job.policy.net.conv) == [64, 64]
    assert list(dag.suites) == ["clean"] and not dag.ablations
    assert dag.job.collect.frames == got["reduced"].job.collect.frames
    assert list(got["reduced"].ablations) == list(ABLATION_ROWS) and not got["reduced"].vqvae_per_seed
    assert got["full"].data_per_seed and list(got["full"].ablations) == list(ABLATION_ROWS)
    assert got["confusion"].data_per_seed and got["confusion"].job.dagger.rounds == 0
    assert got["confusion"].job.eval.max_steps == 300 and len(got["confusion"].seeds) >= 10
    assert not any(got["confusion"].suite_methods.values())  # every method on both suites
    assert not got["smoke"].ablations and not got["quick"].ablations
    for name in ("reduced", "full"):  # pinned to what their results were measured with
        assert got[name].job.dagger.rounds == 0 and list(got[name].job.policy.net.conv) == [], name
    assert dict(got["reduced"].suite_methods) == {"confounded": ["sw", "semi"]} and not got["full"].suite_methods
    # the committed reduced-based tables were evaluated batched (full, never run, and the recipes
    # evaluate batch-invariant by default), with the VQ-VAE class weights they were
    # trained with, whatever the recipes' default
    for name in ("reduced", "reduced_dagger", "quick", "smoke"):
        assert got[name].job.eval.batch_invariant is False, name
        assert got[name].job.vqvae.model.class_weight_power == 0.75, name
        assert set(got[name].job.vqvae.model.class_weight_scale.values()) == {1.0}, name
    for name in ("reduced", "reduced_dagger", "quick", "smoke", "full"):  # Table 1's K
        assert got[name].job.vqvae.model.num_codes == 128, name
    assert got["full"].job.eval.batch_invariant is True
    assert Table2Config().job.eval.batch_invariant is True


def test_rows_per_suite_and_ablation_rows():
    """suite_methods sets one suite's methods (refused beside a different `methods`); ablations
    follow the methods on ablation_suites only; bad names are refused naming what is allowed."""
    from semi_torchrl.pipeline.recipe_configs import Table2Config
    from semi_torchrl.utils.config import ConfigError, compose_config

    mod = _table2_module()
    cfg = compose_config(ROOT / "benchmarks" / "configs", "table2", [], default="reduced", schema=Table2Config)
    clean = [r[0] for r in mod._rows_of(cfg, "clean")]
    assert clean == ["cnn", "oreo", "sw", "semi", "dropout", *cfg.ablations]
    assert [r[:2] for r in mod._rows_of(cfg, "confounded")] == [("sw", "sw"), ("semi", "semi")]
    assert dict(mod._rows_of(cfg, "clean")[-1][2]) == {"policy": {"net": {"use_speed": False}}}
    # `methods` beside a preset's suite_methods for the same suite: refused, not one of them ignored
    both = compose_config(ROOT / "benchmarks" / "configs", "table2", ["methods=[dropout,cnn]"],
                          default="reduced", schema=Table2Config)
    assert [r[0] for r in mod._rows_of(both, "clean")][:2] == ["dropout", "cnn"]
    with pytest.raises(ConfigError, match=r"suite_methods.confounded=\['sw', 'semi'\] both name.*"
                                          r"suite_methods.confounded=\['dropout', 'cnn'\]"):
        mod._rows_of(both, "confounded")
    bad = compose_config(ROOT / "benchmarks" / "configs", "table2", ["+suite_methods.nowhere=[sw]"],
                         default="reduced", schema=Table2Config)
    with pytest.raises(ConfigError, match="unknown suite"):
        mod._rows_of(bad, "clean")
    # table2 pins Table 1's p = 0.6 (the recipes' default is 0.3), so semi_p03 is a real row;
    # an ablation that equals the semi row is refused instead of run twice
    assert cfg.job.policy.train.mask_prob == 0.6
    same = compose_config(ROOT / "benchmarks" / "configs", "table2", ["job.policy.train.mask_prob=0.3"],
                          default="reduced", schema=Table2Config)
    with pytest.raises(ConfigError, match="semi_p03: .* changes nothing"):
        mod._rows_of(same, "clean")


def test_results_stem_names_the_files_of_part_of_a_preset():
    """A run of one suite names its own results files instead of overwriting the preset's; a
    name that is not a plain file name is refused before any stage runs."""
    from semi_torchrl.pipeline.recipe_configs import Table2Config
    from semi_torchrl.utils.config import ConfigError, compose_config

    mod = _table2_module()

    def stem(*over: str) -> str:
        return mod.results_stem(compose_config(ROOT / "benchmarks" / "configs", "table2",
                                               ["--config-name", "reduced_dagger", *over],
                                               default="reduced", schema=Table2Config))

    assert stem() == "table2_reduced_dagger"
    assert stem("results_stem=table2_reduced_dagger_confounded") == "table2_reduced_dagger_confounded"
    with pytest.raises(ConfigError, match="'../x' is not a file name"):
        stem("results_stem=../x")


def test_a_full_disk_in_table2_names_its_own_round_data_only_when_it_keeps_it(tmp_path, monkeypatch):
    """The generic free-space error knows nothing of table2; table2 adds what it can free
    itself (kept DAgger round data) when keep_round_data=true, and passes it on unchanged else."""
    import errno

    from semi_torchrl.pipeline.recipe_configs import Table2Config
    from semi_torchrl.utils.config import compose_config

    mod = _table2_module()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "no space left for episode 3", str(tmp_path))

    monkeypatch.setattr(mod, "run_suites", full)
    for keep in (True, False):
        cfg = compose_config(ROOT / "benchmarks" / "configs", "table2",
                             ["--config-name", "smoke", f"out_dir={tmp_path}", f"results={tmp_path}",
                              f"keep_round_data={str(keep).lower()}",
                              f"job.threads={torch.get_num_threads()}"],
                             default="reduced", schema=Table2Config)
        with pytest.raises(OSError) as err:
            mod.run(cfg)
        assert err.value.errno == errno.ENOSPC and err.value.filename == str(tmp_path)
        assert err.value.strerror.startswith("no space left for episode 3")
        assert ("keep_round_data=false deletes them" in err.value.strerror) is keep


def test_a_run_that_would_drop_committed_rows_is_refused_before_any_stage(tmp_path):
    """A run of the confounded suite's OREO and CNN rows alone, with reduced_dagger's own stem,
    would have replaced the committed clean-suite table: such a run is refused up front,
    naming the rows and seeds it would drop; the whole preset, another folder, or
    results_overwrite=true pass."""
    from semi_torchrl.pipeline.recipe_configs import Table2Config
    from semi_torchrl.utils.config import ConfigError, compose_config

    mod = _table2_module()
    committed = ROOT / "benchmarks" / "results"

    def check(*over: str, results: Path = committed) -> None:
        cfg = compose_config(ROOT / "benchmarks" / "configs", "table2",
                             ["--config-name", "reduced_dagger", f"results={results}", *over],
                             default="reduced", schema=Table2Config)
        mod.check_results_kept(cfg, mod.results_stem(cfg))

    part = ("suites=[confounded]", "suite_methods.confounded=[oreo,cnn]")
    with pytest.raises(ConfigError, match=r"table2_reduced_dagger.json, clean suite: rows \['cnn', 'expert', "
                                          r"'oreo', 'semi', 'stop', 'sw', 'zero'\];.*results_stem=<name>, "
                                          r"e.g. table2_reduced_dagger_confounded,"):
        check(*part)
    # its own stem still meets the merged stats file, whose SW, SEMI and dropout rows it lacks
    with pytest.raises(ConfigError, match=r"_confounded_stats.json, confounded suite: rows "
                                          r"\['dropout', 'semi', 'sw'\]\..*e.g. table2_reduced_dagger_confounded_part"):
        check(*part, "results_stem=table2_reduced_dagger_confounded")
    with pytest.raises(ConfigError, match=r"clean suite: seeds \[1, 2\]"):
        check("seeds=[0]")
    check()  # the preset as committed: every row and seed written again
    # a per-seed file re-run with one row more: its reference rows (run as seed 0) are no seed it drops
    cfg = compose_config(ROOT / "benchmarks" / "configs", "table2", [
        "--config-name", "confusion", f"results={committed / 'confusion'}", "suites=[confounded]", "seeds=[1]",
        "methods=[cnn,sw,semi]", "ablations=[]", "results_stem=table2_confusion_confounded_s1"],
        default="reduced", schema=Table2Config)
    mod.check_results_kept(cfg, mod.results_stem(cfg))
    check(*part, "results_overwrite=true")
    check(*part, results=tmp_path)
