"""The method registry: one record per behaviour-cloning method of the paper's comparison.

Why a registry (LeRobot's policy registry is the model): the five methods differ only in
what the policy reads (pixels or VQ latents), how many frames (one or a sequence of n_s),
which augmentation masks the training input, and whether they need (or fine-tune) the
VQ-VAE encoder. Everything downstream — the sampler, the mask transform, the policy net, the
evaluation transforms, the stages of the main job — asks the record, so adding a method is
one entry here plus its configuration; no module compares method names.

Layer: above ``modules`` (it names their classes), below ``trainers`` and ``evaluation``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import torch
from torchrl.envs.transforms import Transform

from semi_torchrl.modules.policy import CNNPolicy, SEMIPolicy
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform

__all__ = ["Method", "METHODS", "get_method", "method_names", "make_policy", "DEFAULT_N_S"]

DEFAULT_N_S = 4  # Table 1 Sequence_length

MaskFactory = Callable[..., Transform]


def _semantic_mask(num_codes: int, mask_prob: float, num_masks: int,
                   generator: torch.Generator | None = None, rescale: bool = False,
                   reference: str = "first_frame") -> Transform:
    return SemanticMaskTransform(num_codes, mask_prob, num_masks, generator=generator,
                                 rescale=rescale, reference=reference)


def _random_dropout(num_codes: int, mask_prob: float, num_masks: int,
                    generator: torch.Generator | None = None, rescale: bool = False,
                    reference: str = "first_frame") -> Transform:
    del num_codes  # dropout hides latent cells, not codebook entries
    if reference != "first_frame":
        raise ValueError(f"mask_reference={reference!r} applies to semantic masks only; random cell "
                         "dropout hides the same cells in every frame (leave it 'first_frame')")
    return RandomDropoutTransform(mask_prob, num_masks, generator=generator, rescale=rescale)


@dataclass(frozen=True)
class Method:
    """What one method is, as data.

    Attributes:
        name: the registry key (``method=`` on every command line).
        label: its row name in the paper's Table 2.
        description: one line for ``--help`` and reports.
        input_key: the observation the policy reads: ``"pixels"`` or ``"latent"``.
        sequence: reads ``n_s`` frames (True) or a single frame (False).
        mask: builds the training-time mask transform ``(num_codes, mask_prob, num_masks,
            generator, rescale, reference)``; ``None``: the policy trains on the clean input.
        finetune_encoder: trains the VQ-VAE encoder with the policy (published OREO does);
            ``False``: the frozen encoder's latents are cached once.
    """

    name: str
    label: str
    description: str
    input_key: str
    sequence: bool
    mask: MaskFactory | None = None
    finetune_encoder: bool = False

    def __post_init__(self) -> None:
        if self.finetune_encoder and self.input_key != "latent":
            raise ValueError(f"method {self.name!r}: only a latent method can fine-tune the encoder")

    @property
    def needs_vqvae(self) -> bool:
        """Latent methods read the VQ-VAE encoder's output (the mask needs its codes too)."""
        return self.input_key == "latent"

    @property
    def policy_key(self) -> str:
        """The key the policy reads during training: the masked latent when masked."""
        return "masked_latent" if self.mask is not None else self.input_key

    @property
    def frame_keys(self) -> tuple[str, ...]:
        """The per-frame entries a training sample gathers (codes feed the mask).

        A fine-tuning method gathers ``pixels`` (the trainable encoder computes ``latent``
        in the loop) and the *frozen* pretrained quantiser's cached ``codes``, so its masks
        stay those of the pretrained VQ-VAE while the encoder moves.
        """
        if self.finetune_encoder:
            return ("pixels", "codes")
        return ("latent", "codes") if self.needs_vqvae else (self.input_key,)

    def n_s(self, n_s: int) -> int:
        """Frames per sample: ``n_s`` for sequence methods, 1 for single-frame ones."""
        return int(n_s) if self.sequence else 1

    def make_mask(self, num_codes: int, mask_prob: float, num_masks: int,
                  generator: torch.Generator | None = None, rescale: bool = False,
                  reference: str = "first_frame") -> Transform | None:
        """The training mask; ``rescale`` divides kept latents by 1 - p (dropout's
        convention; ``PolicyTrainConfig.mask_rescale`` chooses); ``reference``: which frame's
        codes pick what a semantic mask hides (``first_frame``: paper §3.2; ``per_frame``:
        each frame's own codes, the issue #12 ablation)."""
        if self.mask is None:
            return None
        return self.mask(num_codes, mask_prob, num_masks, generator, rescale, reference)

    def make_policy(self, **cfg: Any) -> SEMIPolicy | CNNPolicy:
        """The policy net, keyed for training (``cfg``: the net's kwargs and input shape)."""
        if not self.needs_vqvae:
            return CNNPolicy(**cfg)
        if not self.sequence:
            if cfg.pop("n_s", None) not in (None, 1):
                raise ValueError(f"method {self.name!r} is single-frame: n_s must be None or 1")
            return SEMIPolicy(n_s=None, **{"latent_key": self.policy_key, **cfg})
        return SEMIPolicy(**{"n_s": DEFAULT_N_S, "latent_key": self.policy_key, **cfg})


_REGISTRY = (
    Method("cnn", "CNN", "CNN behaviour cloning on BEV pixels [18]", "pixels", sequence=False),
    Method("oreo", "OREO", "single-frame VQ latents, semantic masks, encoder fine-tuned (OREO [5])",
           "latent", sequence=False, mask=_semantic_mask, finetune_encoder=True),
    Method("sw", "SW", "n_s-frame VQ latents, no mask (sequence baseline)", "latent", sequence=True),
    Method("semi", "SEMI", "n_s-frame VQ latents, semantic masks from the first frame (SEMI)",
           "latent", sequence=True, mask=_semantic_mask),
    Method("dropout", "Dropout", "n_s-frame VQ latents, random cell dropout (ablation)", "latent",
           sequence=True, mask=_random_dropout),
)
METHODS: MappingProxyType[str, Method] = MappingProxyType({m.name: m for m in _REGISTRY})


def method_names() -> tuple[str, ...]:
    return tuple(METHODS)


def get_method(name: str | Method) -> Method:
    """The registry record of ``name``; a clear error naming the valid methods otherwise."""
    if isinstance(name, Method):
        return name
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}") from None


def make_policy(method: str, **cfg: Any) -> SEMIPolicy | CNNPolicy:
    """Policy for a registered method (``cfg``: e.g. ``latent_shape``, ``n_s``, ``use_speed``,
    ``compressor``; ``latent_key`` overrides the key the method reads)."""
    return get_method(method).make_policy(**cfg)
