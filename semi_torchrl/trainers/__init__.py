"""Training loops (paper Algorithm 1): the VQ-VAE (Eq. 1) and the BC policies (Eq. 2).

Checkpoints (``checkpoint``), monitoring (``monitor``) and the latent cache (``latents``)
live beside them. Layer: above ``data``, ``modules``, ``objectives`` and ``methods``.

Checkpoints are `torch.save` of plain data only (state dicts, config dicts, RNG states,
the loss history), so they load with `torch.load(weights_only=True)`. They are written
atomically (`semi_torchrl.utils.io`: temporary file, fsync, `os.replace`, fsync of the
folder), so a crash never leaves a torn file.

Resuming restores model, optimiser, step count and every RNG the loop draws from (batch
sampling, masks, the global torch RNG), so an interrupted run ends with the same weights
as an uninterrupted one with the same seed (on the same machine / thread count).

A non-finite loss stops training *before* the optimiser step, with a message naming the
step and the last good checkpoint, which is left untouched.

Monitoring (`semi_torchrl.trainers.monitor`): a tqdm bar, a TorchRL logger (CSV by default,
under `out_dir/logs/<name>/scalars/`) and, when a held-out source is given, a validation
loss every `val_every` steps on a fixed subset of it. Validation draws from no RNG of the
loop, so it never changes the weights; its values go into the history entry of their step
(`val_loss`, ...) and the checkpoint keeps the best/last summary under `"val"`. The BC
checkpoint also keeps the weights of the best validation step (`"best"`), which
`load_policy` returns by default, so the evaluated policy is chosen on held-out data.
"""

from semi_torchrl.trainers.bc import PolicyTrainConfig, make_mask_transform, train_policy
from semi_torchrl.trainers.loading import load_policy, load_policy_vqvae
from semi_torchrl.trainers.vqvae import VQTrainConfig, load_vqvae, train_vqvae

__all__ = ["PolicyTrainConfig", "VQTrainConfig", "load_policy", "load_policy_vqvae", "load_vqvae",
           "make_mask_transform", "train_policy", "train_vqvae"]
