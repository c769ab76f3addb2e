"""msvf-rl: residual reinforcement learning with learnable stable priors (MSVF) on TorchRL."""

__version__ = "0.1.0"
