"""The learned parts of Fig. 2: the VQ-VAE (Eq. 1), the policy nets (feature compressor + three
heads) and the TorchRL transforms (VQEncode, SemanticMaskTransform, RandomDropoutTransform)."""

from semi_torchrl.modules.policy import CNNPolicy, SEMIPolicy
from semi_torchrl.modules.transforms import RandomDropoutTransform, SemanticMaskTransform, VQEncode
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig

__all__ = ["CNNPolicy", "RandomDropoutTransform", "SEMIPolicy", "SemanticMaskTransform", "VQEncode", "VQVAE",
           "VQVAEConfig"]
