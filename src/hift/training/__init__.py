"""Training: loss, optimiser schedule, loop, distributed."""
