"""Tracking: crops, the HiFT tracker (init/update), peer trackers."""
