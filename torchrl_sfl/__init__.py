"""torchrl-sfl: Successor Feature Landmarks as TorchRL components."""

__version__ = "0.1.0"
