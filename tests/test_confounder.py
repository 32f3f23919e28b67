"""The confounded suite's brake light as a proxy of the label, measured from stored pixels
(semi_torchrl/data/inspection.py, ``confounder_strength``; docs/protocol.md, "The confounded
suite"): a collection lights it from the expert's previous label, so it predicts the label's
brake; a clean dataset never shows it; DART noise lights it only under the earlier design."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from semi_torchrl import data as ds
from semi_torchrl.envs.bev import BRAKE_LIGHT, PALETTE

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Tiny collections at bev_size 32 with the collection recipe's DART noise: confounded (the
    light from the expert's label, the default), the earlier design (from the executed action)
    and clean. Seed 1's 200 frames hold 15 braking frames (a few seconds each)."""
    root = tmp_path_factory.mktemp("confounder")
    out = {}
    for name, frames, opts in (("confounded", 200, {"confounded": True}),
                               ("action", 100, {"confounded": True, "light_source": "action"}),
                               ("clean", 100, {})):
        ds.collect(root / name, frames=frames, seed=1, episode_len=100, noise=0.1, progress=False,
                   env_options={"bev_size": 32, **opts})
        out[name] = root / name
    return out


def test_the_confounded_light_predicts_the_label_and_is_its_previous_brake(datasets):
    c = ds.confounder_strength(datasets["confounded"])
    assert c["frames"] >= 200 and c["brake_threshold"] == 0.1
    assert c["auc"] > 0.7 and 0 < c["lit_share"] < 0.5 and c["brake_share"] > 0
    assert c["brake_when_lit"] > 5 * c["brake_when_dark"]
    assert c["brake_given_prev_brake"] > 5 * c["brake_given_prev_no_brake"]  # the label copies itself
    assert c["light_follows_previous_label"] == 1.0  # the light is the expert's label at t-1, exactly
    rb, _ = ds.load_dataset(datasets["confounded"])
    assert ds.confounder_strength(rb) == c  # a buffer reads the same


def test_a_clean_dataset_is_never_lit_and_noise_lights_the_earlier_design(datasets):
    clean = ds.confounder_strength(datasets["clean"])
    assert clean["lit_share"] == 0.0 and clean["brake_when_lit"] is None and clean["auc"] == 0.5
    assert ds.confounder_strength(datasets["action"])["light_follows_previous_label"] < 0.9


def test_the_auc_is_the_pairwise_probability_with_ties_half():
    """Against the definition: P(score(brake frame) > score(other frame)) + P(tie) / 2."""
    rng = np.random.default_rng(0)
    n = 64
    lit = rng.random(n) < 0.3
    brake = np.where(lit, rng.random(n), 0.2 * rng.random(n))
    px = torch.zeros(n, 3, 8, 8, dtype=torch.uint8)
    px[torch.from_numpy(lit), :, 3, 4] = torch.from_numpy(PALETTE[BRAKE_LIGHT])
    px[:, 0, 0, 0] = 255  # red and a yellow-ish pixel elsewhere are not the light
    px[:, 1, 0, 1] = 255
    frames = TensorDict({"pixels": px, "action": torch.from_numpy(np.stack([0 * brake, brake, 0 * brake], 1)).float(),
                         "episode": torch.arange(n) // 16, "step": torch.arange(n) % 16}, [n])
    c = ds.confounder_strength(frames, brake_threshold=0.15, chunk=5)
    pos, s = brake > 0.15, lit.astype(float)
    diff = s[pos][:, None] - s[~pos][None, :]
    assert c["auc"] == pytest.approx((diff > 0).mean() + 0.5 * (diff == 0).mean())
    assert c["lit_share"] == pytest.approx(lit.mean())
    assert c["brake_when_lit"] == pytest.approx(brake[lit].mean())


@pytest.mark.parametrize("bad", [1.5, -0.1, float("nan"), "high", True])
def test_a_bad_threshold_is_one_line_naming_it(bad):
    frames = TensorDict({"pixels": torch.zeros(2, 3, 4, 4, dtype=torch.uint8), "action": torch.zeros(2, 3),
                         "episode": torch.zeros(2, dtype=torch.long), "step": torch.arange(2)}, [2])
    with pytest.raises(ValueError, match=r"^brake_threshold must be a number in \[0, 1\].*got") as e:
        ds.confounder_strength(frames, brake_threshold=bad)
    assert "\n" not in str(e.value) and repr(bad) in str(e.value)


def test_the_summarize_recipe_reports_the_light(datasets, capsys):
    spec = importlib.util.spec_from_file_location("recipe_summarize", ROOT / "recipes" / "summarize.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    s = mod.main([f"dataset_dir={datasets['confounded']}", "verify=cheap"])
    assert s["confounder"] == ds.confounder_strength(datasets["confounded"])
    assert "brake light: lit on" in capsys.readouterr().out
    assert mod.main([f"dataset_dir={datasets['clean']}", "verify=none"])["confounder"]["lit_share"] == 0.0
