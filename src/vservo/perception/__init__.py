"""Rendered perception (DESIGN §3c): the target's pattern, camera images of it, and feature detectors."""

from __future__ import annotations

from .patterns import PlanarTarget, planar_target, target_texture

__all__ = ["PlanarTarget", "planar_target", "target_texture"]
