"""Rendered perception (docs/perception.md): the target's pattern, camera images of it, and feature detectors.

- ``target_texture(problem)``: the pattern on the target plane (marker or dots), its frame and size.
- ``render(problem, oMc, twist=..., rng=...)``: the 8-bit image the true camera sees (``Renderer``).
- ``Detector.from_problem(problem).detect(image)``: the target's pixels in any numpy image.
- ``RenderedSensor(problem)``: render + detect + undistort, the ``vservo.sensing.Sensor`` of
  ``perception.mode = "rendered"``.
- ``structure_tensor`` / ``min_eigenvalue``: the seed's corner response (§11.3).
"""

from __future__ import annotations

from .corners import CornerDetector, local_maxima, min_eigenvalue, structure_tensor
from .detectors import ArucoMarkerDetector, Detector, as_grey
from .dots import DotsDetector
from .lens import distort_pixels, undistort_pixels
from .patterns import PlanarTarget, planar_target, target_texture
from .rendering import Renderer, render, renderer_for
from .sensor import RenderedSensor

__all__ = ["ArucoMarkerDetector", "CornerDetector", "Detector", "DotsDetector", "PlanarTarget", "RenderedSensor",
           "Renderer", "as_grey", "distort_pixels", "local_maxima", "min_eigenvalue", "planar_target", "render",
           "renderer_for", "structure_tensor", "target_texture", "undistort_pixels"]
