"""Face landmarks of real video: MediaPipe Face Landmarker and its 478-point topology.

Conventions:
- Image landmarks (`LandmarkTrack.points`): pixels, x right, y down (pixel (0, 0) is the centre of
  the top-left pixel, as OpenCV), and MediaPipe's relative depth z in pixels (z·width: smaller is
  nearer the camera; its scale is that of x within 5 %).
- Canonical face (`topology.canonical_face`): the MediaPipe canonical mesh in mm, already in the
  MPEG-4 head frame (+x the face's own left, +y up, +z towards the viewer).
- Left/right are the face's own: 263/362 are the face's left eye corners (image right for a frontal
  face), 33/133 its right ones.

Modules: `topology` (indices, loops, the rigid set, feature points, the canonical mesh read from the
model bundle), `detect` (the landmarker, model-file resolution, landmark track files).
"""

#: The public modules of the package.
__all__ = ["detect", "topology"]
