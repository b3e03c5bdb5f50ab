"""Rotation matrices (pure numpy): shared by the contact plates, the model's plate poses and the X-ray geometry."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rotation_about_axis"]


def rotation_about_axis(axis, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about a unit ``axis`` by ``angle`` (rad, right hand), by Rodrigues' formula."""
    k = np.asarray(axis, dtype=float)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
