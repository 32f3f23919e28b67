"""BC loss of Eq. 2: the SUM of the three per-head MSEs (throttle, brake, steer); or L1 / Huber.

Built on TorchRL's `BCLoss` (functional actor parameters, `set_keys`, the actor-writes-
`action` convention): it is run with `loss_function` (default "mse"), `reduction="none"` and reduced
here, because `BCLoss`'s own "mean" would be Eq. 2 divided by 3 (mean over the 3 action
components) and would not report the per-head terms that are worth logging.

Auxiliary state loss (``aux_weight > 0``, off by default; not the paper's): the MSE between the
policy's ``AUX_KEY`` output and the batch's ``aux_target`` (the expert's privileged state,
``expert_state``), times ``aux_weight``, added to ``loss`` and logged as ``loss_aux``. BCLoss
runs the actor on a shallow copy of the batch and returns only its action loss, so the
prediction is read from the actor's output by a forward hook (``nn.Module``'s public
``register_forward_hook``, held only while ``forward`` runs, so evaluating the same policy
module outside the loss is untouched), not by a second forward pass and not by overriding a
private ``BCLoss`` method.

All leading batch dims are averaged over, so the trailing `num_masks` dim of a masked
batch (target action expanded to `[B, M, 3]`) counts as B·M samples, which is N in Eq. 2.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torchrl.objectives import BCLoss

from semi_torchrl.modules.policy import AUX_KEY

__all__ = ["SEMIBCLoss", "LOSS_FUNCTIONS"]

HEADS = ("throttle", "brake", "steer")
# Eq. 2 is "mse"; "l1" (CILRS's control loss, Codevilla et al. 2019) regresses each head to the
# conditional median instead of the mean (docs/DESIGN.md, "Policy and heads"); "smooth_l1" is Huber's.
LOSS_FUNCTIONS = ("mse", "l1", "smooth_l1")


class SEMIBCLoss(BCLoss):
    """Eq. 2 loss. Returns `loss` (sum) and `loss_throttle`, `loss_brake`, `loss_steer`.

    The actor must write its prediction to the action key (default `"action"`, the same
    key the expert target is read from, as in `BCLoss`).
    """

    out_keys = ["loss", *(f"loss_{h}" for h in HEADS)]
    # Declared so LossModule.convert_to_functional does not warn (BCLoss lacks it).
    target_actor_network_params: TensorDictParams | None

    def __init__(self, actor_network: TensorDictModule, *, aux_weight: float = 0.0,
                 aux_target: str = "expert_state", loss_function: str = "mse") -> None:
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {', '.join(LOSS_FUNCTIONS)}, got {loss_function!r}")
        if isinstance(aux_weight, bool) or not isinstance(aux_weight, (int, float)) or not (
                math.isfinite(aux_weight) and aux_weight >= 0):
            raise ValueError(f"aux_weight must be a finite number >= 0, got {aux_weight!r}")
        if aux_weight > 0 and AUX_KEY not in getattr(actor_network, "out_keys", ()):
            raise ValueError(f"aux_weight={aux_weight} needs a policy with an auxiliary state head "
                             "(policy net aux_dim > 0)")
        super().__init__(actor_network, loss_function=loss_function, reduction="none")
        self.aux_weight, self.aux_target = float(aux_weight), aux_target

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        target = tensordict.get(self.tensor_keys.action, default=None)
        if target is None:
            raise KeyError(f"target action {self.tensor_keys.action!r} missing from the batch")
        if target.shape[-1:] != (3,):
            raise ValueError(
                f"action must have a last dim of 3 (throttle, brake, steer), got {tuple(target.shape)}"
            )
        aux: list[torch.Tensor | None] = []  # the actor's AUX_KEY output, seen by the hook
        hook = self.actor_network.register_forward_hook(
            lambda _module, _args, out: aux.append(out.get(AUX_KEY, default=None))) if self.aux_weight else None
        try:
            per_elem = super().forward(tensordict).get("loss_bc")  # [*B, 3] per-element errors
        finally:
            if hook is not None:
                hook.remove()
        per_head = per_elem.reshape(-1, 3).mean(0)
        out = {"loss": per_head.sum()}
        out.update({f"loss_{h}": per_head[i] for i, h in enumerate(HEADS)})
        if self.aux_weight:
            aux_target = tensordict.get(self.aux_target, default=None)
            if aux_target is None:
                raise KeyError(f"aux_weight > 0 needs {self.aux_target!r} in the batch (a dataset "
                               "recorded with the expert's state in its frames; older datasets lack it)")
            pred = aux[-1] if aux else None
            if pred is None:
                raise KeyError(f"aux_weight > 0 needs the policy to write {AUX_KEY!r}; it did not")
            out["loss_aux"] = ((pred - aux_target.to(pred.dtype)) ** 2).mean()
            out["loss"] = out["loss"] + self.aux_weight * out["loss_aux"]
        return TensorDict(out, batch_size=[])
