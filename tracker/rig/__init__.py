"""Recording rigs: calibration, multi-view video I/O, synthetic recordings."""
