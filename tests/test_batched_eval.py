"""Batched evaluation (routes stepped together, ended routes replaced) and route shards on
worker processes give the one-at-a-time results (small nets; at full size with
``batch_invariant``); failures stay per route; a dead worker is reported and its routes
recorded, never waited on."""

import os

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.evaluation.rollout import constant_policy
from semi_torchrl.methods import make_policy
from semi_torchrl.modules.vqvae import VQVAE

BEV = 32
ENV = dict(bev_size=BEV)
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
LAT = (4, 8, 8)


def _dicts(results):
    return [r.to_dict() for r in results]


@pytest.fixture(scope="module")
def vqvae():
    torch.manual_seed(0)
    return VQVAE(**VQ).eval()


def test_batched_routes_equal_one_at_a_time_with_replacement():
    # 3 routes in 2 slots: the slot whose route ends first takes route 2 (re-seeded, partial
    # reset). Full throttle ends the routes at different frames (they leave the road).
    kw = dict(towns=["central"], num_routes=3, max_steps=25, env_options=ENV)
    for method in ("expert", "zero"):
        one = evaluate_policy(None, method=method, batch=1, **kw)
        assert _dicts(evaluate_policy(None, method=method, batch=2, **kw)) == _dicts(one)
    throttle = constant_policy([1.0, 0.0, 0.0])
    one = evaluate_policy(throttle, method="cnn", label="t", batch=1, **kw)
    assert len({r.frames for r in one}) > 1  # routes end at different frames
    assert _dicts(evaluate_policy(throttle, method="cnn", label="t", batch=2, **kw)) == _dicts(one)


def test_batched_sequence_policy_equals_one_at_a_time(vqvae):
    # The CatFrames history of a replaced slot restarts with its new route; a random (seeded)
    # SEMI net on VQ latents drives the same frames batched as alone.
    torch.manual_seed(1)
    policy = make_policy("semi", n_s=3, latent_shape=LAT, compressor=(16,), head_hidden=(8,))
    kw = dict(method="semi", towns=["village"], num_routes=3, max_steps=20, vqvae=vqvae,
              env_options=ENV)
    one = evaluate_policy(policy, batch=1, **kw)
    assert _dicts(evaluate_policy(policy, batch=3, **kw)) == _dicts(one)
    assert _dicts(evaluate_policy(policy, batch=2, **kw)) == _dicts(one)


def test_batch_invariant_computes_only_the_stepped_rows(vqvae, monkeypatch):
    """Once no route is pending, ended slots are masked out of the step; the row-wise encoder and
    actor skip them: the network runs once per recorded frame, the encoder once per
    recorded frame plus the reset frames, and the results are one-at-a-time evaluation's."""
    from semi_torchrl.modules.transforms import VQEncode

    torch.manual_seed(1)
    policy = make_policy("semi", n_s=3, latent_shape=LAT, compressor=(16,), head_hidden=(8,))
    net_calls, frames_encoded = [], []
    net = policy.module
    forward = type(net).forward
    monkeypatch.setattr(type(net), "forward", lambda self, *a: (net_calls.append(1), forward(self, *a))[1])
    encode = VQEncode.encode

    def counted(self, pixels):
        frames_encoded.append(pixels.reshape(-1, *pixels.shape[-3:]).shape[0])
        return encode(self, pixels)

    monkeypatch.setattr(VQEncode, "encode", counted)
    throttle = {"throttle": 2.0, "brake": -5.0}  # drive, so routes end at different frames
    with torch.no_grad():
        for name, bias in throttle.items():
            net.tail.heads.heads[name][-1].bias.fill_(bias)
    kw = dict(method="semi", towns=["central"], num_routes=3, max_steps=40, vqvae=vqvae,
              env_options=ENV, batch_invariant=True)
    one = evaluate_policy(policy, batch=1, **kw)
    net_calls.clear(), frames_encoded.clear()
    # 3 routes in 3 slots, none pending: a slot is masked out from its route's end to the last one's
    batched = evaluate_policy(policy, batch=3, **kw)
    assert _dicts(batched) == _dicts(one)
    frames = [r.frames for r in one]
    assert len(set(frames)) > 1, frames  # some slots are masked out for a while
    assert len(net_calls) == sum(frames)  # one network call per recorded frame, none for masked rows
    per_frame = [n for n in frames_encoded if n == 1]  # the row-wise encoder's calls (one frame each)
    assert len(per_frame) == sum(frames) + 3  # + the 3 reset frames; masked rows never encoded


def test_batch_invariant_full_size_equals_one_at_a_time_in_process_and_on_workers():
    """At full size (the default VQ-VAE and SEMI net) the CPU kernels change with the batch's
    row count, so plain batching may drive another route than one-at-a-time evaluation (it did
    on an AVX2 host: other speeds and similarities in the last digits;
    benchmarks/results/evidence_batch_invariant.md); ``batch_invariant`` (the default) must give
    one-at-a-time's results, in process and on 2 workers."""
    from semi_torchrl.modules.vqvae import VQVAEConfig

    torch.manual_seed(0)
    vq = VQVAE(VQVAEConfig()).eval()
    policy = make_policy("semi", n_s=4, latent_shape=vq.latent_shape((64, 64)))
    heads = policy.module.tail.heads.heads
    with torch.no_grad():  # drive (throttle on, brake off), steered by the random net
        heads["throttle"][-1].bias.fill_(2.0)
        heads["brake"][-1].bias.fill_(-5.0)
    kw = dict(method="semi", towns=["central"], num_routes=3, max_steps=60, vqvae=vq,
              env_options={"bev_size": 64})
    one = _dicts(evaluate_policy(policy, batch=1, **kw))
    assert min(r["distance_m"] for r in one) > 1.0  # the routes drive, so floats matter
    assert _dicts(evaluate_policy(policy, batch=3, **kw)) == one  # the default
    assert _dicts(evaluate_policy(policy, batch=2, batch_invariant=True, parallel=True,
                                  num_workers=2, **kw)) == one


class _FailsBatched(nn.Module):
    """Raises when it sees more than one route at once: a bug only the batch shows."""

    def forward(self, speed):
        if speed.reshape(-1, 1).shape[0] > 1:
            raise RuntimeError("batch boom")
        return torch.tensor([0.5, 0.0, 0.0]).expand(*speed.shape[:-1], 3).clone()


def test_a_failing_batch_reruns_its_routes_one_at_a_time(tmp_path):
    pol = TensorDictModule(_FailsBatched(), in_keys=["speed"], out_keys=["action"])
    kw = dict(method="cnn", towns=["central"], num_routes=3, max_steps=10, env_options=ENV)
    res = evaluate_policy(pol, batch=3, jsonl_path=tmp_path / "r.jsonl", **kw)
    assert not any(r.failed for r in res) and [r.route for r in res] == [0, 1, 2]
    assert _dicts(res) == _dicts(evaluate_policy(pol, batch=1, **kw))


def test_bad_batch_and_workers_are_refused():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="batch must be an int >= 1"):
            evaluate_policy(None, method="zero", towns=["central"], batch=bad)
        with pytest.raises(ValueError, match="num_workers must be an int >= 1"):
            evaluate_policy(None, method="zero", towns=["central"], num_workers=bad)


class _DiesInWorker(nn.Module):
    """Kills its own process when it runs in a spawned worker (not in the test process)."""

    def __init__(self, parent: int) -> None:
        super().__init__()
        self.parent = parent

    def forward(self, speed):
        if os.getpid() != self.parent:
            os._exit(3)
        return torch.zeros(*speed.shape[:-1], 3)


@pytest.mark.slow
def test_worker_shards_equal_serial_and_a_dead_worker_is_reported(tmp_path):
    kw = dict(towns=["central", "village"], num_routes=2, max_steps=15, env_options=ENV)
    serial = evaluate_policy(None, method="expert", **kw)
    par = evaluate_policy(None, method="expert", parallel=True, num_workers=2, **kw)
    assert _dicts(par) == _dicts(serial)
    pol = TensorDictModule(_DiesInWorker(os.getpid()), in_keys=["speed"], out_keys=["action"])
    jsonl = tmp_path / "r.jsonl"
    with pytest.warns(UserWarning, match="worker process died"):
        res = evaluate_policy(pol, method="cnn", parallel=True, num_workers=2, jsonl_path=jsonl,
                              **kw)
    assert len(res) == 4 and all(r.failed and "died twice" in r.reason for r in res)
    assert len(jsonl.read_text().splitlines()) == 4  # recorded: a re-run can retry_failed


@pytest.mark.slow
def test_rows_share_one_worker_pool_with_the_row_by_row_results(tmp_path, monkeypatch):
    from semi_torchrl.evaluation import evaluate as ev

    kw = dict(towns=["central", "village"], num_routes=2, max_steps=15, env_options=ENV)
    rows = [dict(policy=constant_policy([0.5, 0.0, 0.0]), method="cnn", label="t", **kw),
            dict(policy=None, method="expert", **kw), dict(policy=None, method="zero", **kw)]
    by_row = [r for row in rows for r in evaluate_policy(**row)]  # serial, one row at a time
    pools = []
    real = ev.run_shards
    monkeypatch.setattr(ev, "run_shards", lambda *a, **k: pools.append(1) or real(*a, **k))
    jsonl = tmp_path / "r.jsonl"
    got = ev.evaluate_rows_local([row | {"parallel": True, "num_workers": 2} for row in rows], jsonl_path=jsonl)
    assert len(pools) == 1 and _dicts(got) == _dicts(by_row)  # one pool, the same routes in row order
    assert len(jsonl.read_text().splitlines()) == len(by_row)
    assert _dicts(ev.evaluate_rows_local(rows, jsonl_path=jsonl)) == _dicts(by_row) and len(pools) == 1  # resumed
    mixed = [rows[0] | {"parallel": True, "num_workers": 2}, rows[1]]  # rows that run differently: in turn
    assert _dicts(ev.evaluate_rows_local(mixed)) == _dicts(by_row[:8]) and len(pools) == 2
