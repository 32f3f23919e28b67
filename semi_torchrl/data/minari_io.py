"""Demonstrations to and from Minari (https://minari.farama.org), the offline-RL dataset format.

Why: a dataset in the project's own format (``storage.py``: a TensorDict memmap and
``dataset.json``) is readable by this package only; as a Minari dataset (HDF5) it can be read by
Minari itself, by TorchRL's ``MinariExperienceReplay`` and by other offline-RL code, and a
Minari dataset with the project's BEV observations can be trained on here.

One Minari episode per project episode, Minari's conventions throughout:

* ``observations``: a ``Dict`` of ``pixels`` (uint8 ``[3, H, W]``, the BEV), ``speed``,
  ``route_heading_error``, ``route_lateral_offset`` and, where recorded, ``expert_state``;
  ``n + 1`` rows for an ``n``-step episode. The project stores no observation after an
  episode's last step, so the last row repeats frame ``n - 1`` (``final_observation:
  "repeated"`` in the metadata); the import drops it.
* ``actions``: the label the policy learns (the expert's command, not the DART-perturbed
  action that was executed), the env's action space ``[throttle, brake, steer]``.
* ``rewards`` (zeros: the project has none), ``terminations``, ``truncations``: per step.
* ``infos`` (``n + 1`` rows, row ``t`` about observation ``t``, as Minari's ``DataCollector``
  records them): ``episode`` (the project's episode index), ``step``, ``town`` (an index into
  the metadata's ``towns``) and ``collision`` (row ``t + 1``: step ``t`` ended in a collision).

The metadata (Minari's ``metadata.json``) holds the readable ``description`` and, under
:data:`META_KEY`, the source's towns, expert, DART noise, perturbations, collection seed,
env options, episode length and code fingerprint. Frames are stored raw (``jpeg_encoding=
False``): Minari's JPEG default is lossy and TorchRL reads the HDF5 bytes without decoding.

Writing is atomic: the dataset is built in a temporary folder beside its destination and
renamed into place, so a failure leaves what was there before (an existing dataset id is
refused unless ``overwrite``). Minari is an optional dependency (``pip install -e .[minari]``);
the spaces and their check: ``minari_spaces``.

TorchRL: ``MinariExperienceReplay(dataset_id, root=..., load_from_local_minari=True)`` finds an
export under ``$MINARI_DATASETS_PATH`` (not under its ``root``, where it writes its own copy) and
maps it to the TED layout (``observation``, ``("next", "observation")``, ``action``,
``("next", "done")``, ``info``). TorchRL 0.14.1 loses the content on that path: it fills an
in-memory TensorDict and returns ``memmap_like`` of it, all zeros; the layout is right and,
with the data kept, so is every frame (``tests/test_minari.py`` pins both).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from semi_torchrl.data.minari_spaces import (
    OBSERVATION_KEYS,
    action_space,
    check_spaces,
    observation_space,
)
from semi_torchrl.data.sequences import frames_view, sequence_indices
from semi_torchrl.data.storage import (
    FORMAT,
    FORMAT_VERSION,
    DatasetInfo,
    DatasetWriter,
    load_dataset,
)
from semi_torchrl.utils.io import fsync_dir, fsync_tree

__all__ = ["META_KEY", "LAYOUT_VERSION", "OBSERVATION_KEYS", "action_space", "check_spaces", "export_minari",
           "load_minari", "minari_root", "observation_space"]

META_KEY = "semi_torchrl"  # the project's entry in a Minari dataset's metadata.json
LAYOUT_VERSION = 1  # how frames map onto Minari episodes (this module's docstring)
_INFO_KEYS = ("episode", "step", "town", "collision")


def _minari() -> Any:
    try:
        import minari
    except ImportError:  # an optional dependency
        raise ImportError("Minari export/import needs the minari package: pip install -e .[minari]") from None
    return minari


# ------------------------------------------------------------------------------ where
def minari_root(root: str | os.PathLike | None = None) -> Path:
    """The Minari datasets folder: ``root``, else ``$MINARI_DATASETS_PATH``, else Minari's
    default ``~/.minari/datasets`` (the order Minari and TorchRL look in)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root if root is not None else env or "~/.minari/datasets").expanduser()


def _check_id(dataset_id: Any) -> tuple[str | None, str]:
    """``(namespace, dataset_id)`` of a valid Minari id, else a one-line ValueError."""
    from minari.dataset.minari_dataset import DATASET_ID_RE

    m = DATASET_ID_RE.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    if m is None or m.group("version") is None:
        raise ValueError(f"dataset_id={dataset_id!r} is not a Minari id: write (namespace/)name-v<version>, "
                         "e.g. semi/central-expert-v0")
    return m.group("namespace") or None, dataset_id


@contextlib.contextmanager
def _datasets_path(path: Path) -> Iterator[None]:
    """``MINARI_DATASETS_PATH`` set to ``path`` for the block, restored after (Minari's
    dataset-creating API takes no path)."""
    prev = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if prev is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = prev


def _move_into_place(built: Path, final: Path, overwrite: bool) -> None:
    """Rename ``built`` to ``final``; with ``overwrite`` the old one is moved aside first and
    deleted only once the new one is in place."""
    final.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if final.exists():
        if not overwrite:  # appeared while we were writing
            raise ValueError(f"{final} exists; refusing to replace it (overwrite=true replaces it)")
        old = final.with_name(f".{final.name}.old-{secrets.token_hex(4)}")
        os.rename(final, old)
    try:
        os.rename(built, final)
    except OSError:
        if old is not None:  # put the old one back: a failure changes nothing
            os.rename(old, final)
        raise
    fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------ export
def _expert(config: dict[str, Any]) -> str:
    if config.get("teleop"):
        return "a human driver (recipes/teleop.py)"
    noise = config.get("noise") or 0.0
    who = "the privileged scripted expert (semi_torchrl.envs.expert)"
    if config.get("dagger"):
        who += " labelling DAgger rounds"
    return who + (f" with DART noise std {noise}" if noise else " without DART noise")


def _episodes(frames: TensorDictBase, seeds: list[int], keys: list[str]) -> Iterator[Any]:
    """The Minari episode buffers of the frames, one episode at a time (bounded memory)."""
    from minari.data_collector import EpisodeBuffer

    episode, step = frames.get("episode"), frames.get("step")
    sequence_indices(episode, step, 1)  # checks the layout: episodes contiguous, in step order
    starts = (step == 0).nonzero().flatten().tolist() + [step.numel()]
    for i, (a, b) in enumerate(zip(starts[:-1], starts[1:], strict=True)):
        rows = frames[a:b].to_tensordict()
        n = b - a
        obs = {k: np.concatenate([rows[k].numpy(), rows[k][-1:].numpy()]) for k in keys}
        flag = {k: rows[k].reshape(-1).numpy().astype(bool) for k in ("done", "terminated", "truncated")}
        if not np.array_equal(flag["done"], flag["terminated"] | flag["truncated"]):
            raise ValueError(f"episode {int(rows['episode'][0])}: done differs from terminated | truncated; "
                             "Minari records only the last two")
        infos = {"episode": np.full(n + 1, int(rows["episode"][0]), np.int64), "step": np.arange(n + 1, dtype=np.int64),
                 "town": np.concatenate([rows["town"].numpy(), rows["town"][-1:].numpy()]).astype(np.int64),
                 "collision": np.concatenate([[False], rows["collision"].reshape(-1).numpy().astype(bool)])}
        yield EpisodeBuffer(id=i, seed=int(seeds[i]) if i < len(seeds) else None, observations=obs,
                            actions=rows["action"].numpy().astype(np.float32), rewards=np.zeros(n, np.float64),
                            terminations=flag["terminated"], truncations=flag["truncated"], infos=infos)


def export_minari(
    dataset_dir: str | os.PathLike, out: str | os.PathLike | None = None, *, dataset_id: str,
    overwrite: bool = False, author: str | None = None, author_email: str | None = None,
    code_permalink: str | None = None, description: str | None = None, verify: str = "cheap",
) -> Path:
    """Write the project dataset ``dataset_dir`` as the Minari dataset ``dataset_id`` (HDF5)
    under the Minari root ``out`` (:func:`minari_root`); returns its folder ``<out>/<dataset_id>``.

    An existing ``dataset_id`` there is refused unless ``overwrite``; ``verify`` checks the
    source's files first (``load_dataset``). ``description`` is added to the generated one.
    """
    minari = _minari()
    namespace, dataset_id = _check_id(dataset_id)
    root = minari_root(out)
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise ValueError(f"Minari dataset {dataset_id!r} already exists in {root}; choose another dataset_id "
                         "or pass overwrite=true")
    rb, info = load_dataset(dataset_dir, verify=verify)
    if info.frames == 0:
        raise ValueError(f"{dataset_dir} holds no frames yet: nothing to export")
    frames = frames_view(rb)
    keys = [k for k in OBSERVATION_KEYS if k in frames.keys()]
    size = int(frames.get("pixels").shape[-1])
    obs_space = observation_space(size, expert_state="expert_state" in keys)
    meta, config = info.metadata, info.config
    expert = _expert(config)
    record = {"format": FORMAT, "format_version": FORMAT_VERSION, "layout_version": LAYOUT_VERSION,
              "package_version": meta.get("package_version"), "code": meta.get("code"), "towns": list(info.towns),
              "seed": info.seed, "expert": expert, "noise": config.get("noise"), "perturb": config.get("perturb"),
              "episode_len": config.get("episode_len"), "env_options": config.get("env_options"),
              "config": config, "frames": info.frames, "episodes": info.episodes, "complete": info.complete,
              "final_observation": "repeated", "infos": list(_INFO_KEYS)}
    text = (f"semi-torchrl driving demonstrations: {info.frames} frames in {info.episodes} episodes of the "
            f"town(s) {', '.join(info.towns)} (collection seed {info.seed}), labelled by {expert}"
            + (f", recovery perturbations {config['perturb']}" if config.get("perturb") else "")
            + f"; {size}x{size} BEV. Each episode's last observation repeats its last frame (none is recorded "
            "after the last step); infos: episode, step, town (index into towns), collision."
            + (f" {description}" if description else ""))
    root.mkdir(parents=True, exist_ok=True)
    (tmp := Path(os.path.realpath(root)) / f".export-{secrets.token_hex(4)}").mkdir()
    try:
        with _datasets_path(tmp), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")  # env/eval_env/author None
            ds = minari.create_dataset_from_buffers(
                dataset_id, buffer=_episodes(frames, list(meta.get("episode_seeds", [])), keys), env=None,
                observation_space=obs_space, action_space=action_space(), algorithm_name=expert, author=author,
                author_email=author_email, code_permalink=code_permalink, description=text, data_format="hdf5",
                jpeg_encoding=False)  # fmt: skip
            ds.storage.update_metadata({META_KEY: json.loads(json.dumps(record))})
        fsync_tree(tmp / dataset_id)
        if namespace is not None:
            with _datasets_path(root):
                from minari.namespace import create_namespace, list_local_namespaces

                if namespace not in list_local_namespaces():
                    create_namespace(namespace)
        _move_into_place(tmp / dataset_id, final, overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


# ------------------------------------------------------------------------------ import
def _resolve(source: str | os.PathLike, root: str | os.PathLike | None) -> Path:
    """The ``data`` folder (``metadata.json`` + ``main_data.hdf5``) of a Minari dataset given
    by its folder or by its id under :func:`minari_root`."""
    p = Path(source)
    if p.is_dir():
        for data in (p / "data", p):
            if (data / "metadata.json").is_file():
                return data
        raise ValueError(f"{p} is not a Minari dataset folder: it holds no data/metadata.json")
    _, dataset_id = _check_id(str(source))
    where = minari_root(root)
    if (where / dataset_id / "data" / "metadata.json").is_file():
        return where / dataset_id / "data"
    raise ValueError(f"no Minari dataset {dataset_id!r} in {where} (set root, or MINARI_DATASETS_PATH; "
                     "nothing is downloaded)")


def _info_rows(infos: dict[str, Any], key: str, n: int, *, after_step: bool) -> np.ndarray | None:
    """``n`` rows of an info: of the ``n + 1`` Minari records, the first ``n`` (about the
    observation) or, for ``after_step``, the last ``n`` (about the step); ``n`` taken as is."""
    if key not in (infos or {}):
        return None
    v = np.asarray(infos[key])
    if v.shape[:1] == (n + 1,):
        return v[1:] if after_step else v[:n]
    if v.shape[:1] == (n,):
        return v
    raise ValueError(f"info {key!r} has {v.shape[0] if v.ndim else 0} rows, expected {n + 1} (or {n})")


def _rows(ep: Any, keys: list[str], own: bool) -> TensorDict:
    """The project's frame rows of one Minari episode (``own``: one this module exported)."""
    n = len(ep.actions)
    cols: dict[str, torch.Tensor] = {}
    for k in keys:
        v = np.asarray(ep.observations[k])
        if v.shape[0] != n + 1:
            raise ValueError(f"episode {ep.id}: observation {k!r} has {v.shape[0]} rows, expected {n + 1} "
                             f"({n} steps + the final observation)")
        cols[k] = torch.from_numpy(v[:n].copy())
    for k in keys[1:]:
        cols[k] = cols[k].float()
    cols.update({k: torch.zeros(n, 1) for k in ("route_heading_error", "route_lateral_offset") if k not in cols})
    term = torch.as_tensor(np.asarray(ep.terminations, bool)).reshape(n, 1)
    trunc = torch.as_tensor(np.asarray(ep.truncations, bool)).reshape(n, 1)
    collision = _info_rows(ep.infos, "collision", n, after_step=True)
    town = _info_rows(ep.infos, "town", n, after_step=False) if own else None  # an index into our towns only
    episode = _info_rows(ep.infos, "episode", n, after_step=False) if own else None
    cols.update(
        action=torch.as_tensor(np.asarray(ep.actions, np.float32)).reshape(n, 3),
        episode=torch.as_tensor(episode if episode is not None else np.full(n, ep.id)).long().reshape(n),
        step=torch.arange(n), done=term | trunc, terminated=term, truncated=trunc,
        collision=torch.zeros(n, 1, dtype=torch.bool) if collision is None
        else torch.as_tensor(collision.astype(bool)).reshape(n, 1),
        town=torch.zeros(n, dtype=torch.long) if town is None else torch.as_tensor(town).long().reshape(n),
    )
    return TensorDict(cols, batch_size=[n])


def load_minari(
    source: str | os.PathLike, out_dir: str | os.PathLike, *, root: str | os.PathLike | None = None,
    overwrite: bool = False,
) -> tuple[TensorDictReplayBuffer, DatasetInfo]:
    """Write the Minari dataset ``source`` (an id under :func:`minari_root` ``root``, or a
    dataset folder) as a project dataset at ``out_dir``; returns ``load_dataset(out_dir)``.

    The spaces must be the project's (:func:`check_spaces`: a one-line ValueError naming the
    mismatch otherwise). A dataset this module exported comes back frame for frame, with its
    towns, seed and config (plus ``imported``); another one gets ``step``/``episode`` from its
    episodes, zeros for what it lacks (route errors, collisions, town) and towns ``["unknown"]``.
    ``out_dir`` must not exist unless ``overwrite``; it appears only once complete.
    """
    minari = _minari()
    data = _resolve(source, root)
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ValueError(f"out_dir {out} exists; refusing to write into it (overwrite=true replaces it)")
    try:
        ds = minari.MinariDataset(data)
    except (ValueError, KeyError, AssertionError) as err:
        raise ValueError(f"{data.parent} is not a Minari dataset this Minari reads: {err}") from None
    keys = check_spaces(ds.observation_space, ds.action_space)
    if extra := sorted(set(ds.observation_space.spaces) - set(keys)):
        warnings.warn(f"Minari dataset {ds.id}: observation keys {extra} are not the project's; left out", stacklevel=2)
    if ds.total_episodes == 0:
        raise ValueError(f"Minari dataset {ds.id} holds no episodes: nothing to import")
    meta = ds.storage.metadata
    own = meta.get(META_KEY) if isinstance(meta.get(META_KEY), dict) else None
    own = own if own and own.get("layout_version") == LAYOUT_VERSION else None
    ep_meta = list(ds.storage.get_episode_metadata(range(ds.total_episodes)))
    source_record = {"from": "minari", "dataset_id": ds.id, "minari_version": meta.get("minari_version"),
                     "code": (own or {}).get("code")}
    if own is not None:
        config = {**own["config"], "imported": source_record}
    else:
        config = {"towns": ["unknown"], "frames": int(ds.total_steps), "seed": None, "noise": None,
                  "episode_len": None, "env_options": {}, "imported": source_record}
    tmp = out.with_name(f".{out.name}.import-{secrets.token_hex(4)}")
    try:
        writer = DatasetWriter(tmp, config, max_episode_len=max(int(m["total_steps"]) for m in ep_meta))
        for ep, em in zip(ds.iterate_episodes(), ep_meta, strict=True):
            seed = em.get("seed")
            writer.commit_episode(_rows(ep, keys, own is not None), episode_seed=-1 if seed is None else int(seed))
        if own is not None and writer.frames != own.get("frames"):
            raise ValueError(f"Minari dataset {ds.id} holds {writer.frames} frames, the dataset it was exported "
                             f"from {own.get('frames')}: it is not a whole export")
        fsync_tree(tmp)
        _move_into_place(tmp, out, overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return load_dataset(out)
