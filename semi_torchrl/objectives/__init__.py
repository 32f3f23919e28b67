"""The BC loss (paper Eq. 2) on TorchRL's ``BCLoss``."""

from semi_torchrl.objectives.bc import SEMIBCLoss

__all__ = ["SEMIBCLoss"]
