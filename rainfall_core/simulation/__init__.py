"""The built-in rain facility simulator.

Physically grounded rain noise for the Velodyne VLS-128 and VLP-32C in an indoor rain hall or on
an outdoor road, written as real rosbags with a disdrometer log and a session manifest::

    from rainfall_core.simulation import load_preset, simulate_session
    preset = load_preset("sample_configs/sim_demo.toml")
    session = simulate_session(preset, "out/demo-session", seed=1)

Modules: ``sensors`` (beam tables and optics), ``scene`` (primitives, ray casting),
``rain`` (drop size distributions, extinction, detectable-drop sampling), ``returns`` (strongest /
last / dual), ``frame`` (one frame), ``schedule`` (rate segments, transitions, fluctuation),
``trajectory`` (parked or figure-of-eight), ``disdrometer``, ``preset`` (TOML), ``session``
(the whole session on disk).
"""

from rainfall_core.simulation.frame import POINT_DTYPE, FrameOutput, FrameSimulator, RainOptions, RawCloudOptions
from rainfall_core.simulation.preset import SimPreset, load_preset, parse_rates
from rainfall_core.simulation.sensors import SENSOR_NAMES, SensorModel, load_sensor
from rainfall_core.simulation.session import (
                                              TOPIC_DISDROMETER,
                                              TOPIC_NOISE,
                                              TOPIC_ODOM,
                                              TOPIC_RAW,
                                              TOPIC_TF,
                                              estimate_bytes,
                                              plan_session,
                                              simulate_session,
)

__all__ = ["POINT_DTYPE", "FrameOutput", "FrameSimulator", "RainOptions", "RawCloudOptions", "SimPreset",
           "load_preset", "parse_rates", "SENSOR_NAMES", "SensorModel", "load_sensor", "TOPIC_DISDROMETER",
           "TOPIC_NOISE", "TOPIC_ODOM", "TOPIC_RAW", "TOPIC_TF", "estimate_bytes", "plan_session",
           "simulate_session"]
