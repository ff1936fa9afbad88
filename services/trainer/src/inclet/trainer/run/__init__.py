"""One training run: its configuration and presets, the training loop, PPO, evaluation, checkpoints."""
