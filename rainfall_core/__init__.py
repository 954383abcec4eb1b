"""lidar-rainfall core library: rainfall rate with a calibrated uncertainty from lidar rain noise.

The library has no web or GUI imports. Subpackages:

- ``rainfall_core.io``: rosbags, PointCloud2 decoding, disdrometer logs, session manifests.
- ``rainfall_core.preprocess``: crop box, rain-noise extraction, ground-truth filtering.
- ``rainfall_core.features``: per-frame features (count, intensity, range, normalized MST), windows.
- ``rainfall_core.model``: polynomial basis, VB linear/logistic regression, mixture-of-experts tree.
- ``rainfall_core.settings``: the one home of every user-facing setting (default, bounds, TOML).
- ``rainfall_core.pipeline``: session -> frame tables -> regression problem (``build_problem``),
  one module per stage.
- ``rainfall_core.timeline``: a recording's windows and posterior, as the inspector shows them.
- ``rainfall_core.evaluation``: RMSE, uncertainty filter curves, calibration, PIT coverage; the
  experiments' JSON schema.
- ``rainfall_core.simulation``: the rain facility simulator.
- ``rainfall_core.experiments``: the paper's parameter studies.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]  # the subpackages are the library's faces; nothing is imported here
