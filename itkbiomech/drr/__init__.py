"""Pseudo X-rays: perspective ray casting of label and intensity volumes, Beer-Lambert, presentation, alignment.

Layers: :mod:`.geometry` (source, detector, pose; numpy), :mod:`.raycast`
(numba kernels), :mod:`.xray` (attenuation and image processing),
:mod:`.project` (ITK images in and out, ITK's ray caster as reference),
:mod:`.align` (2-D rigid registration, the pose loop).
"""

from .align import PoseAlignment, Rigid2D, align_pose, rigid_2d
from .geometry import ProjectionGeometry, VolumePose, rotation_matrix
from .project import detector_image, itk_ray_cast_drr, project_intensity, project_labels, projected_mask, pseudo_xray
from .xray import (
    BREAST_MU_PER_M,
    PHANTOM_MU_PER_M,
    attenuation_from_tissues,
    beer_lambert,
    effective_mu,
    for_presentation,
)

__all__ = ["ProjectionGeometry", "VolumePose", "rotation_matrix", "project_labels", "project_intensity",
           "projected_mask", "pseudo_xray", "detector_image", "itk_ray_cast_drr", "Rigid2D", "rigid_2d",
           "align_pose", "PoseAlignment", "BREAST_MU_PER_M", "PHANTOM_MU_PER_M", "attenuation_from_tissues",
           "beer_lambert", "effective_mu", "for_presentation"]
