"""File input and output: checkpoints, frame sources, atomic writes."""
