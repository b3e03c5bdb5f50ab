"""Error measures: block-matching error field, similarity, landmark measures, statistics."""

from .blockmatching import BlockMatchingMetric, BlockMatchingSettings, ErrorField, block_matching
from .landmarks import centroid_distance, dice, landmark_measures, surface_distance
from .similarity import ncc, ncc2, nmi, ssd
from .statistics import compare_models, describe, format_comparison

__all__ = ["BlockMatchingMetric", "BlockMatchingSettings", "ErrorField", "block_matching", "ncc", "ncc2",
           "nmi", "ssd", "compare_models", "describe", "format_comparison", "centroid_distance", "dice",
           "landmark_measures", "surface_distance"]
