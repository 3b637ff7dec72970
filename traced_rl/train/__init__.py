"""Factories, checkpoints and logging for the training recipes."""
