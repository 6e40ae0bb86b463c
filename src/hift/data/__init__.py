"""Data: dataset readers, pair sampling, augmentation, training labels, synthetic data."""
