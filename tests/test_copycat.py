"""The copycat probe (semi_torchrl/evaluation/copycat.py, recipes/copycat.py): the brake-light
intervention changes only the light, and the effect is the pedal difference it makes.

The counterfactual with the light as the env drew it must be the policy's observed input bit
for bit (else the effect measures a rendering or encoding difference, not the light), and the
other one must differ from it exactly on the frames the light changes. The probe's env lights
the lamp from the expert's previous command, as the collection does, never from the DART noise
on the executed action (docs/protocol.md, "The confounded suite").
"""

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD
from semi_torchrl.envs.towns import eval_route_seeds
from semi_torchrl.evaluation.baselines import constant_policy
from semi_torchrl.evaluation.copycat import (
    brake_light_counterfactuals,
    make_probe_env,
    mean_over_seeds,
    record_copycat,
    summarize_copycat,
)
from semi_torchrl.evaluation.rollout import expert_step
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.utils.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def recipe():
    """``recipes/copycat.py`` (not a package) as a module, to call its ``main(argv)``."""
    spec = importlib.util.spec_from_file_location("recipe_copycat", ROOT / "recipes" / "copycat.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its schema dataclass looks its module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("light_source", ["expert", "action"])
@pytest.mark.parametrize("method", ["semi", "cnn"])
def test_the_observed_light_reproduces_the_input_and_the_other_changes_it(method, light_source):
    """On the probe's own env: "expert" with the expert driving under DART noise, as the probe
    does (route 7 of central: the expert brakes within 30 frames), its light exactly the
    expert's previous label; "action" (the earlier design) with a hard brake every third frame."""
    torch.manual_seed(0)
    vq = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    seed = int(eval_route_seeds("central", 8)[7])
    env = make_probe_env("central", seed, method=method, vqvae=vq if method == "semi" else None,
                         max_steps=30, bev_size=32, light_source=light_source)
    encoder = VQEncode(vq) if method == "semi" else None
    key = "latent" if method == "semi" else "pixels"
    td, rng, prev_label = env.reset(), np.random.default_rng(0), 0.0
    lit = dark = 0
    for k in range(30):
        cf = brake_light_counterfactuals(td, env, encoder)
        light = bool(env.prev_brake > BRAKE_LIGHT_THRESHOLD)
        assert torch.equal(cf[light][key], td[key]), k
        assert not torch.equal(cf[not light][key], td[key]), k
        if method == "semi":  # only the newest frame of the sequence is re-rendered
            assert torch.equal(cf[not light][key][:-1], td[key][:-1])
        lit, dark = lit + light, dark + (not light)
        if light_source == "expert":  # the label lights it, the noise never does
            assert light == (prev_label > BRAKE_LIGHT_THRESHOLD), k
            prev_label = float(td["expert_action"][1])
            td = expert_step(td, env, rng, 0.1)
            if td is None:
                break
            continue
        # brake hard every third frame, so the light turns on and off
        td["action"] = torch.tensor([0.3, 1.0 if k % 3 == 0 else 0.0, 0.0])
        td = env.step(td)
        if td["next", "done"].item():
            break
        td = step_mdp(td)
    env.close()
    assert lit and dark


def test_a_missing_suite_or_row_is_refused_naming_what_exists(tmp_path):
    main = recipe().main
    with pytest.raises(ConfigError, match="suite_dir is required"):
        main([])
    with pytest.raises(ConfigError, match="is not a directory"):
        main([f"suite_dir={tmp_path / 'nowhere'}"])
    (tmp_path / "sw_s0" / "stages").mkdir(parents=True)
    (tmp_path / "sw_s0" / "stages" / "evaluate.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"no finished run of \['semi'\].*it has \['sw'\]"):
        main([f"suite_dir={tmp_path}", "rows=[semi]"])
    with pytest.raises(ConfigError, match="light_source must be one of action, expert, got 'noisy'"):
        main([f"suite_dir={tmp_path}", "light_source=noisy"])
    with pytest.raises(ValueError, match="light_source must be one of action, expert, got 'noisy'"):
        record_copycat(constant_policy([0.0, 0.0, 0.0]), "cnn", None, "central", [1000010], bev_size=32,
                       light_source="noisy")


def test_the_effect_is_the_pedal_difference_on_the_same_frames():
    on = np.array([[0.2, 0.5, 0.0], [0.0, 0.3, 0.0]])
    off = np.array([[0.4, 0.1, 0.0], [0.0, 0.1, 0.0]])
    rec = {"speed": np.array([5.0, 0.0]), "light": np.array([True, False]), "on": on, "off": off,
           "observed": on, "expert": np.zeros((2, 3)), "window_on": on + 0.1, "window_off": off}
    s = summarize_copycat(rec)
    assert s["brake_effect_window"] == pytest.approx(0.4)
    assert s["brake_effect"] == pytest.approx(0.3) and s["brake_effect_moving"] == pytest.approx(0.4)
    assert s["throttle_effect"] == pytest.approx(-0.1)
    assert s["command_effect_ms2"] == pytest.approx(4.0 * -0.1 - 8.0 * 0.3)  # ACCEL_MAX, BRAKE_MAX
    assert s["observed_brake_when_lit"] == pytest.approx(0.5) and s["light_on_share"] == 0.5
    per_seed = [{"row": "semi", "seed": k, **s, "brake_effect": 0.1 * k} for k in (0, 1)]
    table = mean_over_seeds(per_seed)
    assert table["semi"]["brake_effect"] == pytest.approx(0.05) and table["semi"]["seeds"] == [0, 1]


def test_record_and_recipe_on_a_pixel_policy(tmp_path, capsys):
    """A constant pixel policy cannot read the light: its effect is exactly 0 on every frame; the
    recipe's --help prints its keys (usage, not an error)."""
    seeds = [int(s) for s in eval_route_seeds("central", 11)[10:]]
    rec = record_copycat(constant_policy([0.2, 0.3, 0.0]), "cnn", None, "central", seeds,
                         bev_size=32, max_steps=12)
    assert len(rec["on"]) == len(rec["speed"]) == 12 and not (rec["on"] - rec["off"]).any()
    assert summarize_copycat(rec)["brake_effect"] == 0.0
    with pytest.raises(SystemExit) as e:
        recipe().main(["--help"])
    assert e.value.code == 0 and "suite_dir = '???'" in capsys.readouterr().out


class _RandomFrames:
    """A batch source of random 32x32 frames: enough to give a CNN policy a checkpoint."""

    def sample(self, batch_size):
        from tensordict import TensorDict

        g = torch.Generator().manual_seed(0)
        return TensorDict({"pixels": torch.randint(0, 255, (batch_size, 3, 32, 32), dtype=torch.uint8, generator=g),
                           "speed": torch.rand(batch_size, 1, generator=g),
                           "action": torch.rand(batch_size, 3, generator=g)}, batch_size=[batch_size])


def test_the_recipe_measures_each_finished_run_of_a_suite(tmp_path):
    """A suite of one finished run (its stage markers and a barely trained CNN policy): the
    recipe loads the evaluated policy, measures it and writes both files under out_dir."""
    from semi_torchrl.trainers import train_policy

    cfg = dict(method="cnn", steps=2, batch_size=2, ckpt_every=2, val_every=2,
               policy={"image_size": [32, 32], "channels": [4], "compressor": [8], "head_hidden": [4]})
    train_policy(_RandomFrames(), cfg, tmp_path / "p", progress=False, logger=None)
    stages = tmp_path / "suite" / "cnn_s0" / "stages"
    stages.mkdir(parents=True)
    results = {"collect": {"bev_size": 32}, "evaluate": {},
               "policy": {"method": "cnn", "checkpoint": str(tmp_path / "p" / "policy_cnn.pt")}}
    for name, result in results.items():
        (stages / f"{name}.json").write_text(json.dumps({"result": result}))
    argv = [f"suite_dir={tmp_path / 'suite'}", "routes=1", "max_steps=8", f"out_dir={tmp_path / 'out'}", "name=c"]
    out = recipe().main(argv)
    run = out["runs"]["cnn_s0"]
    assert run["frames"] == 8 and run["method"] == "cnn" and out["rows"]["cnn"]["seeds"] == [0]
    assert run["vqvae"] is None  # a pixel method drives without one
    saved = json.loads((tmp_path / "out" / "c.json").read_text())
    assert saved["runs"]["cnn_s0"]["brake_effect"] == pytest.approx(run["brake_effect"])
    command = " ".join(["python recipes/copycat.py", *argv])  # the command as typed, not pytest's
    assert saved["meta"]["command"] == command and saved["meta"]["config"]["light_source"] == "expert"
    md = (tmp_path / "out" / "c.md").read_text()
    assert "| cnn | 1 |" in md and f"Command: `{command}`" in md and "light_source=expert" in md


def test_env_options_override_the_runs_own_for_every_probed_run(tmp_path, monkeypatch):
    """A run re-tested under another protocol (its evaluate stage started braked) is probed as
    the rows it is compared with: ``env_options`` is merged over the run's own."""
    mod = recipe()
    stages = tmp_path / "suite" / "semi_s3" / "stages"
    stages.mkdir(parents=True)
    (stages / "evaluate.json").write_text(json.dumps(
        {"result": {}, "config": {"eval": {"env_options": {"start_braked": True, "policy_frequency": 10}}}}))
    seen = []
    monkeypatch.setattr(mod, "load_run", lambda run_dir: ("semi", "ckpt", None, None, 32, None))
    monkeypatch.setattr(mod, "copycat_effect", lambda *a, env_options, **k: seen.append(env_options) or {})
    monkeypatch.setattr(mod, "mean_over_seeds", lambda runs: {})
    monkeypatch.setattr(mod, "_markdown", lambda *a: [])
    mod.main([f"suite_dir={tmp_path / 'suite'}", "+env_options.start_braked=false", f"out_dir={tmp_path / 'out'}"])
    assert seen == [{"start_braked": False, "policy_frequency": 10}]


def test_a_moved_suite_finds_its_per_seed_files_under_the_new_suite_dir(tmp_path):
    mod = recipe()
    (tmp_path / "new" / "data_s1" / "vqvae").mkdir(parents=True)
    (tmp_path / "new" / "vqvae").mkdir()
    for p in (tmp_path / "new" / "data_s1" / "vqvae" / "vqvae.pt", tmp_path / "new" / "vqvae" / "vqvae.pt"):
        p.write_bytes(b"x")
    old = str(tmp_path / "old" / "data_s1" / "vqvae" / "vqvae.pt")
    # the longest tail wins: seed 1's own file, not the suite's shared one
    assert mod._rerooted(old, tmp_path / "new") == str(tmp_path / "new" / "data_s1" / "vqvae" / "vqvae.pt")
    assert mod._rerooted(str(tmp_path / "old" / "elsewhere.pt"), tmp_path / "new") == str(tmp_path / "old" / "elsewhere.pt")


@pytest.mark.slow
def test_each_run_of_a_per_seed_suite_is_probed_with_its_own_vqvae(tmp_path, smoke_run):
    """table2's data_per_seed layout: <suite>/<row>_s<seed>/ whose vqvae marker names
    <suite>/data_s<seed>/vqvae/vqvae.pt. Two copies of the session's smoke run, seed 1's VQ-VAE
    perturbed and its marker naming the file where the suite was before it moved: each run is
    probed with its own VQ-VAE, and the two give different pedals."""
    from semi_torchrl.trainers.checkpoint import atomic_save

    run, suite = smoke_run[0], tmp_path / "suite"
    base = json.loads((run / "stages" / "vqvae.json").read_text())
    src = run / base["result"]["checkpoint"]
    for s in (0, 1):
        shutil.copytree(run, suite / f"semi_s{s}", ignore=shutil.ignore_patterns("dataset", "eval", "report"))
        ck = torch.load(src, map_location="cpu", weights_only=True)
        if s:
            ck["model"] = {k: v + 0.05 * torch.randn_like(v) if v.is_floating_point() else v
                           for k, v in ck["model"].items()}
        (suite / f"data_s{s}" / "vqvae").mkdir(parents=True)
        atomic_save(ck, suite / f"data_s{s}" / "vqvae" / "vqvae.pt")
        recorded = (tmp_path / "old_suite" if s else suite) / f"data_s{s}" / "vqvae" / "vqvae.pt"
        (suite / f"semi_s{s}" / "stages" / "vqvae.json").write_text(json.dumps(
            {**base, "result": {"checkpoint": str(recorded), "reused": True}, "paths": []}))
    (suite / "data_s0" / "stages").mkdir()  # a data dir is no run: it has no evaluate marker
    out = recipe().main([f"suite_dir={suite}", "routes=1", "max_steps=6", f"out_dir={tmp_path / 'out'}"])
    runs = out["runs"]
    assert sorted(runs) == ["semi_s0", "semi_s1"] and out["rows"]["semi"]["seeds"] == [0, 1]
    for s in (0, 1):
        assert runs[f"semi_s{s}"]["vqvae"] == str(suite / f"data_s{s}" / "vqvae" / "vqvae.pt")
    assert runs["semi_s0"]["brake_light_off"] != runs["semi_s1"]["brake_light_off"]
    assert str(suite / "data_s1" / "vqvae" / "vqvae.pt") in (tmp_path / "out" / "copycat.md").read_text()


def test_the_window_counterfactual_redraws_every_frame_of_the_window():
    """A sequence input: with the light dark on every frame driven (a policy that never brakes,
    ``light_source="action"``), the dark window counterfactual is the observed input bit for
    bit; the lit one differs on every frame of the window, not only the newest."""
    from collections import deque

    from semi_torchrl.evaluation.copycat import window_counterfactuals

    torch.manual_seed(0)
    vq = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    env = make_probe_env("central", int(eval_route_seeds("central", 1)[0]), method="semi", vqvae=vq,
                         max_steps=8, bev_size=32, light_source="action")
    encoder, td = VQEncode(vq), env.reset()
    n_s = td["latent"].shape[0]
    history = {True: deque(maxlen=n_s), False: deque(maxlen=n_s)}
    for k in range(n_s + 2):
        cf = window_counterfactuals(td, env, encoder, history)
        assert not env.prev_brake > BRAKE_LIGHT_THRESHOLD
        assert torch.equal(cf[False]["latent"], td["latent"]), k
        assert all(not torch.equal(cf[True]["latent"][i], td["latent"][i]) for i in range(n_s)), k
        td["action"] = torch.tensor([0.3, 0.0, 0.0])
        td = step_mdp(env.step(td))
    env.close()
    rec = record_copycat(constant_policy([0.2, 0.3, 0.0]), "semi", vq, "central",
                         [int(eval_route_seeds("central", 1)[0])], bev_size=32, max_steps=4)
    assert len(rec["window_on"]) == 4 and summarize_copycat(rec)["brake_effect_window"] == 0.0
