"""Write bags with rosbags: ROS 2 MCAP, ROS 2 sqlite3 or ROS 1 ``.bag``.

Used by the simulator (its sessions) and by the tests (bags of known content). Messages are
serialized and handed to the rosbags writer one at a time, which flushes ~1 MiB chunks, so memory
stays bounded however long the recording.

The bag appears at ``path`` only when the writer is closed without an error: it is written inside a
hidden temporary folder beside ``path`` and moved into place at the end (a ROS 2 bag folder keeps
its own name, so the folder that holds it is the temporary one). A failure leaves nothing behind;
the temporary folder carries the writer's process id (:func:`rainfall_core.fileio.partial_directory`),
so what a killed writer leaves is removed by the next write to the same ``path``.

An MCAP bag carries the CRC-32s the format provides for (each chunk's, the data section's, the
summary's; :mod:`rainfall_core.io.mcapcrc`), so that a reader notices damaged bytes instead of
decoding them into wrong points.

A writer opened with ``durable=True`` (MCAP only: a live recording) survives a failed write (a
full disk): the messages up to the last chunk on disk are kept, the write error is raised as a
:class:`BagWriteError`, and :meth:`BagWriter.salvage` then closes the bag at that point (after
retrying the chunk that failed once the caller has freed some space), so what was written before
the disk filled stays a valid bag.

Example::

    with BagWriter(out / "run1", fmt="mcap") as bag:
        bag.write_cloud("/lidar/points", cloud, stamp_ns=t_ns, frame_id="lidar")
        bag.write_odometry("/ego/odom", t_ns, pos=(1.0, 0.0, 0.0), quat_xyzw=(0, 0, 0, 1))
        bag.write_float("/disdrometer/rain_rate", t_ns, 12.5)
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
from collections import defaultdict
from collections.abc import Mapping, Sequence
from io import BytesIO
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from rainfall_core.errors import BagError
from rainfall_core.fileio import partial_directory
from rainfall_core.io.pointcloud2 import encode_pointcloud2, make_header
from rainfall_core.io.rostypes import ros1_typestore, ros2_typestore

FORMATS = ("mcap", "sqlite3", "ros1")


class BagWriteError(BagError):
    """Writing a message failed (``OSError``: disk full, I/O error); ``salvage()`` keeps the rest."""

MSG_POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
MSG_ODOMETRY = "nav_msgs/msg/Odometry"
MSG_TF = "tf2_msgs/msg/TFMessage"
MSG_FLOAT64 = "std_msgs/msg/Float64"


class BagWriter:
    """Context manager writing one bag.

    Args:
        path: the bag to create: a folder for ``mcap``/``sqlite3``, a file ending in ``.bag`` for
            ``ros1``. Must not exist.
        fmt: ``"mcap"`` (default), ``"sqlite3"`` or ``"ros1"``.

    Every ``write_*`` takes the stamp in integer nanoseconds since the unix epoch; it is used for
    both the header stamp and the bag (log) time. One topic holds one message type.
    """

    def __init__(self, path: str | os.PathLike[str], fmt: str = "mcap", *, durable: bool = False) -> None:
        if fmt not in FORMATS:
            raise BagError(f"{path}: unknown bag format '{fmt}' (choose one of {', '.join(FORMATS)})")
        self.path = Path(path)
        self.fmt = fmt
        if fmt == "ros1" and self.path.suffix != ".bag":
            raise BagError(f"{self.path}: a ROS 1 bag file name must end in .bag")
        if self.path.exists():
            raise BagError(f"{self.path}: exists already, not overwriting")
        self.typestore = ros1_typestore() if fmt == "ros1" else ros2_typestore()
        self._tmpdir: Path | None = None
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        if durable and fmt != "mcap":
            raise BagError(f"{self.path}: only an MCAP bag can be written durably (survive a failed write)")
        self.durable = durable
        self._mark: dict[str, Any] | None = None  # the state at the last chunk on disk (durable)
        self.failed: str | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def open(self) -> BagWriter:
        """Create the temporary bag and open the rosbags writer."""
        if self._writer is not None:
            raise BagError(f"{self.path}: writer already open")
        # Named after this process: if it is killed, the next write to ``path`` removes the leftover.
        self._tmpdir = partial_directory(self.path)
        target = self._tmpdir / self.path.name
        if self.fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = Writer1(target)
        else:
            from rosbags.rosbag2 import StoragePlugin

            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = _checksummed_writer2()(target, version=9, storage_plugin=plugin)
        self._writer.open()
        if self.durable:
            self._checkpoint_header()
        return self

    def _checkpoint_header(self) -> None:
        self._mark = None  # nothing but the file header on disk yet

    def close(self) -> None:
        """Finish the bag (indices, metadata) and move it to ``path``."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.close()
            if self.path.exists():
                raise BagError(f"{self.path}: appeared while writing, not overwriting")
            assert self._tmpdir is not None  # set with the writer in open()
            os.replace(self._tmpdir / self.path.name, self.path)
        finally:
            self._cleanup()

    def abort(self) -> None:
        """Drop everything written so far."""
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- messages --------------------------------------------------------------------------------
    def _connection(self, topic: str, msgtype: str) -> Any:
        if self._writer is None:
            raise BagError(f"{self.path}: writer is not open")
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._conns[topic] = conn
            self._types[topic] = msgtype
            self.counts[topic] = 0
        elif self._types[topic] != msgtype:
            raise BagError(f"{self.path}: topic {topic} holds {self._types[topic]}, cannot write {msgtype}")
        return conn

    def write_message(self, topic: str, msgtype: str, msg: Any, stamp_ns: int) -> None:
        """Serialize ``msg`` (a message object of this writer's typestore) and write it."""
        conn = self._connection(topic, msgtype)
        if self.fmt == "ros1":
            data = self.typestore.serialize_ros1(msg, msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, msgtype)
        if self.failed is not None:
            raise BagWriteError(f"{self.path}: a write failed before ({self.failed}); salvage() or abort()")
        if not self.durable:
            self._writer.write(conn, int(stamp_ns), data)
            self.counts[topic] += 1
            return
        storage = self._writer.storage
        chunks = len(storage.chunks)
        try:
            self._writer.write(conn, int(stamp_ns), data)
            self.counts[topic] += 1
            if len(storage.chunks) != chunks:  # a chunk went to disk: flush it, remember the state
                storage.bio.flush()
                self._checkpoint()
        except OSError as exc:
            self.counts[topic] += 1  # the message is in the pending chunk, which salvage() retries
            self.failed = exc.strerror or str(exc)
            raise BagWriteError(f"{self.path}: writing failed: {self.failed}") from exc

    def _checkpoint(self) -> None:
        """Remember the writer's state with no pending chunk: what salvage() rolls back to."""
        w, st = self._writer, self._writer.storage
        self._mark = {"offset": st.bio.tell(), "chunks": len(st.chunks), "channel_stats": dict(st.channel_stats),
                      "start": st.message_start_time, "end": st.message_end_time, "counts": dict(w.counts),
                      "min": w.min_timestamp, "max": w.max_timestamp, "topic_counts": dict(self.counts)}

    def _truncate_to_mark(self) -> None:
        st = self._writer.storage
        with contextlib.suppress(Exception):
            st.bio.close()  # its buffer may not flush: the bytes after the mark are cut off below
        offset = self._mark["offset"] if self._mark is not None else None
        f = open(st.path, "r+b")
        if offset is None:  # nothing on disk yet but the header: keep the header only
            f.seek(0)
            head = f.read(8 + 1 + 8)
            offset = 8 + 9 + int.from_bytes(head[9:17], "little") if len(head) == 17 else 0
        f.truncate(offset)
        f.seek(offset)
        st.bio = f

    def salvage(self) -> int:
        """After a :class:`BagWriteError`: finish the bag with what reached the disk, retrying the
        chunk that failed first (call it once some space is free). Returns the messages kept.

        Raises BagError when even the bag's summary cannot be written (the bag is then dropped).
        """
        if self._writer is None or self.failed is None:
            raise BagError(f"{self.path}: nothing to salvage")
        from rosbags.rosbag2.storage_mcap import PendingChunk

        w, st = self._writer, self._writer.storage
        self._truncate_to_mark()
        try:
            if st.chunk.bio.tell():
                st.close_chunk()
            st.bio.flush()
        except OSError:  # still no room: drop the chunk in progress, back to the last one on disk
            self._truncate_to_mark()
            m = self._mark
            if m is None:
                self.abort()
                raise BagError(f"{self.path}: no message reached the disk before the write failed") from None
            del st.chunks[m["chunks"]:]
            st.channel_stats.clear()
            st.channel_stats.update(m["channel_stats"])
            st.message_start_time, st.message_end_time = m["start"], m["end"]
            w.counts.clear()
            w.counts.update(m["counts"])
            w.min_timestamp, w.max_timestamp = m["min"], m["max"]
            self.counts = dict(m["topic_counts"])
            st.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        self.failed = None
        try:
            self.close()
        except OSError as exc:
            raise BagError(f"{self.path}: cannot finish the bag: {exc.strerror or exc}") from None
        return sum(self.counts.values())

    def write_cloud(self, topic: str, points: np.ndarray | Mapping[str, np.ndarray], stamp_ns: int,
                    frame_id: str = "lidar", **layout: Any) -> None:
        """Write a ``sensor_msgs/PointCloud2``; ``points`` as for :func:`encode_pointcloud2`.

        Extra keyword arguments (``big_endian``, ``point_step``, ``row_padding``, ``height``) set
        the byte layout, for tests of the decoder.
        """
        msg = encode_pointcloud2(points, stamp_ns=stamp_ns, frame_id=frame_id, typestore=self.typestore, **layout)
        self.write_message(topic, MSG_POINTCLOUD2, msg, stamp_ns)

    def write_odometry(self, topic: str, stamp_ns: int, pos: Sequence[float] | np.ndarray,
                       quat_xyzw: Sequence[float],
                       frame_id: str = "map", child_frame_id: str = "base_link", *,
                       linear_velocity: Sequence[float] = (0.0, 0.0, 0.0),
                       angular_velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Write a ``nav_msgs/Odometry``: pose of ``child_frame_id`` in ``frame_id`` (m, unit quaternion)."""
        t = self.typestore.types
        pose = t["geometry_msgs/msg/Pose"](position=_point(t, pos), orientation=_quat(t, quat_xyzw))
        twist = t["geometry_msgs/msg/Twist"](linear=_vec(t, linear_velocity), angular=_vec(t, angular_velocity))
        msg = t[MSG_ODOMETRY](
            header=make_header(self.typestore, stamp_ns, frame_id), child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))
        self.write_message(topic, MSG_ODOMETRY, msg, stamp_ns)

    def write_tf(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str, pos: Sequence[float],
                 quat_xyzw: Sequence[float]) -> None:
        """Write a ``tf2_msgs/TFMessage`` with one transform: ``child_frame_id`` in ``frame_id``."""
        self.write_transforms(topic, stamp_ns, [(frame_id, child_frame_id, pos, quat_xyzw)])

    def write_transforms(self, topic: str, stamp_ns: int,
                         transforms: Sequence[tuple[str, str, Sequence[float] | np.ndarray, Sequence[float]]]
                         ) -> None:
        """Write a ``tf2_msgs/TFMessage`` of several ``(frame_id, child_frame_id, pos, quat_xyzw)``."""
        t = self.typestore.types
        items = [t["geometry_msgs/msg/TransformStamped"](
            header=make_header(self.typestore, stamp_ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=_vec(t, pos), rotation=_quat(t, quat)))
            for parent, child, pos, quat in transforms]
        self.write_message(topic, MSG_TF, t[MSG_TF](transforms=items), stamp_ns)

    def write_float(self, topic: str, stamp_ns: int, value: float) -> None:
        """Write a ``std_msgs/Float64`` (e.g. a disdrometer rain rate in mm/h)."""
        self.write_message(topic, MSG_FLOAT64, self.typestore.types[MSG_FLOAT64](data=float(value)), stamp_ns)


@functools.cache
def _checksummed_writer2() -> type:
    """rosbags' ROS 2 bag writer whose MCAP storage fills in the CRCs (:mod:`rainfall_core.io.mcapcrc`)."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    from rainfall_core.io.mcapcrc import ChecksummedMcapWriter

    class ChecksummedWriter2(Writer2):
        STORAGE_PLUGINS = {**Writer2.STORAGE_PLUGINS, StoragePlugin.MCAP: ChecksummedMcapWriter}

    return ChecksummedWriter2


def _vec(t: Mapping[str, Any], v: Sequence[float] | np.ndarray) -> Any:
    x, y, z = (float(a) for a in v)
    return t["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def _point(t: Mapping[str, Any], v: Sequence[float] | np.ndarray) -> Any:
    x, y, z = (float(a) for a in v)
    return t["geometry_msgs/msg/Point"](x=x, y=y, z=z)


def _quat(t: Mapping[str, Any], q: Sequence[float]) -> Any:
    x, y, z, w = (float(a) for a in q)
    return t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)
