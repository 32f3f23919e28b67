"""Does a policy copy its previous brake? Its pedals with the brake light drawn on and off.

The confounded env (``make_env(confounded=True)``, table2's confounded suite) draws the driver's
previous commanded brake into the BEV as a brake light: the de Haan / OREO "previous action on
screen" confounder. In the expert's data the light is on exactly when the expert braked a moment ago,
so it predicts the next brake without being its cause, and a copycat policy brakes because the
light is on. Correlation cannot separate the two (the light and the causes of braking, a
leader or a junction, come together), so this measures by intervention: the expert drives
(with the collection recipe's DART noise, so the states are the data's kind of states), the
policy runs beside it open loop, and at every frame it is asked twice more, with the current
frame's BEV re-rendered with the light on and with it off (the earlier frames of a sequence
input as observed). The light the env draws is the collection's: the expert's own previous
command (``light_source="expert"``), never the DART noise added to it, which would light the
lamp on frames the data never shows lit (docs/protocol.md, "The confounded suite");
``light_source="action"`` measures under the earlier design, where the executed action lit it::

    copycat effect = brake(light on) − brake(light off), on the same state

A sequence policy (``sw``, ``semi``, ``dropout``) sees the light on every frame of its window,
and the confounder is that whole history (the light of frame t−k is the command of t−k−1). So the
probe also measures a *window* effect: every frame of the window re-rendered with the light on
against every frame with it off (the frames' own states, as driven; the first frames repeated
at the start, as ``CatFrames(padding="same")`` does). For a single-frame input the two are the
same number::

    window effect = brake(light on in all n_s frames) − brake(light off in all n_s frames)

A policy that reads the causes has an effect near 0; a copycat's is large. The MSE the
policies are trained on rewards the copy wherever the expert's brakes persist, so an effect
above 0 is expected for every method; the question is which method's is smaller (the paper's
claim: SEMI's masks remove the shortcut). ``recipes/copycat.py`` runs it on the finished runs
of a table2 suite.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.envs.action import ACCEL_MAX, BRAKE_MAX
from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD, LIGHT_SOURCES
from semi_torchrl.evaluation.rollout import expert_step, make_eval_env, prepare_policy
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE

__all__ = ["MOVING", "brake_light_counterfactuals", "copycat_effect", "make_probe_env", "mean_over_seeds",
           "record_copycat", "summarize_copycat", "window_counterfactuals"]

MOVING = 1.0  # m/s: frames above this speed are "moving" (a standstill brake is no copy)
RECORDED = ("speed", "light", "expert", "observed", "on", "off", "window_on", "window_off")
SEED_MEANS = ("brake_effect", "brake_effect_moving", "brake_effect_window", "throttle_effect",
              "command_effect_ms2", "light_on_share")


def _lit_frames(env: TransformedEnv, encoder: VQEncode | None) -> dict[bool, torch.Tensor]:
    """The current frame re-rendered with the light on (``True``) and off: pixels, or the
    frame's latent ``[D, h, w]`` when ``encoder`` is given."""
    ego, others = env.vehicle_boxes()  # TorchRL forwards the attribute to the DrivingEnv
    out = {}
    for light in (True, False):
        px = torch.from_numpy(env.bev.render(ego, others, brake_light=light))
        out[light] = px if encoder is None else encoder.encode(px[None])[0][0]
    return out


def _replaced(td: TensorDictBase, frames: dict[bool, torch.Tensor], latent: bool,
              history: dict[bool, deque] | None) -> dict[bool, TensorDictBase]:
    out = {}
    for light, frame in frames.items():
        x = td.clone()
        if not latent:
            x["pixels"] = frame
        elif x["latent"].dim() == 4:  # [n_s, D, h, w]
            if history is None:
                x["latent"][-1] = frame  # the newest frame only
            else:
                x["latent"] = torch.stack(list(history[light]))
        else:
            x["latent"] = frame
        out[light] = x
    return out


def brake_light_counterfactuals(td: TensorDictBase, env: TransformedEnv,
                                encoder: VQEncode | None) -> dict[bool, TensorDictBase]:
    """The policy's input ``td`` with the current frame re-rendered with the brake light on
    (``True``) and off (``False``); the earlier frames of a sequence input stay as observed.

    ``encoder``: the VQ-VAE transform of a latent method (its ``latent`` entry is replaced),
    ``None`` for a pixel method (``pixels`` replaced). The counterfactual whose light matches
    the env's equals ``td`` bit for bit (tested), so the effect measures the light alone.
    """
    return _replaced(td, _lit_frames(env, encoder), encoder is not None, None)


def window_counterfactuals(td: TensorDictBase, env: TransformedEnv, encoder: VQEncode | None,
                           history: dict[bool, deque]) -> dict[bool, TensorDictBase]:
    """As ``brake_light_counterfactuals``, but a sequence input gets *every* frame of its window
    re-rendered with that light: ``history[light]`` holds the earlier frames' re-rendered
    latents (``deque(maxlen=n_s)``, empty at a reset, kept by the caller across frames) and is
    extended by the current one; an empty one is filled with it, as ``CatFrames(padding=
    "same")`` fills the window at a reset. A single-frame input gets the current frame only."""
    frames = _lit_frames(env, encoder)
    if encoder is not None and td["latent"].dim() == 4:
        for light, frame in frames.items():
            h = history[light]
            h.extend([frame] * (h.maxlen if not h else 1))
    return _replaced(td, frames, encoder is not None, history)


def make_probe_env(town: str, route_seed: int, *, method: str, vqvae: VQVAE | None, bev_size: int,
                   max_steps: int, light_source: str = "expert",
                   env_options: dict[str, Any] | None = None) -> TransformedEnv:
    """The env the probe drives: the confounded evaluation env with the privileged expert, its
    light lit from ``light_source`` (``"expert"``: the expert's previous label, as in the
    collection; ``"action"``: the executed, DART-perturbed action, the earlier design).
    ``env_options``: the policy's own evaluation env options (e.g. its control rate), so its
    frame history spans the time it was trained on; the light is the probe's to set."""
    if light_source not in LIGHT_SOURCES:
        raise ValueError(f"light_source must be one of {', '.join(LIGHT_SOURCES)}, got {light_source!r}")
    opts = {k: v for k, v in (env_options or {}).items() if k not in ("confounded", "light_source", "bev_size")}
    return make_eval_env(town, int(route_seed), method=method, vqvae=vqvae, max_steps=max_steps, expert=True,
                         confounded=True, light_source=light_source, bev_size=bev_size, **opts)


def record_copycat(policy: Any, method: str, vqvae: VQVAE | None, town: str, route_seeds: Sequence[int],
                   *, bev_size: int, max_steps: int = 150, noise: float = 0.1,
                   seed: int = 0, light_source: str = "expert",
                   env_options: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Per frame of the expert's drives on ``route_seeds`` of ``town`` (confounded env): the
    speed, the light as drawn, the expert's action and the policy's action as observed and
    with the light on / off (keys ``RECORDED``).

    ``bev_size``: the BEV size of the policy's training data; ``noise``: DART std on the
    expert's executed action, drawn from ``numpy.random.default_rng(seed)``; ``light_source``:
    what lights the drawn light (``make_probe_env``; the light as drawn is ``env.prev_brake >
    BRAKE_LIGHT_THRESHOLD``, the expert's previous command by default, never the noise).
    """
    if max_steps < 1 or not len(route_seeds):
        raise ValueError(f"need max_steps >= 1 and at least one route, got {max_steps} and {list(route_seeds)}")
    if light_source not in LIGHT_SOURCES:
        raise ValueError(f"light_source must be one of {', '.join(LIGHT_SOURCES)}, got {light_source!r}")
    rng = np.random.default_rng(seed)
    encoder = VQEncode(vqvae.eval()) if vqvae is not None else None
    rec: dict[str, list] = {k: [] for k in RECORDED}
    for rs in route_seeds:
        env = make_probe_env(town, int(rs), method=method, vqvae=vqvae, max_steps=max_steps, bev_size=bev_size,
                             light_source=light_source, env_options=env_options)
        actor = prepare_policy(policy, method, env)
        td = env.reset()
        n_s = td["latent"].shape[0] if "latent" in td.keys() and td["latent"].dim() == 4 else 1
        history: dict[bool, deque] = {True: deque(maxlen=n_s), False: deque(maxlen=n_s)}
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(max_steps):
                win = window_counterfactuals(td, env, encoder, history)
                frame = _replaced(td, {k: v[-1] for k, v in history.items()}, True, None) if n_s > 1 else win
                rec["speed"].append(float(td["speed"]))
                rec["light"].append(bool(env.prev_brake > BRAKE_LIGHT_THRESHOLD))
                rec["expert"].append(td["expert_action"].numpy().copy())
                for key, light in (("on", True), ("off", False)):
                    rec[key].append(actor(frame[light])["action"].numpy().copy())
                    rec[f"window_{key}"].append(actor(win[light])["action"].numpy().copy())
                td = actor(td)
                rec["observed"].append(td["action"].numpy().copy())
                td = expert_step(td, env, rng, noise)
                if td is None:
                    break
        env.close()
    return {k: np.asarray(v) for k, v in rec.items()}


def _mean_where(x: np.ndarray, mask: np.ndarray) -> float | None:
    return float(x[mask].mean()) if mask.any() else None


def summarize_copycat(rec: dict[str, np.ndarray]) -> dict[str, Any]:
    """The copycat effect of a ``record_copycat`` record: on the brake (all frames and moving
    frames), on the throttle and on the net command (m/s²), plus the policy's and the expert's
    brake on the frames the light was on / off as drawn (the copy as seen while driving)."""
    def command(x: np.ndarray) -> np.ndarray:  # pedals -> m/s²
        return ACCEL_MAX * x[:, 0] - BRAKE_MAX * x[:, 1]

    moving, light = rec["speed"] > MOVING, rec["light"].astype(bool)
    d_brake = rec["on"][:, 1] - rec["off"][:, 1]
    return {
        "frames": int(len(d_brake)), "moving_frames": int(moving.sum()),
        "light_on_share": float(light.mean()),
        "brake_effect": float(d_brake.mean()), "brake_effect_moving": _mean_where(d_brake, moving),
        "brake_effect_window": float((rec["window_on"][:, 1] - rec["window_off"][:, 1]).mean()),
        "throttle_effect": float((rec["on"][:, 0] - rec["off"][:, 0]).mean()),
        "command_effect_ms2": float((command(rec["on"]) - command(rec["off"])).mean()),
        "brake_light_on": float(rec["on"][:, 1].mean()), "brake_light_off": float(rec["off"][:, 1].mean()),
        "observed_brake_when_lit": _mean_where(rec["observed"][:, 1], light),
        "observed_brake_when_dark": _mean_where(rec["observed"][:, 1], ~light),
        "expert_brake_when_lit": _mean_where(rec["expert"][:, 1], light),
        "expert_brake_when_dark": _mean_where(rec["expert"][:, 1], ~light),
    }


def copycat_effect(policy: Any, method: str, vqvae: VQVAE | None, town: str, route_seeds: Sequence[int],
                   *, bev_size: int, max_steps: int = 150, noise: float = 0.1, seed: int = 0,
                   light_source: str = "expert", env_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """``summarize_copycat(record_copycat(...))``: the copycat effect of one policy.

    Example (a policy of table2's confounded suite, on routes its tests do not drive)::

        seeds = eval_route_seeds("central", 13)[10:]
        effect = copycat_effect(policy, "semi", vqvae, "central", seeds, bev_size=64)
        effect["brake_effect"]  # brake(light on) − brake(light off), mean over frames
    """
    return summarize_copycat(record_copycat(policy, method, vqvae, town, route_seeds, bev_size=bev_size,
                                            max_steps=max_steps, noise=noise, seed=seed,
                                            light_source=light_source, env_options=env_options))


def mean_over_seeds(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per row (``run["row"]``): the mean of each ``SEED_MEANS`` effect over its runs (one per
    training seed), the seeds and each seed's brake effect (the spread between trainings)."""
    rows: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        rows.setdefault(r["row"], []).append(r)
    return {row: {k: float(np.mean([np.nan if x[k] is None else x[k] for x in rs])) for k in SEED_MEANS}
            | {"seeds": [x["seed"] for x in rs], "brake_effect_per_seed": [x["brake_effect"] for x in rs]}
            for row, rs in rows.items()}
