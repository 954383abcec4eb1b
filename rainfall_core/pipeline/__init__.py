"""From a session (bags + disdrometer + manifest) to the regression problem file, stage by stage.

A dataset (:class:`rainfall_core.dataset.DatasetConfig`: recordings, crop box, noise settings,
point gate, per-frame features, window duration and step) runs through these stages, one module
each, each importing only those before it (``tests/test_layering.py``):

* :mod:`~rainfall_core.pipeline.sources`: the topic a dataset reads, a bag's identity;
* :mod:`~rainfall_core.pipeline.table_cache`: the disk cache of frame tables and background
  models, and its keys;
* :mod:`~rainfall_core.pipeline.chunks`: the work plan: time chunks, worker counts, progress totals;
* :mod:`~rainfall_core.pipeline.ground_truth`: a recording's disdrometer readings and kept ranges;
* :mod:`~rainfall_core.pipeline.noise_extraction`: a cropped frame -> its rain-noise points
  (noise mode, then the point gate);
* :mod:`~rainfall_core.pipeline.frame_reader`: the frames' noise points, streamed or by index
  (the viewers);
* :mod:`~rainfall_core.pipeline.featurize`: per-frame features of a time chunk of a recording;
* :mod:`~rainfall_core.pipeline.feature_build`: the features of the recordings, cached, on
  processes or a Dask cluster;
* :mod:`~rainfall_core.pipeline.frame_tables`: features + ground truth at the frame times
  (:class:`FrameTable`);
* :mod:`~rainfall_core.pipeline.windows`: mean/std over J frames (:func:`table_windows`);
* :mod:`~rainfall_core.pipeline.empty_features`: the warning when no frame kept a noise point;
* :mod:`~rainfall_core.pipeline.problem_file`: the training and validation windows as a
  :class:`~rainfall_core.problem.RegressionProblem` (:func:`build_problem`).

Flow per recording: decode each PointCloud2 of the noise (or raw) topic, cropping while decoding
-> rain-noise extraction -> per-frame features (each frame once) -> frame table, cached on disk
-> ground truth at the frame times -> windows (mean/std over J frames) split into training and
validation windows. A problem file uses only the frames inside the ground truth's kept ranges
(:func:`kept_ranges`): :func:`build_problem` reads the others but neither decodes nor
featurizes them; a whole-recording table (:func:`frame_table`, the inspector's) has every frame.

This package re-exports the public functions and types of its stages, listed in ``__all__``.
"""

from rainfall_core.pipeline.chunks import chunk_bounds
from rainfall_core.pipeline.empty_features import ALL_ZERO_FEATURES, empty_features_warning
from rainfall_core.pipeline.feature_build import problem_frame_features
from rainfall_core.pipeline.featurize import compute_frame_features, featurize_chunk
from rainfall_core.pipeline.frame_reader import (
    NoiseReader,
    frame_times_ns,
    iter_noise_frames,
    noise_frame,
    noise_frames,
    noise_reader,
)
from rainfall_core.pipeline.frame_tables import SPLIT_TRAIN, SPLIT_VAL, FrameTable, frame_table
from rainfall_core.pipeline.ground_truth import ground_truth_for, kept_ranges
from rainfall_core.pipeline.noise_extraction import occupancy_chunk
from rainfall_core.pipeline.problem_file import build_problem
from rainfall_core.pipeline.windows import table_windows

__all__ = [
    "ALL_ZERO_FEATURES", "FrameTable", "NoiseReader", "SPLIT_TRAIN", "SPLIT_VAL", "build_problem", "chunk_bounds",
    "compute_frame_features", "empty_features_warning", "featurize_chunk", "frame_table", "frame_times_ns",
    "ground_truth_for", "iter_noise_frames", "kept_ranges", "noise_frame", "noise_frames", "noise_reader",
    "occupancy_chunk", "problem_frame_features", "table_windows",
]
