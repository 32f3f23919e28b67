"""TorchRL transforms for SEMI: the masks of §3.2 (and, re-exported, the VQ encoding).

* `VQEncode` (`semi_torchrl.modules.vq_encode`, re-exported here) turns `pixels` into
  `latent` (z_e) and `codes`; usable in a `TransformedEnv` and in a replay buffer.
* `SemanticMaskTransform` is the OREO/SEMI mask: for each sample and each of `num_masks`
  copies it drops whole codebook entries (every cell whose code is dropped, all D
  channels). In SEMI the cells are chosen from the sequence's FIRST frame and the same
  spatial mask multiplies every frame (Algorithm 1: "construct masks based on
  z_q(x_0)"). One sample becomes `num_masks` samples: the tensordict gains a trailing batch
  dim of size `num_masks`, other entries are expanded views (no copy).
* `RandomDropoutTransform` is the `dropout` baseline: random latent *cells* at the same
  rate (one draw per cell (h, w) and mask, shared over the D channels and the T frames, so
  it hides regions as a semantic mask does, but chosen blindly), with the identical output
  layout and the same `rescale` rule, so the training code does not branch.

Both masks are training-only augmentations for replay-buffer samples and refuse, with
their own message, to be attached to an env (see `_MaskBase._refuse_env`).

Masking never looks at `self.training`: TorchRL puts replay-buffer transforms in eval
mode, and masking there is exactly the intended use.

Time-dim detection (masks): the tensordict's batch dims are the sample dims; the rest of
`latent` is its feature shape. Feature shape `[D, h, w]` (codes `[h, w]`) is a single
frame (OREO); `[T, D, h, w]` (codes `[T, h, w]`) is a sequence (SEMI, the DESIGN.md
layout). `time_dim=None` infers this, `True`/`False` enforce it. A time dim that is a
*batch* dim of the tensordict is not supported (it would split a sequence across
samples); gather sequences with `semi_torchrl.data.sequences` instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NoReturn

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Composite, TensorSpec
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from semi_torchrl.modules.vq_encode import VQEncode

__all__ = ["VQEncode", "SemanticMaskTransform", "RandomDropoutTransform"]

GeneratorLike = torch.Generator | int | None


def _make_generator(generator: GeneratorLike) -> torch.Generator | None:
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    if isinstance(generator, int) and not isinstance(generator, bool):
        return torch.Generator().manual_seed(generator)
    raise ValueError(
        f"generator must be a torch.Generator, an int seed or None, got {type(generator).__name__}"
    )


class _MaskBase(Transform):
    """Shared plumbing: validation, RNG, and the trailing `num_masks` batch dim."""

    def __init__(
        self,
        prob: float,
        num_masks: int,
        in_keys: Sequence[NestedKey] | None,
        out_keys: Sequence[NestedKey] | None,
        rescale: bool,
        generator: GeneratorLike,
        prob_name: str,
    ) -> None:
        in_keys = list(in_keys) if in_keys is not None else ["latent"]
        out_keys = list(out_keys) if out_keys is not None else ["masked_latent"]
        if len(in_keys) != 1 or len(out_keys) != 1:
            raise ValueError(
                f"{type(self).__name__} needs exactly one in_key and one out_key, "
                f"got in_keys={in_keys}, out_keys={out_keys}"
            )
        if not isinstance(prob, (int, float)) or not 0.0 <= float(prob) < 1.0:
            raise ValueError(f"{prob_name} must be in [0, 1), got {prob!r}")
        if isinstance(num_masks, bool) or not isinstance(num_masks, int) or num_masks < 1:
            raise ValueError(f"num_masks must be an int >= 1, got {num_masks!r}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.prob = float(prob)
        self.num_masks = num_masks
        self.rescale = bool(rescale)
        self.generator = _make_generator(generator)

    @property
    def keep_value(self) -> float:
        """Value of a kept element: 1/(1-p) with rescale (expectation preserved), else 1."""
        return 1.0 / (1.0 - self.prob) if self.rescale else 1.0

    def _rand(self, shape: Sequence[int], device: torch.device) -> Tensor:
        g = self.generator
        if g is None:
            return torch.rand(shape, device=device)
        return torch.rand(shape, generator=g, device=g.device).to(device)

    def _get(self, td: TensorDictBase, key: NestedKey) -> Tensor:
        value = td.get(key, default=None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: key {key!r} not found; present: {list(td.keys())}")
        return value

    def _mask(self, latent: Tensor, td: TensorDictBase) -> Tensor:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent = self._get(tensordict, self.in_keys[0])
        if not latent.dtype.is_floating_point:
            raise ValueError(f"{self.in_keys[0]!r} must be floating point, got {latent.dtype}")
        masked = self._mask(latent, tensordict)
        out = tensordict.unsqueeze(-1).expand(*tensordict.batch_size, self.num_masks)
        out.set(self.out_keys[0], masked)
        return out

    # ------------------------------------------------------------ refusing env use
    # A mask turns one sample into `num_masks`: a new trailing batch dim that no env
    # spec can describe, and evaluation must see unmasked latents anyway. TorchRL only
    # notices at the first reset, deep in `transform_output_spec` ("The key
    # 'masked_latent' is unaccounted for"), because the base `Transform._reset` never
    # calls `_call` and specs are built lazily. So refuse as soon as the transform is
    # attached to an env (`set_container`, which TorchRL calls on `TransformedEnv(...,
    # t)`, `env.append_transform(t)`, `env.transform = t` and, through `Compose`, on a
    # Compose that reaches an env later), and again on every env hook in case it got
    # there anyway (e.g. the error of `append_transform` was caught).
    def _refuse_env(self) -> NoReturn:
        name = type(self).__name__
        raise RuntimeError(
            f"{name} cannot be used in an env (TransformedEnv / append_transform): it is "
            "a training-only augmentation for replay-buffer samples, which turns each "
            "sample into num_masks masked copies (a new batch dim no env spec can hold). "
            "Put only VQEncode in the env (the policy reads 'latent') and apply "
            f"{name} to training batches instead: ReplayBuffer(..., transform=...), "
            "rb.append_transform(...), or call it on a sampled tensordict. It is not for "
            "a TransformedEnv."
        )

    def set_container(self, container: Transform | EnvBase) -> None:
        # A Compose resolves (through nested Composes) to the env holding it, or None.
        env = container if isinstance(container, EnvBase) else getattr(container, "container", None)
        if env is not None:
            self._refuse_env()
        super().set_container(container)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._refuse_env()

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._refuse_env()

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        self._refuse_env()

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        self._refuse_env()


class SemanticMaskTransform(_MaskBase):
    """OREO / SEMI object masks (§3.2), vectorised over samples, copies and codes.

    For every sample and copy m, keep_k ~ Bernoulli(1 - mask_prob) for each of the
    `num_codes` codebook entries; the mask at cell (y, x) is keep[codes[ref, y, x]] and
    multiplies all D channels there. With a time dim, `reference="first_frame"` takes the
    codes of frame 0 and applies that one spatial mask to every frame (SEMI);
    `"per_frame"` indexes keep with each frame's own codes (same keep vector, so an object
    is dropped wherever it moves). `rescale` divides kept values by (1 - mask_prob).

    Input `latent [*B, D, h, w]` + `codes [*B, h, w]` or `latent [*B, T, D, h, w]` +
    `codes [*B, T, h, w]` (see the module docstring for time-dim detection). Output:
    batch `[*B, num_masks]`, `masked_latent [*B, num_masks, (T,) D, h, w]`.
    """

    def __init__(
        self,
        num_codes: int,
        mask_prob: float,
        num_masks: int,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        codes_key: NestedKey = "codes",
        reference: Literal["first_frame", "per_frame"] = "first_frame",
        rescale: bool = True,
        generator: GeneratorLike = None,
        time_dim: bool | None = None,
    ) -> None:
        if isinstance(num_codes, bool) or not isinstance(num_codes, int) or num_codes < 1:
            raise ValueError(f"num_codes must be an int >= 1, got {num_codes!r}")
        if reference not in ("first_frame", "per_frame"):
            raise ValueError(f"reference must be 'first_frame' or 'per_frame', got {reference!r}")
        if time_dim not in (None, True, False):
            raise ValueError(f"time_dim must be None, True or False, got {time_dim!r}")
        super().__init__(mask_prob, num_masks, in_keys, out_keys, rescale, generator, "mask_prob")
        self.num_codes = num_codes
        self.codes_key = codes_key
        self.reference = reference
        self.time_dim = time_dim

    @property
    def mask_prob(self) -> float:
        return self.prob

    def _has_time(self, feat_ndim: int) -> bool:
        if feat_ndim not in (3, 4) or (self.time_dim is not None and feat_ndim != 3 + self.time_dim):
            allowed = {None: "3 ([D,h,w]) or 4 ([T,D,h,w])", True: "4 ([T,D,h,w])",
                       False: "3 ([D,h,w])"}[self.time_dim]
            raise ValueError(
                f"{self.in_keys[0]!r} has {feat_ndim} non-batch dims (time_dim={self.time_dim}); "
                f"expected {allowed}. Is the tensordict batch_size set to the sample dims?"
            )
        return feat_ndim == 4

    def _mask(self, latent: Tensor, td: TensorDictBase) -> Tensor:
        codes = self._get(td, self.codes_key)
        bd = td.batch_dims
        lead, feat = latent.shape[:bd], latent.shape[bd:]
        has_time = self._has_time(len(feat))
        expected = (*lead, *feat[:-3], *feat[-2:])
        if tuple(codes.shape) != expected:
            raise ValueError(
                f"{self.codes_key!r} shape {tuple(codes.shape)} does not match "
                f"{self.in_keys[0]!r} shape {tuple(latent.shape)}: expected codes {expected}"
            )
        if codes.dtype.is_floating_point or codes.dtype == torch.bool:
            raise ValueError(f"{self.codes_key!r} must be an integer tensor, got {codes.dtype}")
        if codes.numel():
            lo, hi = int(codes.min()), int(codes.max())
            if lo < 0 or hi >= self.num_codes:
                raise ValueError(
                    f"{self.codes_key!r} must lie in [0, num_codes={self.num_codes}), "
                    f"got range [{lo}, {hi}]"
                )
        first = has_time and self.reference == "first_frame"
        ref = codes[..., 0, :, :] if first else codes  # [*B, (T,) h, w]
        m = self.num_masks
        keep = self._rand((*lead, m, self.num_codes), latent.device) >= self.prob
        keep = keep.to(latent.dtype).mul_(self.keep_value)  # [*B, M, K]
        idx = ref.reshape(*lead, 1, -1).expand(*lead, m, -1)
        cell = keep.gather(-1, idx).view(*lead, m, *ref.shape[bd:])  # [*B, M, (T,) h, w]
        if first:
            cell = cell.unsqueeze(-3)  # one spatial mask for every frame
        return latent.unsqueeze(bd) * cell.unsqueeze(-3)  # broadcast over D


class RandomDropoutTransform(_MaskBase):
    """`dropout` baseline: random latent cells dropped at rate `drop_prob`.

    For every sample and copy m, keep ~ Bernoulli(1 - drop_prob) once per spatial cell
    (y, x); that draw multiplies all D channels of the cell and, with a time dim, the cell
    in every frame (the shape of SEMI's first-frame mask, without the codes). `rescale`:
    `SemanticMaskTransform`'s rule (True divides kept values by 1 - drop_prob, False keeps
    them as they are; the methods pass the one flag `mask_rescale` to both).

    Input `latent [*B, D, h, w]` or `[*B, T, D, h, w]` (no codes needed). Output: batch
    `[*B, num_masks]`, `masked_latent [*B, num_masks, (T,) D, h, w]`.
    """

    def __init__(self, drop_prob: float, num_masks: int, *,
                 in_keys: Sequence[NestedKey] | None = None,
                 out_keys: Sequence[NestedKey] | None = None,
                 rescale: bool = True, generator: GeneratorLike = None) -> None:
        super().__init__(drop_prob, num_masks, in_keys, out_keys, rescale, generator, "drop_prob")

    @property
    def drop_prob(self) -> float:
        return self.prob

    def _mask(self, latent: Tensor, td: TensorDictBase) -> Tensor:
        bd = td.batch_dims
        lead, feat = latent.shape[:bd], latent.shape[bd:]
        if len(feat) not in (3, 4):
            raise ValueError(
                f"{self.in_keys[0]!r} has {len(feat)} non-batch dims; expected 3 ([D,h,w]) "
                "or 4 ([T,D,h,w]). Is the tensordict batch_size set to the sample dims?"
            )
        # One draw per (sample, mask, cell), broadcast over D (and T): [*B, M, (1,) 1, h, w].
        shape = (*lead, self.num_masks, *([1] * (len(feat) - 2)), *feat[-2:])
        keep = self._rand(shape, latent.device) >= self.prob
        return latent.unsqueeze(bd) * keep.to(latent.dtype).mul_(self.keep_value)
