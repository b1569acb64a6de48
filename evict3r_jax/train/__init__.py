"""Training StreamVGGT on generated scenes: losses, the optax train step, checkpoints, the loop and its CLI."""
