"""Tracking: the per-frame fit, the sequence loop, evaluation against ground truth."""

#: The public modules of the package.
__all__ = ["evaluate", "fit", "landmark_fit", "real", "real_eval", "sequence", "status", "track"]
