"""Add your own method: one ``Method`` record, one ``register_method`` call.

The record says what the policy reads and how its training input is masked; everything else
(sampling, the policy net, training, evaluation, table2 and the paired statistics against
SEMI) asks the record. This one, ``semi_last``, is SEMI with its masks chosen from the codes of
the sequence's *last* frame instead of its first: the objects where they are now. The mask is
an ordinary TorchRL ``Compose`` of two transforms, so any transform of your own fits here.

    python docs/examples/custom_method.py      # the registered record and one masked batch
    PYTHONPATH=docs/examples python recipes/semi_bc.py --config-name smoke plugins=[custom_method] method=semi_last
    PYTHONPATH=docs/examples python benchmarks/table2.py --config-name smoke plugins=[custom_method] methods=[sw,semi,semi_last]

A mask factory is a module-level function (worker processes receive the record by pickling).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Compose, Transform

from semi_torchrl import METHODS, Method, SemanticMaskTransform, register_method


class LastFrameCodes(Transform):
    """``mask_codes``: every frame's codes replaced by the last frame's (``codes [*B, T, h, w]``)."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        codes = tensordict.get("codes")
        return tensordict.set("mask_codes", codes[..., -1:, :, :].expand_as(codes))


def last_frame_mask(num_codes: int, mask_prob: float, num_masks: int,
                    generator: torch.Generator | None = None, rescale: bool = False,
                    reference: str = "first_frame") -> Transform:
    """The training mask of ``semi_last`` (the signature every mask factory has)."""
    del reference  # this method fixes its own reference frame
    return Compose(LastFrameCodes(), SemanticMaskTransform(
        num_codes, mask_prob, num_masks, codes_key="mask_codes", generator=generator, rescale=rescale))


SEMI_LAST = register_method(Method(
    "semi_last", "SEMI-last", "n_s-frame VQ latents, semantic masks from the last frame",
    input_key="latent", sequence=True, mask=last_frame_mask))


def main() -> TensorDict:
    print(f"registered: {', '.join(METHODS)}")
    mask = SEMI_LAST.make_mask(num_codes=16, mask_prob=0.5, num_masks=2, generator=torch.Generator().manual_seed(0))
    batch = TensorDict({"latent": torch.randn(3, 4, 8, 5, 5),  # [B, T=n_s, D, h, w]
                        "codes": torch.randint(16, (3, 4, 5, 5))}, batch_size=[3])
    out = mask(batch)
    print(f"masked_latent {tuple(out['masked_latent'].shape)} (B, num_masks, T, D, h, w)")
    return out


if __name__ == "__main__":
    main()
