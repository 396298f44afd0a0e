"""swarmctl: train, check and fly drone formations from one mission file."""

__version__ = "0.1.0"
