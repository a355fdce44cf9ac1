"""fapclone.tracker: model building, calibration, video I/O, synthetic recordings, the two-view
analysis-by-synthesis tracker, the MPEG-4 FAP toolkit, experiments and the CLI."""

#: The public modules of the package.
__all__ = ["batch", "benchmarks", "cli", "clones", "data_paths", "demo", "experiments", "export_anim", "fap", "landmarks",
           "limits", "playback", "rig", "tracking", "viewer", "warmup", "wild"]
