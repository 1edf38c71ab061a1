"""torchrl_pcm: policy-conditioned environment models for TorchRL."""

__version__ = "0.1.0"
