"""Pseudo X-rays: perspective ray casting of label and intensity volumes, Beer-Lambert, presentation."""

from .geometry import ProjectionGeometry, VolumePose, rotation_matrix

__all__ = ["ProjectionGeometry", "VolumePose", "rotation_matrix"]
