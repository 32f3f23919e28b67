"""`VQEncode`: the encoder box of the paper's Fig. 2 as a TorchRL transform.

`pixels [*B, 3, H, W]` become `latent` (z_e, what the policies read) and `codes` (the nearest
codebook entry per cell, what the masks of `semi_torchrl.modules.transforms` drop). It runs in
a `TransformedEnv` (evaluation, where the policy reads `latent`) and on replay-buffer samples
(training). Its own module because it is the one transform every method that reads latents
uses, masks or not; `semi_torchrl.modules.transforms` re-exports it.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from semi_torchrl.modules.vqvae import VQVAE

__all__ = ["VQEncode"]


class VQEncode(Transform):
    """`pixels [*B, 3, H, W]` -> `latent [*B, D, h, w]` (z_e) and `codes [*B, h, w]`.

    Any leading dims work, including a time dim (`[B, T, 3, H, W]`).

    Frozen (default): both outputs are computed under `torch.no_grad()` from `vqvae`
    without changing its parameters or codebook. `finetune=True` is the OREO variant
    where the encoder keeps training during BC: `latent` comes from `vqvae` *with*
    gradients, while `codes` come from a frozen deep copy taken at construction, so the
    masks stay those of the pretrained quantiser. Optimise `trainable_parameters()`.

    `device` pins the encoder to that device whatever the env's: TorchRL moves a
    `TransformedEnv`'s transforms to the env's device (the CPU, where highway-env runs), which
    would move the VQ-VAE back. Pinned, the pixels go to the encoder and its outputs come back
    to the pixels' device, so the env's tensordicts never hold an accelerator's tensors
    (`semi_torchrl.evaluation.device`). None (the default): the transform moves as any other.
    """

    def __init__(
        self,
        vqvae: VQVAE,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        finetune: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        in_keys = list(in_keys) if in_keys is not None else ["pixels"]
        out_keys = list(out_keys) if out_keys is not None else ["latent", "codes"]
        if len(in_keys) != 1 or len(out_keys) != 2:
            raise ValueError(
                f"VQEncode needs 1 in_key (pixels) and 2 out_keys (latent, codes), "
                f"got in_keys={in_keys}, out_keys={out_keys}"
            )
        if not isinstance(vqvae, VQVAE):
            raise ValueError(f"vqvae must be a semi_torchrl.vqvae.VQVAE, got {type(vqvae).__name__}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.vqvae = vqvae
        self.finetune = bool(finetune)
        self.code_model: VQVAE | None = None
        if self.finetune:
            self.code_model = copy.deepcopy(vqvae).requires_grad_(False).eval()
        self.pinned = None if device is None else torch.device(device)
        if self.pinned is not None:
            if self.finetune:
                raise ValueError("VQEncode: device pins a frozen encoder (evaluation); finetune=True moves with .to()")
            vqvae.to(self.pinned)
            # Out of the module tree: ``nn.Module.to`` reaches every registered child, through a
            # ``Compose`` too (TorchRL moves an env's whole transform), so a registered encoder
            # would be moved back. Frozen, it needs no state dict or parameters() of this module.
            del self._modules["vqvae"]
            object.__setattr__(self, "vqvae", vqvae)

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """Encoder parameters that receive gradients (empty when frozen)."""
        return iter(self.vqvae.encoder.parameters()) if self.finetune else iter(())

    def encode(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """(latent, codes) for a pixel tensor, following the frozen/finetune rule.

        Pixels are moved to the VQ-VAE's device first: a replay buffer's storage usually
        lives on the CPU while the encoder runs on the accelerator (in a `TransformedEnv`
        TorchRL moved the transform to the env's device, so this is a no-op unless the encoder
        is pinned elsewhere, whose outputs then go back to the pixels' device).
        """
        home = pixels.device
        pixels = pixels.to(next(self.vqvae.parameters()).device)
        if self.finetune:
            latent = self.vqvae.encode(pixels)
            with torch.no_grad():
                codes = self.code_model.codes(pixels)
            return latent, codes
        with torch.no_grad():
            latent = self.vqvae.encode(pixels)
            flat = latent.movedim(-3, -1).reshape(-1, latent.shape[-3])
            codes = self.vqvae.quantizer.nearest(flat).reshape(*latent.shape[:-3], *latent.shape[-2:])
        if self.pinned is not None:
            return latent.to(home), codes.to(home)
        return latent, codes

    def _encode_into(self, td: TensorDictBase, *, tolerant: bool) -> TensorDictBase:
        pixels = td.get(self.in_keys[0], default=None)
        if pixels is None:
            if tolerant:
                return td
            raise KeyError(f"VQEncode: key {self.in_keys[0]!r} not found in the tensordict")
        latent, codes = self.encode(pixels)
        td.set(self.out_keys[0], latent)
        td.set(self.out_keys[1], codes)
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replay buffer / module path: with `finetune=True` the latent carries gradients."""
        return self._encode_into(tensordict, tolerant=False)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Env step path. Always without gradients, even with finetune=True: nothing
        # backpropagates through an env's observations, and a rollout would otherwise
        # keep one autograd graph per frame alive.
        with torch.no_grad():
            return self._encode_into(next_tensordict, tolerant=self.missing_tolerance)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # The base `Transform._reset` does nothing, so the reset frame must be encoded
        # here. Tolerant of a missing `pixels` entry like TorchRL's own observation
        # transforms on reset; done with an argument rather than by flipping
        # `missing_tolerance` through TorchRL's private `_set_missing_tolerance`.
        with torch.no_grad():
            return self._encode_into(tensordict_reset, tolerant=True)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise ValueError("VQEncode needs a Composite observation spec")
        in_key = self.in_keys[0]
        if in_key not in observation_spec.keys(True, True):
            return observation_spec
        pix = observation_spec[in_key]
        lead = pix.shape[:-3]
        d, h, w = self.vqvae.latent_shape(tuple(pix.shape[-2:]))
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*lead, d, h, w), dtype=torch.float32, device=pix.device
        )
        observation_spec[self.out_keys[1]] = Bounded(
            low=0,
            high=self.vqvae.cfg.num_codes - 1,
            shape=(*lead, h, w),
            dtype=torch.int64,
            device=pix.device,
        )
        return observation_spec
