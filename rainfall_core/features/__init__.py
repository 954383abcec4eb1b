"""Per-frame features (count, intensity, range, normalized EMST length, extras) and windowed statistics."""

from rainfall_core.cachefile import cache_root
from rainfall_core.features.frame import FEATURES, FRAME_FEATURES, check_feature_names, frame_features
from rainfall_core.features.mst import emst_edges, emst_length
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.features.windows import Windows, compute_windows, window_feature_names, window_features

__all__ = ["FEATURES", "FRAME_FEATURES", "check_feature_names", "frame_features", "emst_edges", "emst_length",
           "MstNormalizer", "cache_root", "Windows", "compute_windows", "window_feature_names", "window_features"]
