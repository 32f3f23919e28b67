"""Evaluation: eval-time n_s history (CatFrames), no masking, failures, resume, baselines, video."""

import json
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import CatFrames, Compose

from semi_torchrl.envs.towns import eval_route_seeds
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.evaluation.report import load_results
from semi_torchrl.evaluation.rollout import (
    constant_policy,
    expert_step,
    make_eval_env,
    policy_n_s,
    zero_policy,
)
from semi_torchrl.evaluation.video import record_video
from semi_torchrl.methods import METHODS, make_policy
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform, VQEncode
from semi_torchrl.modules.vqvae import VQVAE

BEV = 32
ENV = dict(bev_size=BEV)
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
LAT = (4, 8, 8)  # VQ above on 32×32 BEVs
ROUTE0 = eval_route_seeds("central", 1)[0]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vqvae():
    torch.manual_seed(0)
    return VQVAE(**VQ).eval()


def tiny_policy(method, n_s=3):
    if method == "cnn":
        return make_policy("cnn", image_size=(BEV, BEV), channels=(4, 4), compressor=(8,), head_hidden=(4,))
    kw = dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,))
    return make_policy(method, **kw) if method == "oreo" else make_policy(method, n_s=n_s, **kw)


class Scripted(nn.Module):
    """Constant action; raises / returns NaN on chosen calls (counts calls across routes)."""

    def __init__(self, fail_on=(), nan_on=(), interrupt_on=()):
        super().__init__()
        self.calls, self.fail_on, self.nan_on, self.interrupt_on = 0, set(fail_on), set(nan_on), set(interrupt_on)

    def forward(self, speed):
        self.calls += 1
        if self.calls in self.interrupt_on:
            raise KeyboardInterrupt
        if self.calls in self.fail_on:
            raise RuntimeError("boom")
        a = torch.tensor([0.2, 0.0, 0.0]).expand(*speed.shape[:-1], 3)
        return torch.full_like(a, float("nan")) if self.calls in self.nan_on else a.clone()


def scripted(**kw):
    return TensorDictModule(Scripted(**kw), in_keys=["speed"], out_keys=["action"])


def all_transforms(t):
    return [x for sub in t for x in all_transforms(sub)] if isinstance(t, Compose) else [t]


def test_catframes_history_is_last_n_s_frames_padded_with_first_at_reset(vqvae):
    n_s, T = 3, 5
    env = make_eval_env("central", ROUTE0, method="semi", vqvae=vqvae, n_s=n_s, max_steps=20, **ENV)
    assert tuple(env.observation_spec["latent"].shape) == (n_s, *LAT)
    for _ in range(2):  # the second rollout checks the history is reset with the episode
        td = env.rollout(T, zero_policy(), break_when_any_done=True)
        pix = torch.cat([td["pixels"], td["next", "pixels"][-1:]])  # frames 0..T
        with torch.no_grad():
            per_frame = vqvae.encode(pix)  # [T+1, D, h, w]
        for t in range(T):
            want = torch.stack([per_frame[max(0, t - n_s + 1 + j)] for j in range(n_s)])
            torch.testing.assert_close(td["latent"][t], want)  # oldest first, frame 0 repeated
            want_next = torch.stack([per_frame[max(0, t + 1 - n_s + 1 + j)] for j in range(n_s)])
            torch.testing.assert_close(td["next", "latent"][t], want_next)
        assert (td["latent"][0] == td["latent"][0, :1]).all()  # pure padding at the start
    env.close()


@pytest.mark.parametrize("method", METHODS)
def test_eval_pipeline_has_no_masking_and_the_right_latent(method, vqvae):
    env = make_eval_env("central", ROUTE0, method=method, vqvae=vqvae, n_s=3, **ENV)
    ts = all_transforms(env.transform)
    assert not any(isinstance(t, (SemanticMaskTransform, RandomDropoutTransform)) for t in ts)
    assert any(isinstance(t, VQEncode) for t in ts) == (method != "cnn")
    assert any(isinstance(t, CatFrames) for t in ts) == (method in ("sw", "semi", "dropout"))
    keys = env.observation_spec.keys()
    assert "masked_latent" not in keys
    if method == "cnn":
        assert "latent" not in keys
    else:
        want = LAT if method == "oreo" else (3, *LAT)
        assert tuple(env.observation_spec["latent"].shape) == want
    env.close()


@pytest.mark.parametrize("method", ["cnn", "oreo", "semi"])
def test_every_kind_of_policy_drives_a_route(method, vqvae):
    (r,) = evaluate_policy(tiny_policy(method), method=method, towns=["central"], num_routes=1,
                           max_steps=4, vqvae=vqvae, env_options=ENV)
    assert not r.failed, r.reason
    assert 1 <= r.frames <= 4 and r.method == method and r.seed == 0


def test_latent_method_without_vqvae_or_with_wrong_shapes_fails_fast(vqvae):
    with pytest.raises(ValueError, match="vqvae"):
        evaluate_policy(tiny_policy("semi"), method="semi", towns=["central"], num_routes=1,
                        max_steps=2, env_options=ENV)
    with pytest.raises(ValueError, match="n_s=3"):
        evaluate_policy(tiny_policy("semi"), method="semi", towns=["central"], num_routes=1,
                        max_steps=2, vqvae=vqvae, n_s=4, env_options=ENV)
    with pytest.raises(ValueError, match="expects latent"):  # trained on 64×64, evaluated on 32
        evaluate_policy(tiny_policy("oreo"), method="oreo", towns=["central"], num_routes=1,
                        max_steps=2, vqvae=vqvae, env_options=dict(bev_size=64))
    assert policy_n_s(tiny_policy("semi", n_s=5)) == 5 and policy_n_s(tiny_policy("oreo")) is None


def test_raising_and_nan_policies_are_recorded_failures_and_evaluation_goes_on(tmp_path):
    jsonl = tmp_path / "routes.jsonl"
    # call 3 raises (route 0, third frame); route 1 drives normally (one route at a time, so
    # calls count frames; tests/test_batched_eval.py covers failures inside a batch)
    res = evaluate_policy(scripted(fail_on={3}), method="cnn", towns=["central"], num_routes=2,
                          max_steps=5, env_options=ENV, jsonl_path=jsonl, batch=1)
    assert [r.failed for r in res] == [True, False]
    assert res[0].reason == "RuntimeError: boom" and res[0].frames == 2
    assert res[1].frames == 5
    (nan,) = evaluate_policy(scripted(nan_on={1}), method="cnn", towns=["central"],
                             num_routes=1, max_steps=5, env_options=ENV, label="nan", batch=1)
    assert nan.failed and "ValueError" in nan.reason and "finite" in nan.reason
    assert [r.failed for r in load_results(jsonl)] == [True, False]


def test_partial_jsonl_survives_interruption_and_resume_skips_finished_routes(tmp_path):
    jsonl = tmp_path / "routes.jsonl"
    kw = dict(method="cnn", towns=["central"], max_steps=3, env_options=ENV, jsonl_path=jsonl,
              batch=1)
    with pytest.raises(KeyboardInterrupt):  # interrupted on route 1's first frame
        evaluate_policy(scripted(interrupt_on={4}), num_routes=3, **kw)
    assert [r.route for r in load_results(jsonl)] == [0]
    with open(jsonl, "a") as f:
        f.write('{"town": "central", "rou')  # a write torn by the interruption
    pol = scripted()
    with pytest.warns(UserWarning, match="truncated"):
        res = evaluate_policy(pol, num_routes=3, **kw)
    assert [r.route for r in res] == [0, 1, 2] and not any(r.failed for r in res)
    assert pol.module.calls == 2 * 3  # only routes 1 and 2 were driven
    lines = jsonl.read_text().splitlines()
    assert len(lines) == 3 and all(json.loads(ln) for ln in lines)
    pol2 = scripted()
    again = evaluate_policy(pol2, num_routes=3, **kw)
    assert pol2.module.calls == 0 and [r.key for r in again] == [r.key for r in res]


def test_expert_row_outdrives_the_zero_action_row():
    kw = dict(towns=["central"], num_routes=1, max_steps=30, env_options=ENV)
    (expert,) = evaluate_policy(None, method="expert", **kw)
    (zero,) = evaluate_policy(None, method="zero", **kw)
    assert expert.method == "expert" and zero.method == "zero"
    assert not expert.failed and not expert.collided and expert.timesteps == 30
    # The ego starts at rest: zero action never moves it, the expert drives off along the route.
    assert zero.distance_m == pytest.approx(0.0, abs=0.5) and expert.distance_m > 10.0


def test_expert_step_executes_the_noisy_expert_action_and_ends_with_the_episode():
    import numpy as np

    env = make_eval_env("central", ROUTE0, method="expert", max_steps=2, expert=True, **ENV)
    executed, step = [], env.step
    env.step = lambda td: (executed.append(td["action"].clone()), step(td))[1]
    td, rng, ref = env.reset(), np.random.default_rng(3), np.random.default_rng(3)
    expected = []
    for _ in range(2):
        expected.append(np.clip(td["expert_action"].numpy() + ref.normal(0.0, 0.5, 3), [0, 0, -1], [1, 1, 1]))
        td["action"] = torch.full((3,), 7.0)  # a policy's output beside the expert: not executed
        td = expert_step(td, env, rng, 0.5)
        if td is None:
            break
    assert td is None and len(executed) == 2  # max_steps=2: the second step ends the episode
    for got, want in zip(executed, expected, strict=True):
        assert torch.allclose(got, torch.as_tensor(want, dtype=torch.float32))
    env.close()


def test_zero_policy_outputs_zero_actions():
    env = make_eval_env("central", ROUTE0, method="zero", max_steps=10, **ENV)
    td = env.rollout(4, zero_policy())
    assert td["action"].shape == (4, 3) and (td["action"] == 0).all()
    env.close()


def test_record_video_writes_an_upscaled_gif(tmp_path):
    path = record_video(None, "central", ROUTE0, tmp_path / "v.gif", method="expert",
                        max_steps=5, env_options=ENV)
    assert path.exists() and path.stat().st_size > 0
    frames = iio.imread(path)
    assert frames.shape == (6, 4 * BEV, 4 * BEV, 3)  # 5 steps + the last observation
    assert frames[0].std() > 0  # not a blank image
    with pytest.raises(ValueError, match=".gif"):
        record_video(None, "central", ROUTE0, tmp_path / "v.avi", method="zero")


@pytest.mark.slow
def test_parallel_env_gives_the_serial_results():
    kw = dict(towns=["central"], num_routes=2, max_steps=25, env_options=ENV)
    for method in ("expert", "zero"):
        serial = evaluate_policy(None, method=method, **kw)
        par = evaluate_policy(None, method=method, parallel=True, **kw)
        assert [r.to_dict() for r in par] == [r.to_dict() for r in serial]
    # Full throttle straight ahead ends the two routes at different frames (route 0 leaves the
    # road first): the partial steps of the batch must keep the other route going.
    policy = constant_policy([1.0, 0.0, 0.0])
    serial = evaluate_policy(policy, method="cnn", label="throttle", **kw)
    par = evaluate_policy(policy, method="cnn", label="throttle", parallel=True, **kw)
    assert serial[0].frames != serial[1].frames and min(r.frames for r in serial) < 25
    assert [r.to_dict() for r in par] == [r.to_dict() for r in serial]


def _fake_sampler(method, n_s):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from semi_torchrl.data.sequences import SequenceSampler

    n = 8
    td = TensorDict({
        "pixels": torch.randint(0, 256, (n, 3, BEV, BEV), dtype=torch.uint8),
        "latent": torch.randn(n, *LAT), "codes": torch.randint(0, 8, (n, *LAT[1:])),
        "speed": torch.rand(n, 1), "action": torch.rand(n, 3),
        "episode": torch.zeros(n, dtype=torch.int64), "step": torch.arange(n),
    }, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    keys = ("pixels",) if method == "cnn" else ("latent", "codes")
    return SequenceSampler(rb, n_s, seq_keys=keys), rb


@pytest.mark.slow
def test_evaluate_recipe_end_to_end(tmp_path):
    from semi_torchrl.trainers import train_policy, train_vqvae

    _, rb = _fake_sampler("semi", 3)
    train_vqvae(rb, dict(steps=1, batch_size=2, vqvae=VQ), tmp_path / "vq")
    pol = dict(latent_shape=LAT, compressor=(8,), head_hidden=(4,))
    ckpts = []
    for method, n_s, extra in (("semi", 3, {"n_s": 3}), ("cnn", 1, {})):
        policy = pol | extra if method != "cnn" else dict(image_size=(BEV, BEV), channels=(4,),
                                                          compressor=(4,), head_hidden=(4,))
        cfg = dict(method=method, steps=1, batch_size=2, num_codes=8, policy=policy)
        train_policy(_fake_sampler(method, n_s)[0], cfg, tmp_path / method)
        ckpts.append(str(tmp_path / method / f"policy_{method}.pt"))
    out = tmp_path / "eval"
    cmd = [sys.executable, str(REPO / "recipes" / "evaluate.py"), f"checkpoints=[{','.join(ckpts)}]",
           f"vqvae={tmp_path / 'vq' / 'vqvae.pt'}", "towns=[central,village]", "num_routes=2",
           "max_steps=4", "expert=true", "zero=true", f"out_dir={out}", "video_max_steps=3", "plots=true"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Collision Rate" in proc.stdout
    res = load_results(out / "routes.jsonl")
    assert {r.method for r in res} == {"semi", "cnn", "expert", "zero"}
    assert len(res) == 4 * 2 * 2 and not any(r.failed for r in res)
    for name in ("report.md", "results.json", "collision_rate.png"):
        assert (out / name).stat().st_size > 0
    assert sorted(p.name for p in (out / "videos").iterdir()) == [
        "semi_central.gif", "semi_central.mp4", "semi_village.gif", "semi_village.mp4"]
    assert not (tmp_path / "outputs").exists()  # hydra made no run dir
    rerun = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0 and len((out / "routes.jsonl").read_text().splitlines()) == 16


def test_first_route_drives_the_later_evaluation_routes_under_their_own_indices():
    """first_route=k drives eval_route_seeds(town, k + n)[k:], recorded as routes k..k+n-1, the
    same drive as that route inside a longer evaluation; bad offsets are refused."""
    kw = dict(method="expert", towns=["central"], max_steps=4, env_options=ENV, batch=1)
    (late,) = evaluate_policy(None, num_routes=1, first_route=2, **kw)
    assert late.route == 2 and late.route_seed == eval_route_seeds("central", 3)[2] != ROUTE0
    third = evaluate_policy(None, num_routes=3, **kw)[2]
    assert (third.route, third.route_seed, third.distance_m) == (late.route, late.route_seed, late.distance_m)
    (again,) = evaluate_policy(None, num_routes=1, first_route=2, routes=[2], **kw)
    assert again.key == late.key
    for bad, match in ((dict(first_route=-1), "first_route"), (dict(first_route=2, routes=[0]), r"outside \[2, 3\)"),
                       (dict(first_route=1, route_seeds=[5]), "route_seeds")):
        with pytest.raises(ValueError, match=match):
            evaluate_policy(None, num_routes=1, **kw | bad)
