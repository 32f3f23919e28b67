"""Every fault a user can fix is one line on stderr with its own exit code, before any work.

The exit codes of ``run_recipe`` (``utils/config.py``): 2 a config error, 3 an output path the
run cannot write, 4 a damaged file, 130 Ctrl-C, 1 a bug (with its traceback); ``debug=true``
shows the traceback of every one. Each case below was seen failing late or with a traceback:
a count of -1 crashed its stage after all the training, a 32-px dataset ran at 32 px while
config.yaml said 64, an infinite undersampling ratio crashed the DAgger record on every rerun.
"""

from __future__ import annotations

import dataclasses
import errno
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
import torch

from semi_torchrl.data import collect
from semi_torchrl.data.splits import ratio_summary, split_episodes
from semi_torchrl.pipeline.ranges import RANGES
from semi_torchrl.pipeline.recipe_configs import SCHEMAS
from semi_torchrl.utils.config import (
    EXIT_CODES,
    ConfigError,
    DamagedFileError,
    OutputError,
    run_recipe,
)
from semi_torchrl.utils.io import write_json_atomic
from semi_torchrl.utils.ranges import range_of

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.relative_to(ROOT).as_posix() for p in
                 [*ROOT.glob("recipes/*.py"), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("benchmarks/diagnostics/*.py")]
                 if not p.name.startswith("_"))


def recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"user_errors_{name}", ROOT / "recipes" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def fails(main, argv: list[str], capsys) -> tuple[int, str]:
    """``run_recipe(main, argv)``'s exit code and stderr (it must exit)."""
    with pytest.raises(SystemExit) as exc:
        run_recipe(main, argv)
    return exc.value.code, capsys.readouterr().err


def one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def script(*args: str, timeout: int = 300, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout, **kw)


@pytest.fixture(scope="module")
def data32(tmp_path_factory) -> Path:
    """A 2-episode dataset of 32-px frames."""
    path = tmp_path_factory.mktemp("data32") / "data"
    collect(path, frames=60, seed=0, num_workers=1, progress=False, episode_len=30, env_options={"bev_size": 32})
    return path


# ---------------------------------------------------------------------- ranges, up front
@pytest.mark.parametrize(("override", "line"), [
    ("eval.num_routes=-1", "error: eval.num_routes=-1 is out of range: allowed >= 1"),
    ("policy.train.steps=-10", "error: policy.train.steps=-10 is out of range: allowed >= 1"),
    ("dagger.frames=0", "error: dagger.frames=0 is out of range: allowed >= 1"),
    ("collect.perturb.prob=1.5", "error: collect.perturb.prob=1.5 is out of range: allowed in [0, 1]"),
    ("policy.train.mask_prob=-0.1", "error: policy.train.mask_prob=-0.1 is out of range: allowed in [0, 1]"),
    ("data.val_fraction=1.0", "error: data.val_fraction=1.0 is out of range: allowed in [0, 1)"),
    ("eval.num_workers=0", "error: eval.num_workers=0 is out of range: allowed >= 1"),
    ("policy.train.lr=0", "error: policy.train.lr=0.0 is out of range: allowed > 0"),
    ("policy.net.conv=[8,0]", "error: policy.net.conv[1]=0 is out of range: allowed >= 1"),
    ("logger=csvv", "error: logger=csvv: unknown logger 'csvv'; valid loggers: csv, tensorboard, wandb, mlflow, none"),
    ("report.video_formats=[avi]", "error: report.video_formats: unknown video format 'avi'; valid formats: gif, mp4"),
])
def test_a_bad_value_is_one_line_before_any_stage(override, line, tmp_path, capsys):
    out = tmp_path / "run"
    code, err = fails(recipe("semi_bc").main, ["--config-name", "smoke", f"out_dir={out}", override], capsys)
    assert (code, one_line(err)) == (2, line)
    assert not out.exists()  # nothing written: no stages/, no config.yaml


def test_every_numeric_key_of_every_schema_has_a_range():
    missing = []

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            t = hints[f.name]
            inner = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_args(t) else [t]
            base = inner[0] if len(inner) == 1 else t
            if dataclasses.is_dataclass(base):
                walk(base, f"{prefix}{f.name}.")
                continue
            numbers = typing.get_args(base) if typing.get_origin(base) in (list, dict) else (base,)
            if any(n in (int, float) for n in numbers) and range_of(f"{prefix}{f.name}", RANGES) is None:
                missing.append(f"{schema_name}:{prefix}{f.name}")

    for schema_name, schema in SCHEMAS.items():
        assert getattr(schema, "RANGES", None) is RANGES, schema_name
        walk(schema, "")
    assert not missing, f"add these to pipeline/ranges.py RANGES: {missing}"


def test_other_recipes_check_ranges_too(tmp_path, capsys):
    code, err = fails(recipe("evaluate").main, ["num_routes=0", "expert=true", f"out_dir={tmp_path / 'e'}"], capsys)
    assert (code, one_line(err)) == (2, "error: num_routes=0 is out of range: allowed >= 1")
    code, err = fails(recipe("collect").main, ["frames=-5", f"out_dir={tmp_path / 'c'}"], capsys)
    assert (code, one_line(err)) == (2, "error: frames=-5 is out of range: allowed >= 1")
    assert not (tmp_path / "e").exists() and not (tmp_path / "c").exists()


# ---------------------------------------------------------------------- paths and the BEV size
def test_bev_size_against_the_given_dataset(data32, tmp_path, capsys):
    out = tmp_path / "run"
    code, err = fails(recipe("semi_bc").main, ["--config-name", "smoke", f"out_dir={out}", f"dataset_dir={data32}",
                                               "bev_size=64"], capsys)
    assert (code, one_line(err)) == (2, f"error: bev_size=64 but dataset_dir {data32} holds 32-px frames: "
                                        "set bev_size=32 or collect a 64-px dataset")
    assert not out.exists()


@pytest.mark.parametrize(("key", "line"), [
    ("dataset_dir", "error: dataset_dir: {p} is not a semi-torchrl dataset"),  # the loader's words follow
    ("vqvae_checkpoint", "error: vqvae_checkpoint={p}: no such file"),
])
def test_missing_inputs_are_one_line(key, line, tmp_path, capsys):
    p = tmp_path / "missing"
    code, err = fails(recipe("semi_bc").main, ["--config-name", "smoke", f"out_dir={tmp_path / 'run'}",
                                               f"{key}={p}"], capsys)
    assert code == 2 and one_line(err).startswith(line.format(p=p))


def test_train_policy_and_evaluate_word_a_missing_vqvae_alike(data32, tmp_path, capsys):
    code, err = fails(recipe("train_policy").main, [f"dataset_dir={data32}", f"out_dir={tmp_path / 'p'}"], capsys)
    assert (code, one_line(err)) == (2, "error: method 'semi' reads VQ-VAE latents: pass vqvae=<vqvae.pt>")
    missing = tmp_path / "no.pt"
    code, err = fails(recipe("train_policy").main, [f"dataset_dir={data32}", f"vqvae={missing}",
                                                    f"out_dir={tmp_path / 'p'}"], capsys)
    assert (code, one_line(err)) == (2, f"error: vqvae={missing}: no such file")
    code, err = fails(recipe("evaluate").main, [f"checkpoints=[{missing}]", f"out_dir={tmp_path / 'e'}"], capsys)
    assert (code, one_line(err)) == (2, f"error: checkpoints={missing}: no such file")
    code, err = fails(recipe("evaluate").main, [f"checkpoints=[{tmp_path}/x.pt]", f"vqvae={missing}",
                                                f"out_dir={tmp_path / 'e'}"], capsys)
    assert code == 2 and one_line(err).endswith(": no such file")


# ---------------------------------------------------------------------- out_dir
def _bad_out_dirs(tmp_path: Path) -> list[tuple[Path, str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    cases = [(a_file, "a file is in the way (a folder is needed)"),
             (a_file / "sub", "a part of the path is a file, not a folder")]
    if os.geteuid() != 0:  # root writes through a 555 folder: the file cases above cover root
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o555)
        cases.append((locked / "run", "permission denied"))
    return cases


def test_an_unwritable_out_dir_is_one_line_with_exit_3(tmp_path, capsys):
    for out, cause in _bad_out_dirs(tmp_path):
        code, err = fails(recipe("semi_bc").main, ["--config-name", "smoke", f"out_dir={out}"], capsys)
        line = one_line(err)
        assert code == 3 and line.startswith(f"error: out_dir={out}: cannot write there: {cause}"), line


def test_train_vqvae_refuses_an_unwritable_out_dir(data32, tmp_path, capsys):
    out, cause = _bad_out_dirs(tmp_path)[1]
    code, err = fails(recipe("train_vqvae").main, [f"dataset_dir={data32}", f"out_dir={out}"], capsys)
    assert code == 3 and cause in one_line(err)


# ---------------------------------------------------------------------- run_recipe's codes
def _raising(exc: BaseException):
    def main(argv):
        raise exc
    return main


@pytest.mark.parametrize(("exc", "code", "line"), [
    (ConfigError("steps=x: not an int"), 2, "error: steps=x: not an int"),
    (OutputError("out_dir=/ro: cannot write there: read-only file system"), 3,
     "error: out_dir=/ro: cannot write there: read-only file system"),
    (OSError(errno.ENOSPC, "No space left on device", "runs/x/vqvae.pt"), 3,
     "error: no space left on the device (runs/x/vqvae.pt)"),
    (DamagedFileError("runs/x/vqvae.pt is truncated: delete it to retrain"), 4,
     "error: runs/x/vqvae.pt is truncated: delete it to retrain"),
    (KeyboardInterrupt(), 130, "interrupted: rerun the same command to resume"),
])
def test_run_recipe_exit_codes(exc, code, line, capsys):
    assert fails(_raising(exc), [], capsys) == (code, line + "\n")
    assert code in EXIT_CODES.values()
    got, err = fails(_raising(exc), ["debug=true"], capsys)  # the same code, with the traceback
    assert got == code and "Traceback" in err and err.strip().endswith(line)


def test_a_bug_keeps_its_traceback():
    with pytest.raises(ZeroDivisionError):
        run_recipe(_raising(ZeroDivisionError("x")), [])
    with pytest.raises(OSError):  # an OSError that is not about a path the user gave: a bug
        run_recipe(_raising(OSError(errno.EBADF, "Bad file descriptor")), [])


def test_debug_true_shows_the_traceback_from_the_command_line(tmp_path):
    r = script("recipes/semi_bc.py", "--config-name", "smoke", f"out_dir={tmp_path / 'run'}",
               "eval.num_routes=-1", "debug=true")
    assert r.returncode == 2 and "Traceback" in r.stderr
    assert r.stderr.strip().splitlines()[-1] == "error: eval.num_routes=-1 is out of range: allowed >= 1"


_HELP_ALL = """
import contextlib, io, runpy, sys, traceback
bad = []
for path in sys.argv[1:]:
    sys.argv = [path, "--help"]
    sys.path.insert(0, path.rsplit("/", 1)[0])  # a script's sibling imports, as when run directly
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(path, run_name="__main__")
        code = 0
    except SystemExit as e:
        code = e.code or 0
    except BaseException:
        code = traceback.format_exc()
    text = out.getvalue().lower()
    if code != 0 or not ("usage" in text or "python " in text):
        bad.append(f"{path}: exit {code!r}, stdout {text[:200]!r}")
    sys.path.pop(0)
print("\\n".join(bad) or "ok")
"""


def test_help_prints_usage_and_exits_0_in_every_script():
    # one interpreter for all of them: a process per script costs ~6 s of imports each
    r = subprocess.run([sys.executable, "-c", _HELP_ALL, *SCRIPTS], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "ok", r.stdout[-3000:] + r.stderr[-2000:]
    assert len(SCRIPTS) >= 15


# ---------------------------------------------------------------------- non-finite JSON
def test_no_json_writer_writes_inf_and_the_error_names_the_key(tmp_path):
    dest = tmp_path / "stage.json"
    with pytest.raises(ValueError, match=r"result\.undersample\.abundant_per_brake_after=inf is not finite"):
        write_json_atomic(dest, {"result": {"undersample": {"abundant_per_brake_after": float("inf")}}})
    assert not dest.exists()
    with pytest.raises(ValueError, match=r"rows\[1\]=nan"):
        write_json_atomic(dest, {"rows": [1.0, float("nan")]})


def test_ratio_summary_without_a_rare_frame_is_null_with_a_note():
    from tensordict import TensorDict

    n = 20  # cruising only: no brake, no steer
    frames = TensorDict({"action": torch.tensor([[0.5, 0.0, 0.0]]).repeat(n, 1),
                         "episode": torch.arange(n) // 10}, batch_size=[n])
    split = split_episodes(frames, 0.5)
    r = ratio_summary(frames, split, torch.arange(split.boundary), {"abundant_per_rare": 3.0})
    assert r["abundant_per_rare_before"] is None and r["abundant_per_rare_before_note"] == "no rare frame"
    assert r["abundant_per_brake_after"] is None and r["abundant_per_brake_after_note"] == "no braking frame"
    json.dumps(r, allow_nan=False)


# ---------------------------------------------------------------------- loss.csv after a resume
def test_a_resumed_vqvae_logs_each_step_once(data32, tmp_path):
    from torchrl.record.loggers import CSVLogger

    from semi_torchrl.data import load_dataset
    from semi_torchrl.data.sequences import frames_view
    from semi_torchrl.trainers import VQTrainConfig, train_vqvae

    frames = frames_view(load_dataset(data32)[0])
    cfg = {"steps": 30, "batch_size": 4, "ckpt_every": 20, "log_every": 10, "val_every": 10,
           "vqvae": {"hidden_channels": 8, "num_res_blocks": 0, "num_codes": 16, "embedding_dim": 4}}

    class Interrupted(CSVLogger):  # Ctrl-C right after step 30 is logged, before its checkpoint
        def log_scalar(self, name, value, step=None):
            super().log_scalar(name, value, step)
            if step == 30:
                raise KeyboardInterrupt

    out = tmp_path / "vq"
    with pytest.raises(KeyboardInterrupt):
        train_vqvae(frames, VQTrainConfig(**cfg), out, logger=Interrupted("vqvae", str(out / "logs")), progress=False)
    assert torch.load(out / "vqvae.pt", weights_only=False)["step"] == 20
    train_vqvae(frames, VQTrainConfig(**cfg), out, logger="csv", progress=False)
    rows = (out / "logs" / "vqvae" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [10, 20, 30]


# ---------------------------------------------------------------------- Ctrl-C and the inf record (smoke)
@pytest.mark.slow
def test_ctrl_c_is_one_line_and_the_rerun_resumes_and_records_null_ratios(tmp_path, smoke_run):
    """The smoke main job with ``dagger.frames=300`` (a round without a braking frame: the
    ratio that was infinite): Ctrl-C after the first stage, exit 130, then the same command
    reuses that stage and completes, its DAgger record holding null and a note. It reads the
    session's smoke dataset and VQ-VAE (conftest.py; read only), so only the policy stages run,
    evaluated in one town without videos."""
    out, smoke = tmp_path / "run", smoke_run[0]
    args = [sys.executable, "recipes/semi_bc.py", "--config-name", "smoke", f"out_dir={out}", "dagger.frames=300",
            f"dataset_dir={smoke / 'dataset'}", f"vqvae_checkpoint={smoke / 'vqvae' / 'vqvae.pt'}",
            "eval.towns=[central]", "report.video=false"]  # what it checks ends at the DAgger round
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "stages" / "collect.json").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert proc.poll() is None, proc.stderr.read()
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err[-3000:]
    assert err.strip().splitlines()[-1] == "interrupted: rerun the same command to resume"
    assert "Traceback" not in err

    r = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[stage] collect: reused" in r.stdout
    record = json.loads((out / "stages" / "dagger1.json").read_text())
    und = record["result"]["undersample"]
    assert und["abundant_per_brake_after"] is None  # the round drove without braking once
    assert und["abundant_per_brake_after_note"] == "no braking frame"


def test_an_error_raised_while_handling_ctrl_c_is_still_an_interruption(capsys):
    # Ctrl-C inside tensordict's to_module context in BC training surfaced as a RuntimeError
    # raised during the KeyboardInterrupt's handling
    def main(argv):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("Converting a tensordict to boolean value is not permitted") from None

    code, err = fails(main, [], capsys)
    assert code == 130 and err.strip() == "interrupted: rerun the same command to resume"
