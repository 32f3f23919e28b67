"""The method registry: one record per behaviour-cloning method of the paper's comparison.

Why a registry (LeRobot's policy registry is the model): the five methods differ only in
what the policy reads (pixels or VQ latents), how many frames (one or a sequence of n_s),
which augmentation masks the training input, and whether they need (or fine-tune) the
VQ-VAE encoder. Everything downstream — the sampler, the mask transform, the policy net, the
evaluation transforms, the stages of the main job — asks the record, so adding a method is
one record; no module compares method names. The five of the paper are registered here; a
user's own method is one :func:`register_method` call from their module (docs/extending.md),
and it reaches training, evaluation, table2 and the paired statistics like these.

Layer: above ``modules`` (it names their classes), below ``trainers`` and ``evaluation``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import torch
from torchrl.envs.transforms import Transform

from semi_torchrl.envs.towns import restore_towns, user_towns
from semi_torchrl.modules.policy import CNNPolicy, SEMIPolicy
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform

__all__ = ["Method", "METHODS", "DEFAULT_N_S", "WithRegistry", "get_method", "make_policy",
           "method_names", "register_method", "restore_methods", "user_methods"]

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
        net_section: the ``policy`` config section holding its net's kwargs (``net`` for the
            latent policies, ``cnn`` for the pixel one), so configs need no per-method code.
    """

    name: str
    label: str
    description: str
    input_key: str
    sequence: bool
    mask: MaskFactory | None = None
    finetune_encoder: bool = False
    net_section: str = "net"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"method name must be an identifier-like str (e.g. 'semi_k2'), got {self.name!r}")
        if self.input_key not in ("pixels", "latent"):
            raise ValueError(f"method {self.name!r}: input_key must be 'pixels' or 'latent', got {self.input_key!r}")
        if self.finetune_encoder and self.input_key != "latent":
            raise ValueError(f"method {self.name!r}: only a latent method can fine-tune the encoder")
        if self.mask is not None and not callable(self.mask):
            raise ValueError(f"method {self.name!r}: mask must be a callable building a Transform, got {self.mask!r}")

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
        each frame's own codes, an ablation)."""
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
    Method("cnn", "CNN", "CNN behaviour cloning on BEV pixels [18]", "pixels", sequence=False,
           net_section="cnn"),
    Method("oreo", "OREO", "single-frame VQ latents, semantic masks, encoder fine-tuned (OREO [5])",
           "latent", sequence=False, mask=_semantic_mask, finetune_encoder=True),
    Method("sw", "SW", "n_s-frame VQ latents, no mask (sequence baseline)", "latent", sequence=True),
    Method("semi", "SEMI", "n_s-frame VQ latents, semantic masks from the first frame (SEMI)",
           "latent", sequence=True, mask=_semantic_mask),
    Method("dropout", "Dropout", "n_s-frame VQ latents, random cell dropout (ablation)", "latent",
           sequence=True, mask=_random_dropout),
)
_METHODS: dict[str, Method] = {m.name: m for m in _REGISTRY}
_BUILTIN = frozenset(_METHODS)
METHODS: MappingProxyType[str, Method] = MappingProxyType(_METHODS)
"""Every registered method by name, the paper's five first (a read-only view that shows later
:func:`register_method` calls too)."""


def method_names() -> tuple[str, ...]:
    """The registered methods' names, in registration order."""
    return tuple(METHODS)


def register_method(method: Method) -> Method:
    """Add ``method`` to :data:`METHODS`: ``method=<name>`` then trains, evaluates, runs in
    table2 and is paired against SEMI in the statistics.

    A mask factory must be a module-level function (worker processes receive the method by
    pickling, :func:`user_methods`). Registering an equal record twice is a no-op; another
    record under a taken name, or a name of the reference rows (expert, zero, stop), is an error.
    """
    if not isinstance(method, Method):
        raise TypeError(f"register_method takes a semi_torchrl.Method, got {type(method).__name__}")
    if method.name in ("expert", "zero", "stop"):
        raise ValueError(f"method name {method.name!r} is a reference row's; choose another")
    known = _METHODS.get(method.name)
    if known is not None:
        if known == method:
            return known
        raise ValueError(f"method {method.name!r} is already registered with other settings; "
                         f"choose another name (taken: {', '.join(_METHODS)})")
    _METHODS[method.name] = method
    return method


def user_methods() -> tuple[Method, ...]:
    """The methods registered beyond the paper's five: what a worker process needs to know."""
    return tuple(m for n, m in _METHODS.items() if n not in _BUILTIN)


def restore_methods(methods: Sequence[Method]) -> None:
    """Register the driver's :func:`user_methods` here (in a worker process; idempotent)."""
    for m in methods:
        register_method(m)


class WithRegistry:
    """``fn`` that first registers the driver's user towns and methods where it runs.

    Why: worker processes (evaluation pools, collectors, Ray tasks) start from a fresh import of
    the package and know only the built-in towns and methods; a picklable wrapper carries the
    driver's registrations with the work, so a town or method registered in a script, a test or
    a notebook also exists there.
    """

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.towns = user_towns()
        self.methods = user_methods()

    def restore(self) -> None:
        """Register the carried towns and methods in this process."""
        restore_towns(self.towns)
        restore_methods(self.methods)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self.restore()
        return self.fn(*args, **kwargs)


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
