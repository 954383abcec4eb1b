"""The rosbags typestores this project uses (built once per process).

ROS 2 bags (MCAP, sqlite3) are written with the Humble message definitions, ROS 1 bags with
Noetic's. Reading uses the definitions embedded in the bag and falls back to these.
"""

from __future__ import annotations

import functools
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

# Noetic's store in rosbags lacks tf2_msgs; its definition is one line (md5 matches ROS 1's).
_TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


@functools.cache
def ros2_typestore() -> Any:
    """The ROS 2 Humble typestore."""
    return get_typestore(Stores.ROS2_HUMBLE)


@functools.cache
def ros1_typestore() -> Any:
    """The ROS 1 Noetic typestore (with ``tf2_msgs/msg/TFMessage`` added)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in store.types:
        store.register(get_types_from_msg(_TF_MESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    return store
