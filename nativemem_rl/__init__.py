"""NativeMEM: memory-augmented VLA policies on TorchRL, with ManiSkill3 memory tasks."""

__version__ = "0.1.0"
