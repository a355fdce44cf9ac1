"""Recording rigs: calibration, multi-view video I/O, synthetic recordings."""

#: The public modules of the package.
__all__ = ["board_calibration", "calibration", "synth", "video"]
