"""Measured mammograms: the MRI-to-mammogram X-ray chain on a real case, and its diagnosis.

Layers: :mod:`.data` (the case: image, maps, mesh, key points), :mod:`.chain`
(placement, pseudo X-ray, comparison measures), :mod:`.diagnosis` (candidate
X-ray effects fitted and ranked, the gain on held-out pixels), :mod:`.twin`
(a synthetic case whose "measured" image comes from the voxel ray caster),
:mod:`.report`.
"""

from .data import MammogramCase, read_digibreast

__all__ = ["MammogramCase", "read_digibreast"]
