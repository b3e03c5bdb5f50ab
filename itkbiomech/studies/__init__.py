"""Digital phantoms and study inputs (textures, synthetic image pairs)."""

from .texture import textured_image

__all__ = ["textured_image"]
