"""Tracking: the per-frame fit, the sequence loop, evaluation against ground truth."""

#: The public modules of the package.
__all__ = ["accuracy", "agreement", "fit", "landmark_fit", "real", "sequence", "status", "track"]
