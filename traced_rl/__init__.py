"""traced-rl: unsupervised environment design (TRACED, ACCEL, PLR, DR) on TorchRL."""

__version__ = "0.1.0"
