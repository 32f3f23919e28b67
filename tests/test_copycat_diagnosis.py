"""benchmarks/copycat_diagnosis.py: the brake-light intervention changes only the light.

The counterfactual with the light as the env drew it must be the policy's observed input bit
for bit (else the effect measures a rendering or encoding difference, not the light), and the
other one must differ from it exactly on the frames the light changes.
"""

import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import step_mdp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from copycat_diagnosis import counterfactuals  # noqa: E402

from semi_torchrl.utils.config import ConfigError  # noqa: E402
from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds  # noqa: E402
from semi_torchrl.evaluation.rollout import make_eval_env  # noqa: E402
from semi_torchrl.modules.transforms import VQEncode  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402


@pytest.mark.parametrize("method", ["semi", "cnn"])
def test_the_observed_light_reproduces_the_input_and_the_other_changes_it(method):
    torch.manual_seed(0)
    vq = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    seed = int(eval_route_seeds("central", 1)[0])
    env = make_eval_env("central", seed, method=method, vqvae=vq if method == "semi" else None,
                        max_steps=30, expert=True, confounded=True, bev_size=32)
    encoder = VQEncode(vq) if method == "semi" else None
    key = "latent" if method == "semi" else "pixels"
    td = env.reset()
    lit = dark = 0
    for k in range(30):
        cf = counterfactuals(td, env, encoder)
        light = bool(env.prev_brake > BRAKE_LIGHT_THRESHOLD)
        assert torch.equal(cf[light][key], td[key]), k
        assert not torch.equal(cf[not light][key], td[key]), k
        if method == "semi":  # only the newest frame of the sequence is re-rendered
            assert torch.equal(cf[not light][key][:-1], td[key][:-1])
        lit, dark = lit + light, dark + (not light)
        # brake hard every third frame, so the light turns on and off
        td["action"] = torch.tensor([0.3, 1.0 if k % 3 == 0 else 0.0, 0.0])
        td = env.step(td)
        if td["next", "done"].item():
            break
        td = step_mdp(td)
    env.close()
    assert lit and dark


def test_a_missing_suite_or_row_is_refused_naming_what_exists(tmp_path):
    from copycat_diagnosis import main

    with pytest.raises(ConfigError, match="is not a directory"):
        main([f"suite_dir={tmp_path / 'nowhere'}"])
    (tmp_path / "sw_s0" / "stages").mkdir(parents=True)
    (tmp_path / "sw_s0" / "stages" / "evaluate.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"no finished run of \['semi'\].*it has \['sw'\]"):
        main([f"suite_dir={tmp_path}", "rows=[semi]"])


def test_the_effect_is_the_pedal_difference_on_the_same_frames():
    import numpy as np
    from copycat_diagnosis import summarize

    on = np.array([[0.2, 0.5, 0.0], [0.0, 0.3, 0.0]])
    off = np.array([[0.4, 0.1, 0.0], [0.0, 0.1, 0.0]])
    rec = {"speed": np.array([5.0, 0.0]), "light": np.array([True, False]), "on": on, "off": off,
           "observed": on, "expert": np.zeros((2, 3))}
    s = summarize(rec)
    assert s["brake_effect"] == pytest.approx(0.3) and s["brake_effect_moving"] == pytest.approx(0.4)
    assert s["throttle_effect"] == pytest.approx(-0.1)
    assert s["command_effect_ms2"] == pytest.approx(4.0 * -0.1 - 8.0 * 0.3)  # ACCEL_MAX, BRAKE_MAX
    assert s["observed_brake_when_lit"] == pytest.approx(0.5) and s["light_on_share"] == 0.5
