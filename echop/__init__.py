"""echop: Echo Planning for Autonomous Driving, in plain PyTorch."""

__version__ = "0.1.0"
