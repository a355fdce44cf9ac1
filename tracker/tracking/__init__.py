"""Tracking: the per-frame fit, the sequence loop, evaluation against ground truth."""
