"""The pickle-free export (``config.json`` + ``model.safetensors``) beside each training checkpoint:
it loads without ``torch.load`` to the very same modules, another code version is named, a newer
format is refused, damage is one line naming the file, a failed write changes nothing, and the
checkpoints from before exports still load."""

import json
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.methods import METHODS
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers import export as ex
from semi_torchrl.trainers import (
    load_policy,
    load_policy_vqvae,
    load_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.trainers.checkpoint import (
    CheckpointError,
    DamagedCheckpointError,
    atomic_save,
    load_checkpoint,
)
from semi_torchrl.utils import __version__, io

LAT = (4, 4, 4)
VQ = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
POLICY = {"sw": dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,)),
          "oreo": dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,)),
          "cnn": dict(image_size=(16, 16), channels=(8, 8), compressor=(16,), head_hidden=(8,))}


def _buffer(n: int = 40, ep_len: int = 10, seed: int = 0) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        "pixels": torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g),
        "latent": torch.randn(n, *LAT, generator=g), "codes": torch.randint(0, 8, (n, 4, 4), generator=g),
        "speed": torch.rand(n, 1, generator=g), "action": torch.rand(n, 3, generator=g),
        "episode": torch.arange(n) // ep_len, "step": torch.arange(n) % ep_len}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    return rb


def _sampler(method: str, seed: int = 0, extra: tuple[str, ...] = ()) -> SequenceSampler:
    m = METHODS[method]
    return SequenceSampler(_buffer(seed=seed), m.n_s(4), seq_keys=tuple(dict.fromkeys((*m.frame_keys, *extra))))


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict[str, Path]:
    """A VQ-VAE, an SW policy whose best-validation step (1, of 4) is not its last, an oreo
    policy (its file holds a fine-tuned VQ-VAE) and a CNN policy: each with its export."""
    root = tmp_path_factory.mktemp("ckpts")
    train_vqvae(_buffer(), dict(steps=2, batch_size=4, ckpt_every=2, vqvae=VQ), root / "vqvae",
                logger=None, progress=False)
    # lr 1: the validation loss rises after step 1, so "best" (step 1) is not the last (step 4)
    train_policy(_sampler("sw"), dict(method="sw", steps=4, batch_size=4, lr=1.0, num_codes=8, ckpt_every=4,
                                      val_every=1, val_size=8, policy=POLICY["sw"]),
                 root / "sw", val_source=_sampler("sw", seed=1), logger=None, progress=False)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        vq = VQVAE(**VQ)
    for m in ("oreo", "cnn"):
        train_policy(_sampler(m), dict(method=m, steps=2, batch_size=4, num_codes=8, ckpt_every=2,
                                       policy=POLICY[m]), root / m, vqvae=vq, logger=None, progress=False)
    return {"vqvae": root / "vqvae" / "vqvae.pt", **{m: root / m / f"policy_{m}.pt" for m in POLICY}}


@pytest.fixture
def copy_of(run, tmp_path):
    """A copy of a trained checkpoint, its sidecar and (``export=True``) its export."""
    count = iter(range(100))

    def make(which: str, export: bool = True) -> Path:
        src = run[which]
        dest = tmp_path / f"{which}{next(count)}" / src.name
        dest.parent.mkdir(parents=True)
        for f in (src, src.with_name(src.name + ".json")):
            shutil.copy2(f, dest.parent / f.name)
        if export:
            shutil.copytree(ex.export_dir(src), ex.export_dir(dest))
        return dest
    return make


@pytest.fixture
def no_pickle(monkeypatch):
    """``torch.load`` (the only way a training checkpoint is read) raises."""
    def refuse(*a, **k):
        raise AssertionError("torch.load called")
    monkeypatch.setattr(torch, "load", refuse)


def _actions(policy, method: str) -> torch.Tensor:
    m = METHODS[method]
    sampler = _sampler(method, seed=2, extra=("latent",))
    sampler.generator = torch.Generator().manual_seed(0)  # the same batch for every policy
    batch = sampler.sample(8)
    if not m.sequence:  # single-frame methods read [B, ...] frames (trainers/bc.py, _prepare)
        batch = batch.apply(lambda v: v.squeeze(1) if v.ndim > 2 else v)
    if policy.obs_key not in batch.keys():
        batch.set(policy.obs_key, batch.get("latent"))
    with torch.no_grad():
        return policy.eval()(batch)["action"]


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("method", ["sw", "oreo", "cnn"])
def test_a_policy_round_trips_through_its_export_without_pickle(run, copy_of, method, monkeypatch):
    ref = load_policy(copy_of(method, export=False))  # the checkpoint alone: torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load called"))
    d = ex.export_dir(run[method])
    for path in (run[method], d, d / ex.CONFIG, d / ex.MODEL):
        got = load_policy(path, method)
        assert _same(got, ref), path
        assert torch.equal(_actions(got, method), _actions(ref, method)), path


def test_the_fine_tuned_vqvae_and_the_vqvae_round_trip(run, copy_of, no_pickle):
    pixels = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    for which, load in (("oreo", load_policy_vqvae), ("vqvae", load_vqvae)):
        d = ex.export_dir(run[which])
        got = [load(p) for p in (run[which], d, d / ex.CONFIG)]
        with pytest.MonkeyPatch.context() as mp:  # the reference: the checkpoint alone, torch.load
            mp.setattr(torch, "load", torch.serialization.load)
            ref = load(copy_of(which, export=False))
        for g in got:
            assert _same(g, ref)
            assert torch.equal(g.codes(pixels), ref.codes(pixels))
            assert torch.equal(g(pixels)["recon"], ref(pixels)["recon"])
    assert load_policy_vqvae(ex.export_dir(run["sw"])) is None  # sw fine-tunes nothing


def test_config_json_says_what_rebuilds_the_model_and_which_code_wrote_it(run):
    for which in ("sw", "vqvae"):
        d = ex.export_dir(run[which])
        cfg = json.loads((d / ex.CONFIG).read_text())
        ck = load_checkpoint(run[which], cfg["kind"])
        assert cfg["format"] == ex.FORMAT and cfg["format_version"] == ex.FORMAT_VERSION
        assert cfg["code_version"] == __version__ == ck["code_version"]
        assert cfg["git_commit"] == ck["git_commit"] == ex.git_commit()
        assert cfg["seed"] == ck["config"]["seed"] and cfg["source"]["checkpoint"] == run[which].name
        assert cfg["source"]["sha256"] == io.size_and_sha256(run[which])[1]
        for name, rec in cfg["files"].items():
            assert rec == dict(zip(("size", "sha256"), io.size_and_sha256(d / name), strict=True))
    sw = json.loads((ex.export_dir(run["sw"]) / ex.CONFIG).read_text())
    assert sw["method"] == "sw" and sw["policy"]["latent_shape"] == list(LAT)
    assert sw["weights"]["which"] == "best" and sw["weights"]["step"] != sw["weights"]["last_step"] == 4


def test_which_last_reads_the_checkpoint_the_export_holds_only_the_best(run, copy_of):
    last = load_policy(run["sw"], which="last")
    assert _same(last, load_policy(copy_of("sw", export=False), which="last"))
    assert not _same(last, load_policy(run["sw"]))
    d = ex.export_dir(run["sw"])
    w = json.loads((d / ex.CONFIG).read_text())["weights"]
    with pytest.raises(CheckpointError, match=rf"holds the best weights only \(step {w['step']} of 4\): for "
                                              r"which='last' give its training checkpoint policy_sw.pt"):
        load_policy(d, which="last")
    assert _same(load_policy(ex.export_dir(run["cnn"]), which="last"), load_policy(run["cnn"], which="last"))


def _edit_config(path: Path, **changes) -> Path:
    d = ex.export_dir(path)
    cfg = json.loads((d / ex.CONFIG).read_text())
    (d / ex.CONFIG).write_text(json.dumps({**cfg, **changes}))
    return d


def test_another_code_version_warns_naming_both(copy_of, no_pickle):
    path = copy_of("sw")
    d = _edit_config(path, code_version="0.0.1", git_commit="0123456789abcdef" * 2)
    for p in (path, d):
        with pytest.warns(UserWarning, match=rf"written by semi_torchrl 0\.0\.1 \(commit 0123456789ab\), "
                                             rf"this is semi_torchrl {__version__}: loading it"):
            load_policy(p)


def test_a_newer_format_is_refused_from_the_export_and_read_from_the_checkpoint(copy_of, monkeypatch):
    path = copy_of("sw")
    d = _edit_config(path, format_version=ex.FORMAT_VERSION + 1, exported_by="9.0.0")
    with pytest.raises(CheckpointError) as e:
        load_policy(d)
    assert str(e.value) == (f"{d / ex.CONFIG} has format_version {ex.FORMAT_VERSION + 1} (written by semi_torchrl "
                            f"9.0.0), this semi_torchrl {__version__} reads format_version {ex.FORMAT_VERSION}: "
                            "load it with that version, or re-export it from its training checkpoint")
    with pytest.warns(UserWarning, match=rf"has format_version 2 .*; loading {path} instead"):
        policy = load_policy(path)  # the checkpoint is good: it is read instead
    assert _same(policy, load_policy(copy_of("sw", export=False)))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "config"])
def test_a_damaged_export_is_one_line_naming_the_file(copy_of, damage):
    path = copy_of("oreo")
    d = ex.export_dir(path)
    target = d / (ex.CONFIG if damage == "config" else ex.VQVAE_FILE)
    data = bytearray(target.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x01
        target.write_bytes(bytes(data))
    elif damage == "truncate":
        target.write_bytes(bytes(data[: len(data) // 3]))
    elif damage == "delete":
        target.unlink()
    else:
        target.write_bytes(bytes(data[:-5]))
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    with pytest.raises(CheckpointError) as e:
        load_policy_vqvae(d)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(target)), msg
    assert isinstance(e.value, DamagedCheckpointError) == (damage != "delete")
    with pytest.warns(UserWarning, match=rf"; loading {path} instead"):  # the good checkpoint is read
        got = load_policy_vqvae(path)
    assert _same(got, load_policy_vqvae(copy_of("oreo", export=False)))
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before  # loading wrote nothing


def test_a_failed_export_leaves_the_earlier_files_as_they_were(copy_of, monkeypatch):
    path = copy_of("sw")
    d = ex.export_dir(path)
    ck = load_checkpoint(path, "policy")
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    ck["best"]["model"] = {**ck["best"]["model"], "bad": "not a tensor"}
    with pytest.raises(ValueError, match=r"policy: safetensors holds tensors only, got non-tensor entries \['bad'\]"):
        ex.export_checkpoint(ck, path, "0" * 64)
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before  # nothing was touched
    ck = load_checkpoint(path, "policy") | {"step": 99}
    real = io.os.replace

    def crash(src, dst):
        if str(dst).endswith(ex.CONFIG):
            raise KeyboardInterrupt  # killed after the weights, before config.json
        return real(src, dst)

    monkeypatch.setattr(io.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        ex.export_checkpoint({**ck, "best": {**ck["best"], "model": ck["model"]}}, path, "0" * 64)
    monkeypatch.setattr(io.os, "replace", real)
    assert (d / ex.CONFIG).read_bytes() == before[ex.CONFIG] and not list(d.glob("*.tmp"))
    with pytest.raises(DamagedCheckpointError, match=rf"^{d / ex.MODEL} is damaged \(size as in config.json; sha256"):
        load_policy(d)  # the new weights do not match the old config.json: never read as good
    with pytest.warns(UserWarning, match="sha256 differs"):
        assert _same(load_policy(path), load_policy(copy_of("sw", export=False)))


def test_a_stale_export_is_not_read_in_place_of_its_checkpoint(copy_of, no_pickle):
    path = copy_of("cnn")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "load", torch.serialization.load)
        ck = load_checkpoint(path, "policy")
        changed = {k: v + 1 if v.is_floating_point() else v for k, v in ck["model"].items()}
        atomic_save({**ck, "model": changed, "best": {**ck["best"], "model": changed}}, path)  # no export
        with pytest.warns(UserWarning, match=r"is the export of another state of policy_cnn.pt \(stale"):
            policy = load_policy(path)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in changed.items())


def test_checkpoints_from_before_exports_still_load(run, copy_of):
    path = copy_of("oreo", export=False)
    ck = load_checkpoint(path, "policy")
    atomic_save({**ck, "code_version": None, "git_commit": None}, path)  # as before versions: unknown, no export
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unknown version is silent
        policy, vq = load_policy(path, "oreo"), load_policy_vqvae(path)
    assert _same(policy, load_policy(run["oreo"])) and _same(vq, load_policy_vqvae(run["oreo"]))
    d = ex.export_pretrained(path)  # an old run gains its export
    assert _same(load_policy(d), policy) and _same(load_policy_vqvae(d), vq)
    assert json.loads((d / ex.CONFIG).read_text())["code_version"] is None  # unknown, not claimed


def test_an_export_of_another_kind_names_both_kinds(run):
    with pytest.raises(CheckpointError, match=r"pretrained/vqvae is a vqvae checkpoint, not a policy checkpoint"):
        load_policy(ex.export_dir(run["vqvae"]))
    with pytest.raises(CheckpointError, match=r"does not exist \(expected the config.json of a vqvae export\)"):
        load_vqvae(run["vqvae"].parent)  # a directory without config.json
