"""The browser side of fapclone: self-contained HTML pages showing a clone animated by its glb
(`render.gltf`) with three.js, and the `fapclone view` page of a result folder (`page`)."""

#: The public modules of the package.
__all__ = ["media", "node", "page", "result", "three", "view"]
