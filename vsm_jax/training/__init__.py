"""The update step, the training loop and checkpoints."""
