"""SEMI policy network (§3.3, §4.1) and the CNN baseline, as TensorDict modules.

Feature compressor: an MLP over the flattened latents of the n_s frames. Action
predictors: three MLPs (throttle, brake, steer), each producing one scalar, combined
into `action` `[3]`. Outputs are bounded to the action ranges of DESIGN.md; the paper does
not state its output activations. `head_output="sigmoid"` (default): sigmoid for
throttle/brake ([0, 1]) and tanh for steer ([-1, 1]). `"clamp"`: each head's linear output
clamped to its range in the forward pass, the gradient passed straight through (MSE through
a saturated sigmoid vanishes, and the brake head sits near 0 on the ~90 % of frames without
braking). On BC alone the clamp did not make the brake generalise to held-out episodes. With
DAgger data the clamp policy drives (a sigmoid never outputs a 0 brake, so the sigmoid policy
brakes a little while cruising: `central` DS 51.5 → 67.6 over three seeds;
benchmarks/results/evidence_clamp_heads.md), so the *recipes* default to the clamp
(`pipeline/config.py`); the class default
here stays the sigmoid, so code that builds these nets directly behaves as before.

Speed (`use_speed`, default on): the paper records the ego speed with every frame, and a
BEV frame alone does not show how fast the ego moves, which throttle/brake depend on. The
scaled speed is concatenated to the *compressed* features (the heads' input) rather than to
the 16k flattened latents, where one scalar would be swamped at initialisation. Turn it
off to rule speed out as a causal-confusion shortcut (it correlates with past actions).

Auxiliary state head (``aux_dim > 0``, off by default): a linear read-out of the compressed
features trained to predict the expert's privileged state (gap and closing speed to the leader,
yield gap, curve speed: ``envs.expert.EXPERT_STATE``) beside the actions. Not in the paper: the
BC loss alone fits the brake poorly from BEV latents (held-out R² ≈ 0.2) while an MLP on that
state predicts it (benchmarks/results/brake_diagnosis.md), so the head asks the compressor to
encode what the brake depends on. The module then writes ``aux_key`` too; evaluation ignores it.

Latent key: training reads `masked_latent` (output of a mask transform, with the trailing
num_masks batch dim), evaluation reads `latent`; `with_latent_key` returns a module on the
other key that shares the weights. Any leading batch dims are accepted.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP, ConvNet

# 1 / 14 m/s: the towns' top limit (50 km/h = 13.9 m/s) maps to ~1, like the other inputs
SPEED_SCALE = 0.07

__all__ = ["AUX_KEY", "ActionHeads", "SEMINet", "CNNNet", "SEMIPolicy", "CNNPolicy"]

def mlp(in_dim: int, hidden: Sequence[int]) -> tuple[nn.Module, int]:
    """Linear+ReLU stack (every layer activated, the last too); returns it and its width.

    TorchRL's `MLP` builds the same `Linear, ReLU, ...` sequence with default `nn.Linear`
    init in the same order, so seeded weights are unchanged. `MLP` needs an output layer,
    hence `Identity` for no hidden widths (a pass-through, as an empty stack was).
    """
    widths = [int(h) for h in hidden]
    if not widths:
        return nn.Identity(), in_dim
    net = MLP(in_features=in_dim, out_features=widths[-1], num_cells=widths[:-1],
              activation_class=nn.ReLU, activate_last_layer=True)
    return net, widths[-1]


HEAD_OUTPUTS = ("sigmoid", "clamp")


def straight_through_clamp(x: Tensor, low: float, high: float) -> Tensor:
    """``x`` clamped to ``[low, high]`` in the forward pass, the identity's gradient backward."""
    return x + (x.clamp(low, high) - x).detach()


class ActionHeads(nn.Module):
    """Three scalar predictors -> `[throttle, brake, steer]` with bounded outputs."""

    names = ("throttle", "brake", "steer")

    def __init__(self, in_dim: int, hidden: Sequence[int] = (64,), output: str = "sigmoid") -> None:
        super().__init__()
        if output not in HEAD_OUTPUTS:
            raise ValueError(f"head_output must be one of {HEAD_OUTPUTS}, got {output!r}")
        self.output = output
        self.heads = nn.ModuleDict()
        for name in self.names:  # Linear+ReLU per hidden width, then a plain Linear to 1
            self.heads[name] = MLP(in_features=in_dim, out_features=1,
                                   num_cells=[int(h) for h in hidden], activation_class=nn.ReLU)

    def forward(self, features: Tensor) -> Tensor:
        t, b, s = (self.heads[n](features) for n in self.names)
        if self.output == "sigmoid":
            return torch.cat([torch.sigmoid(t), torch.sigmoid(b), torch.tanh(s)], dim=-1)
        return torch.cat([straight_through_clamp(t, 0.0, 1.0), straight_through_clamp(b, 0.0, 1.0),
                          straight_through_clamp(s, -1.0, 1.0)], dim=-1)


class _SpeedHeads(nn.Module):
    """Shared tail: optional scaled speed concat, then `ActionHeads`."""

    def __init__(self, feat_dim: int, use_speed: bool, speed_scale: float, head_hidden,
                 head_output: str = "sigmoid") -> None:
        super().__init__()
        self.use_speed, self.speed_scale = bool(use_speed), float(speed_scale)
        self.heads = ActionHeads(feat_dim + int(self.use_speed), head_hidden, head_output)

    def forward(self, feat: Tensor, speed: Tensor | None) -> Tensor:
        if self.use_speed:
            if speed is None:
                raise ValueError("use_speed=True but no speed was given")
            if speed.shape != (*feat.shape[:-1], 1):
                raise ValueError(
                    f"speed must have shape {(*feat.shape[:-1], 1)} (one value per sample), "
                    f"got {tuple(speed.shape)}"
                )
            feat = torch.cat([feat, speed.to(feat.dtype) * self.speed_scale], dim=-1)
        return self.heads(feat)


class SEMINet(nn.Module):
    """Plain `nn.Module`: latents `[*B, (n_s,) D, h, w]` (+ speed `[*B, 1]`) -> `[*B, 3]`.

    `n_s=None` means single-frame latents `[*B, D, h, w]` (OREO); an int means sequences.
    """

    def __init__(
        self,
        latent_shape: Sequence[int] = (16, 16, 16),
        n_s: int | None = 4,
        *,
        use_speed: bool = True,
        speed_scale: float = SPEED_SCALE,
        compressor: Sequence[int] = (512, 256),
        head_hidden: Sequence[int] = (64,),
        conv: Sequence[int] = (),
        head_output: str = "sigmoid",
        aux_dim: int = 0,
    ) -> None:
        super().__init__()
        if isinstance(aux_dim, bool) or not isinstance(aux_dim, int) or aux_dim < 0:
            raise ValueError(f"aux_dim must be an int >= 0, got {aux_dim!r}")
        if len(latent_shape) != 3 or min(latent_shape) < 1:
            raise ValueError(f"latent_shape must be (D, h, w) of positive ints, got {latent_shape}")
        if n_s is not None and (isinstance(n_s, bool) or not isinstance(n_s, int) or n_s < 1):
            raise ValueError(f"n_s must be None (single frame) or an int >= 1, got {n_s!r}")
        if not compressor:
            raise ValueError("compressor needs at least one hidden layer width")
        self.in_shape = tuple(latent_shape) if n_s is None else (n_s, *latent_shape)
        d, h, w = latent_shape
        # Optional conv stem over the latent grid (frames stacked on channels), 3×3 stride 2
        # per width: a spatial prior and far fewer weights than the MLP over 16k inputs.
        self.conv = None
        in_dim = int(torch.tensor(self.in_shape).prod())
        if conv:
            self.conv = ConvNet(in_features=d * (n_s or 1), num_cells=[int(c) for c in conv],
                                kernel_sizes=3, strides=2, paddings=1, activation_class=nn.ReLU)
            with torch.no_grad():
                in_dim = self.conv(torch.zeros(1, d * (n_s or 1), h, w)).numel()
        self.compressor, out = mlp(in_dim, compressor)
        self.tail = _SpeedHeads(out, use_speed, speed_scale, head_hidden, head_output)
        self.aux_dim = aux_dim
        self.aux = nn.Linear(out, aux_dim) if aux_dim else None

    def forward(self, latent: Tensor, speed: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor]:
        """The action; with an auxiliary head, ``(action, predicted expert state)``."""
        k = len(self.in_shape)
        if latent.ndim < k or tuple(latent.shape[-k:]) != self.in_shape:
            raise ValueError(
                f"latent must end with shape {self.in_shape}, got {tuple(latent.shape)}"
            )
        lead = latent.shape[:-k]
        if self.conv is None:
            x = latent.reshape(*lead, -1)
        else:
            x = self.conv(latent.reshape(-1, int(torch.tensor(self.in_shape[:-2]).prod()),
                                         *self.in_shape[-2:])).reshape(*lead, -1)
        feat = self.compressor(x)
        action = self.tail(feat, speed)
        return action if self.aux is None else (action, self.aux(feat))


class CNNNet(nn.Module):
    """`cnn` baseline: raw uint8 pixels `[*B, 3, H, W]` (+ speed) -> `[*B, 3]`."""

    def __init__(
        self,
        image_size: Sequence[int] = (64, 64),
        *,
        channels: Sequence[int] = (32, 64, 64, 64),
        use_speed: bool = True,
        speed_scale: float = SPEED_SCALE,
        compressor: Sequence[int] = (256,),
        head_hidden: Sequence[int] = (64,),
        head_output: str = "sigmoid",
    ) -> None:
        super().__init__()
        if not channels:
            raise ValueError("channels needs at least one conv layer width")
        # Conv(4, stride 2, pad 1)+ReLU per width, then SquashDims: the flatten of [C, h, w].
        self.conv = ConvNet(in_features=3, num_cells=[int(c) for c in channels], kernel_sizes=4,
                            strides=2, paddings=1, activation_class=nn.ReLU)
        self.image_size = tuple(int(s) for s in image_size)
        with torch.no_grad():
            n = self.conv(torch.zeros(1, 3, *self.image_size)).numel()
        self.compressor, width = mlp(n, compressor)
        self.tail = _SpeedHeads(width, use_speed, speed_scale, head_hidden, head_output)

    def forward(self, pixels: Tensor, speed: Tensor | None = None) -> Tensor:
        if pixels.ndim < 3 or tuple(pixels.shape[-3:]) != (3, *self.image_size):
            raise ValueError(
                f"pixels must end with shape {(3, *self.image_size)}, got {tuple(pixels.shape)}"
            )
        x = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
        lead = x.shape[:-3]
        feat = self.conv(x.reshape(-1, *x.shape[-3:]))  # [N, C*h*w]
        feat = self.compressor(feat).reshape(*lead, -1)
        return self.tail(feat, speed)


AUX_KEY = "expert_state_pred"


class _KeyedPolicy(TensorDictModule):
    """TensorDictModule reading `[obs_key, speed_key?]` and writing `action_key` (+ `AUX_KEY`
    with an auxiliary state head)."""

    def __init__(self, net: nn.Module, obs_key, speed_key, action_key) -> None:
        in_keys = [obs_key, speed_key] if net.tail.use_speed else [obs_key]
        out_keys = [action_key, AUX_KEY] if getattr(net, "aux", None) is not None else [action_key]
        super().__init__(net, in_keys=in_keys, out_keys=out_keys)
        self.obs_key, self.speed_key, self.action_key = obs_key, speed_key, action_key

    def with_latent_key(self, key: NestedKey) -> TensorDictModule:
        """Same weights, reading `key` (e.g. `"latent"` at evaluation)."""
        return _KeyedPolicy(self.module, key, self.speed_key, self.action_key)


class SEMIPolicy(_KeyedPolicy):
    """SEMI / SW / OREO / dropout policy over VQ latents. See `SEMINet` for the args."""

    def __init__(
        self,
        latent_shape: Sequence[int] = (16, 16, 16),
        n_s: int | None = 4,
        *,
        latent_key: NestedKey = "masked_latent",
        speed_key: NestedKey = "speed",
        action_key: NestedKey = "action",
        **net_kwargs,
    ) -> None:
        super().__init__(SEMINet(latent_shape, n_s, **net_kwargs), latent_key, speed_key, action_key)


class CNNPolicy(_KeyedPolicy):
    """`cnn` baseline policy on single raw frames (`pixels`)."""

    def __init__(
        self,
        image_size: Sequence[int] = (64, 64),
        *,
        pixels_key: NestedKey = "pixels",
        speed_key: NestedKey = "speed",
        action_key: NestedKey = "action",
        **net_kwargs,
    ) -> None:
        super().__init__(CNNNet(image_size, **net_kwargs), pixels_key, speed_key, action_key)
