"""Clones: building (guided PCA), the procedural speakers, ICT captures."""

#: The public modules of the package.
__all__ = ["articulation", "build", "face_mesh", "from_video", "head", "ict", "paint", "speakers", "video_texture"]
