"""fapclone.render: the clone model and everything about drawing it (cameras, visibility,
differentiable texture-blended shading and its Jacobians, lit OpenGL playback, overlays).

`render` never imports `tracker`."""

#: The public modules of the package.
__all__ = ["camera", "clone", "errors", "files", "gl", "overlay", "raster", "shading"]
