"""BC loss of Eq. 2: the SUM of the three per-head MSEs (throttle, brake, steer).

Built on TorchRL's `BCLoss` (functional actor parameters, `set_keys`, the actor-writes-
`action` convention): it is run with `loss_function="mse", reduction="none"` and reduced
here, because `BCLoss`'s own "mean" would be Eq. 2 divided by 3 (mean over the 3 action
components) and would not report the per-head terms that are worth logging.

All leading batch dims are averaged over, so the trailing `num_masks` dim of a masked
batch (target action expanded to `[B, M, 3]`) counts as B·M samples, which is N in Eq. 2.
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torchrl.objectives import BCLoss

__all__ = ["SEMIBCLoss"]

HEADS = ("throttle", "brake", "steer")


class SEMIBCLoss(BCLoss):
    """Eq. 2 loss. Returns `loss` (sum) and `loss_throttle`, `loss_brake`, `loss_steer`.

    The actor must write its prediction to the action key (default `"action"`, the same
    key the expert target is read from, as in `BCLoss`).
    """

    out_keys = ["loss", *(f"loss_{h}" for h in HEADS)]
    # Declared so LossModule.convert_to_functional does not warn (BCLoss lacks it).
    target_actor_network_params: TensorDictParams | None

    def __init__(self, actor_network: TensorDictModule) -> None:
        super().__init__(actor_network, loss_function="mse", reduction="none")

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        target = tensordict.get(self.tensor_keys.action, default=None)
        if target is None:
            raise KeyError(f"target action {self.tensor_keys.action!r} missing from the batch")
        if target.shape[-1:] != (3,):
            raise ValueError(
                f"action must have a last dim of 3 (throttle, brake, steer), got {tuple(target.shape)}"
            )
        per_elem = super().forward(tensordict).get("loss_bc")  # [*B, 3] squared errors
        per_head = per_elem.reshape(-1, 3).mean(0)
        out = {"loss": per_head.sum()}
        out.update({f"loss_{h}": per_head[i] for i, h in enumerate(HEADS)})
        return TensorDict(out, batch_size=[])
