"""Preprocessing of lidar frames and ground truth: crop box, rain-noise extraction, disdrometer filtering."""

from rainfall_core.preprocess.crop import CropBox, crop
from rainfall_core.preprocess.ground_truth import GroundTruth, KeptPiece, filter_ground_truth
from rainfall_core.preprocess.noise import (
                                            NOISE_MODES,
                                            BackgroundModel,
                                            MapFilter,
                                            NoiseSettings,
                                            VoxelGrid,
                                            extract_label,
                                            load_map_cloud,
)

__all__ = ["CropBox", "crop", "GroundTruth", "KeptPiece", "filter_ground_truth", "NOISE_MODES", "BackgroundModel",
           "MapFilter", "NoiseSettings", "VoxelGrid", "extract_label", "load_map_cloud"]
