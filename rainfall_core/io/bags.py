"""Reading bags with rosbags: ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 or MCAP).

A bag path is a ROS 1 file ending in ``.bag``, a ROS 2 bag folder (holding ``metadata.yaml``), or
the ``.db3``/``.mcap`` file inside such a folder. Message definitions come from the bag itself,
with the ROS 2 Humble / ROS 1 Noetic definitions as fallback.

Every failure is a :class:`~rainfall_core.errors.BagError` naming the bag, and the topic and
message where it happened: a missing, truncated or corrupt bag, an unknown topic (the message
lists the topics the bag has), a topic of the wrong type, a message that does not decode.

A Velodyne pcap file (``.pcap``) reads as a bag with one cloud topic (any name): the cloud
functions below hand it to ``rainfall_core.io.pcap_index``, or to ``rainfall_core.io.ouster_pcap``
when the capture's Ouster metadata JSON is beside it (``NAME.json``). ``Frame`` and ``ReadLoss``
(``io.frame``) are re-exported here.
"""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import BagError, DataError, RainfallError
from rainfall_core.io import pcap, pcap_index
from rainfall_core.io.frame import Frame, ReadLoss
from rainfall_core.io.mcapcrc import check_summary_crc
from rainfall_core.io.pointcloud2 import Bounds, decode_pointcloud2, field_layout, stamp_to_ns
from rainfall_core.io.poses import PoseTrack
from rainfall_core.io.rostypes import ros1_typestore, ros2_typestore

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
NUMERIC_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32", "std_msgs/msg/Int32", "std_msgs/msg/UInt32",
                 "std_msgs/msg/Int16", "std_msgs/msg/UInt16", "std_msgs/msg/Int64", "std_msgs/msg/UInt64")
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped", "tf2_msgs/msg/TFMessage")


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str
    count: int
    cloud_layout: dict[str, Any] | None = None  # fields, point_step, size of the first cloud


@dataclass(frozen=True)
class BagInfo:
    path: Path
    storage: str  # ros1 | sqlite3 | mcap
    start_s: float
    end_s: float
    message_count: int
    topics: tuple[TopicInfo, ...] = field(default_factory=tuple)
    #: The bag's CRCs and their check (:func:`verify_bag`), e.g. "CRC-32 verified: 12 of 12 chunks, ...".
    checksums: str = "none (not an MCAP bag)"

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def topic(self, name: str) -> TopicInfo:
        for t in self.topics:
            if t.name == name:
                return t
        raise BagError(f"{self.path}: no topic {name} (topics: {_topic_list(self.topics)})")


def _topic_list(topics: Any) -> str:
    items = [(t.name, t.msgtype) for t in topics] if not isinstance(topics, dict) else \
        [(k, v.msgtype) for k, v in topics.items()]
    return ", ".join(f"{n} [{t}]" for n, t in sorted(items)) or "none"


def _resolve(path: str | Path) -> tuple[Path, str]:
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: bag not found")
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        p = p.parent
    if p.is_file():
        if p.suffix != ".bag":
            raise BagError(f"{p}: not a bag (a ROS 1 file ends in .bag; a ROS 2 bag is a folder with metadata.yaml; "
                           "a Velodyne capture ends in .pcap)")
        return p, "ros1"
    if not (p / "metadata.yaml").is_file():
        raise BagError(f"{p}: not a ROS 2 bag folder (no metadata.yaml)")
    storage = "mcap" if any(p.glob("*.mcap")) else "sqlite3"
    return p, storage


@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """An open ``rosbags.highlevel.AnyReader`` of ``path``; read errors become :class:`BagError`."""
    from rosbags.highlevel import AnyReader

    p, storage = _resolve(path)
    default = ros1_typestore() if storage == "ros1" else ros2_typestore()
    try:
        reader = AnyReader([p], default_typestore=default)
        reader.open()
    except RainfallError:
        raise
    except Exception as exc:  # rosbags raises its own types, struct/yaml/sqlite errors on corrupt files
        raise BagError(f"{p}: cannot read bag: {_reason(exc)}") from None
    try:
        for st in _mcap_storages(reader):  # the index the chunks are found by: checked when it has a CRC
            check_summary_crc(st.path, st.bio)
    except BaseException:
        with contextlib.suppress(Exception):
            reader.close()
        raise
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _reason(exc: BaseException) -> str:
    """One line saying why ``exc`` happened (a YAML parser's multi-line report as its problem and place)."""
    cause: BaseException | None = exc
    for _ in range(5):  # rosbags wraps the parser's error (AnyReaderError <- ReaderError <- ParserError)
        if cause is None or getattr(cause, "problem_mark", None) is not None:
            break
        cause = cause.__cause__ or cause.__context__
    mark, problem = getattr(cause, "problem_mark", None), getattr(cause, "problem", None)
    if mark is not None and problem:
        text = f"{str(exc).splitlines()[0].split(': ')[0]}: {problem} at line {mark.line + 1}, column {mark.column + 1}"
    else:
        text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 300 else text[:300] + "..."


def _mcap_storages(reader: Any) -> list[Any]:
    """The open rosbags MCAP storages of an AnyReader (none for ROS 1 and sqlite3 bags)."""
    from rosbags.rosbag2.storage_mcap import McapReader

    out = []
    for r in getattr(reader, "readers", []):
        storage = getattr(r, "storage", None)
        for st in (getattr(storage, "storages", None) or [storage]) if storage is not None else []:
            if isinstance(st, McapReader) and st.bio is not None:
                out.append(st)
    return out


def _connections(reader: Any, path: Path, topic: str, expected: tuple[str, ...]) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise BagError(f"{path}: no topic {topic} (topics: {_topic_list(reader.topics)})")
    types = sorted({c.msgtype for c in conns})
    bad = [t for t in types if t not in expected]
    if bad:
        raise BagError(f"{path}: topic {topic} is {', '.join(bad)}, expected {' or '.join(expected)}")
    return conns


#: MCAP record opcode of a message index (the per-chunk list of (log time, offset) per channel).
_MCAP_MESSAGE_INDEX = 0x07


@dataclass(frozen=True)
class _TopicIndex:
    """What an MCAP bag's message indexes list for one topic: ``times`` (n,) int64 log times (ns),
    sorted, and ``chunk`` (n,) the number (0-based, in the bag's chunk order) of the chunk holding
    each message; ``chunks`` the rosbags ChunkInfo of every chunk of the bag."""

    times: np.ndarray
    chunk: np.ndarray
    chunks: tuple[Any, ...]
    storages: tuple[Any, ...]  # the rosbags McapReader holding each chunk

    def range(self, start_ns: int | None, stop_ns: int | None) -> _TopicIndex:
        lo = 0 if start_ns is None else int(np.searchsorted(self.times, start_ns, "left"))
        hi = len(self.times) if stop_ns is None else int(np.searchsorted(self.times, stop_ns, "left"))
        return _TopicIndex(self.times[lo:hi], self.chunk[lo:hi], self.chunks, self.storages)

    def failing_chunk(self, j: int) -> int:
        """The damaged chunk a read failed on, the first message not read being message ``j``: the
        first chunk from ``j``'s on that does not read (its CRC, its records). Chunks holding
        messages of the same bag time can be opened before the last of them was delivered, so
        ``j``'s own chunk is not always the one."""
        from rosbags.rosbag2.storage_mcap import msgsrc

        candidates = list(dict.fromkeys(int(k) for k in self.chunk[j:j + 64]))[:4]
        for k in candidates:
            try:
                for _ in msgsrc(self.chunks[k], {}, 0, 2**63 - 1, self.storages[k].bio):
                    pass
            except Exception:  # noqa: BLE001 - any failure to read the chunk is what we look for
                return k
        return candidates[0]


def _index_times(reader: Any, path: Path, topic: str, start_ns: int | None = None,
                 stop_ns: int | None = None) -> _TopicIndex | None:
    """The messages of ``topic`` according to the bag's index, read apart from the message data,
    or None when the storage has no such index. Only the chunks overlapping ``[start_ns,
    stop_ns)`` are looked at (a random access reads one).

    Only MCAP needs it: a bag whose chunks carry no checksum (rosbags writes none; BagWriter does)
    can have a corrupted record length inside a chunk make the reader skip the rest of the chunk
    without an error. The message index records after each chunk still list every message, so a
    comparison of what was read with them finds the loss, and they tell which chunk a message is
    in. (ROS 1 and sqlite3 readers are driven by their index: a damaged message raises instead
    of vanishing.)
    """
    storages = [r for r in getattr(reader, "readers", []) if getattr(r, "storage", None) is not None]
    if len(storages) != len(getattr(reader, "readers", [])):
        return None  # a ROS 1 reader
    times: list[np.ndarray] = []
    chunk_no: list[np.ndarray] = []
    chunks: list[Any] = []
    owners: list[Any] = []
    mcap = _mcap_storages(reader)
    if not mcap or any(not st.chunks for st in mcap):
        return None
    n_storages = sum(len(getattr(r.storage, "storages", None) or [r.storage]) for r in storages)
    if len(mcap) != n_storages:
        return None  # sqlite3 storages
    for st in mcap:
        ids = {cid for cid, ch in st.channels.items() if ch.topic == topic}
        for chunk in st.chunks:
            k = len(chunks)
            chunks.append(chunk)
            owners.append(st)
            if (start_ns is not None and chunk.message_end_time < start_ns) or \
                    (stop_ns is not None and chunk.message_start_time >= stop_ns):
                continue
            for cid in ids & set(chunk.message_index_offsets):
                st.bio.seek(chunk.message_index_offsets[cid])
                head = st.bio.read(9 + 6)
                if len(head) != 15 or head[0] != _MCAP_MESSAGE_INDEX:
                    raise BagError(f"{path}: topic {topic}: the message index of chunk {k + 1} (byte "
                                   f"{chunk.chunk_start_offset}) is corrupt")
                (n_bytes,) = struct.unpack_from("<I", head, 11)
                if n_bytes % 16 or n_bytes > 16 * (chunk.uncompressed_size // 31 + 1):
                    raise BagError(f"{path}: topic {topic}: the message index of chunk {k + 1} (byte "
                                   f"{chunk.chunk_start_offset}) is corrupt")
                body = st.bio.read(n_bytes)
                if len(body) != n_bytes:
                    raise BagError(f"{path}: topic {topic}: the message index of chunk {k + 1} (byte "
                                   f"{chunk.chunk_start_offset}) is truncated")
                t = np.frombuffer(body, dtype="<u8").reshape(-1, 2)[:, 0].astype(np.int64)
                times.append(t)
                chunk_no.append(np.full(len(t), k, np.int64))
    if not times:
        return _TopicIndex(np.zeros(0, np.int64), np.zeros(0, np.int64), tuple(chunks), tuple(owners))
    all_t = np.concatenate(times)
    order = np.argsort(all_t, kind="stable")
    return _TopicIndex(all_t[order], np.concatenate(chunk_no)[order], tuple(chunks), tuple(owners))


def _chunk_note(index: _TopicIndex, k: int) -> str:
    """``chunk 5 of 12 (byte 4,194,345)``: where chunk ``k`` of the index is."""
    return f"chunk {k + 1} of {len(index.chunks)} (byte {index.chunks[k].chunk_start_offset})"


def _drop_chunk(reader: Any, chunk: Any) -> None:
    """Leave ``chunk`` out of the rest of a read: the reader does not open it again."""
    for st in _mcap_storages(reader):
        if chunk in st.chunks:
            st.chunks.remove(chunk)


def _messages(reader: Any, path: Path, topic: str, conns: list[Any], start_ns: int | None = None,
              stop_ns: int | None = None, *, loss: ReadLoss | None = None) -> Iterator[tuple[int, int, Any]]:
    """(index, bag time ns, decoded message) of ``topic``; failures name the message.

    Messages the bag's index lists but that cannot be read (a corrupt chunk, one that fails its
    CRC) raise a :class:`BagError` naming the bag, topic, chunk and the messages lost; with
    ``loss`` given the read goes on past them instead (leaving the damaged chunk out, resuming at
    the next message the index lists) and counts them there.
    """
    index = _index_times(reader, path, topic, start_ns, stop_ns)
    if index is not None:
        index = index.range(start_ns, stop_ns)
    expected = index.times if index is not None else None
    full = start_ns is None and stop_ns is None
    total = len(expected) if expected is not None else (sum(int(c.msgcount) for c in conns) if full else None)
    # Messages of a damaged chunk left out of the read (counted as lost already).
    gone = np.zeros(len(expected), bool) if expected is not None else None
    j = 0  # next expected message (index into ``expected``)
    i = -1  # index of the last message yielded
    seen = 0  # records the reader delivered (decodable or not)
    run: list[Any] = []  # a run of consecutive lost messages: [first bag ns, count, reason]
    # message numbers count from the start of the range read (a worker's time chunk)
    since = "" if start_ns is None else f" after bag time {start_ns / 1e9:.3f} s"

    def lose(count: int, first_ns: int, why: str) -> None:
        if loss is None:
            at = f" (bag time {first_ns / 1e9:.3f} s)" if first_ns else ""
            raise BagError(f"{path}: topic {topic}: message #{i + 1}{since}{at} and after cannot be read, "
                           f"the bag is corrupt there ({why}); "
                           "rainfall features --allow-partial reads on past it")
        if run:
            run[1] += count
        else:
            run.extend([first_ns, count, why])

    def flush() -> None:
        if run and loss is not None:
            at = f" from bag time {run[0] / 1e9:.3f} s" if run[0] else ""
            loss.add(run[1], f"{path}: topic {topic}: {run[1]} message(s){at} (after message #{i}{since}) "
                             f"unreadable: {run[2]}")
        run.clear()

    resume = start_ns
    while True:
        try:
            for conn, t_ns, raw in reader.messages(connections=conns, start=resume, stop=stop_ns):
                t_ns = int(t_ns)
                seen += 1
                if expected is not None and gone is not None:
                    k = j
                    while k < len(expected) and expected[k] < t_ns:
                        k += 1
                    missing = np.flatnonzero(~gone[j:k])
                    if len(missing):
                        lose(len(missing), int(expected[j + missing[0]]), "listed in the index, missing from the data")
                    while k < len(expected) and expected[k] == t_ns and gone[k]:
                        k += 1
                    j = k + 1 if k < len(expected) and expected[k] == t_ns else k
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:
                    why = f"does not decode: {_reason(exc)}"
                    if loss is None:
                        raise BagError(f"{path}: topic {topic} message #{i + 1} (bag time {t_ns / 1e9:.3f} s) "
                                       f"{why}") from None
                    lose(1, t_ns, why)
                    continue
                flush()
                i += 1
                yield i, t_ns, msg
            break
        except RainfallError:
            raise
        except (Exception, struct.error) as exc:
            members = np.zeros(0, np.int64)
            if index is not None and expected is not None and gone is not None and j < len(expected):
                # A damaged chunk fails as a whole: its messages of this topic not read yet are
                # lost, and the read goes on without that chunk (from the first message not read).
                k = index.failing_chunk(j)
                members = j + np.flatnonzero((index.chunk[j:] == k) & ~gone[j:])
            if not len(members):
                if loss is None:
                    at = f" (bag time {int(expected[j]) / 1e9:.3f} s)" if expected is not None and j < len(expected) \
                        else ""
                    raise BagError(f"{path}: topic {topic}: bag is truncated or corrupt at message "
                                   f"#{i + 1}{since}{at}: "
                                   f"{_reason(exc)}; rainfall features --allow-partial reads on past it") from None
                # Nothing to resume from: the rest of the range is lost.
                lose(max(total - seen, 0) if total is not None else 0, 0, _reason(exc))
                flush()
                return
            assert index is not None and expected is not None and gone is not None  # members found above
            checksum = "checksum" in str(exc).lower()
            where = f"{_chunk_note(index, k)} " + ("fails its CRC-32 check" if checksum else
                                                   f"is corrupt ({_reason(exc)})")
            first, last = int(members[0]), int(members[-1])
            if loss is None:
                numbers = f"message #{first}" if first == last else f"{len(members)} messages, #{first}..#{last}"
                raise BagError(f"{path}: topic {topic}: {where}: {numbers}{since} (bag time "
                               f"{expected[first] / 1e9:.3f}..{expected[last] / 1e9:.3f} s) cannot be read; "
                               "rainfall features --allow-partial reads on past it") from None
            gone[members] = True
            lose(len(members), int(expected[first]), where)
            _drop_chunk(reader, index.chunks[k])
            while j < len(expected) and gone[j]:
                j += 1
            if j >= len(expected):
                break
            resume = int(expected[j])
    if expected is not None and gone is not None and j < len(expected) and (~gone[j:]).any():
        rest = j + np.flatnonzero(~gone[j:])
        lose(len(rest), int(expected[rest[0]]), "listed in the index, missing from the data")
    elif expected is None and total is not None and seen < total:
        lose(total - seen, 0, f"the bag's index lists {total} messages, {seen} were read")
    flush()


def inspect_bag(path: str | Path, *, loss: ReadLoss | None = None) -> BagInfo:
    """Topics (type, message count), time range and the PointCloud2 layout of each cloud topic.

    A damaged pcap capture raises :class:`BagError` unless ``loss`` is given (it then receives
    what is damaged)."""
    if _pcap(path):
        index = _capture(path).checked_index(path, loss=loss)
        times, fmt = index.times_ns, index.fmt
        start, end = (times[0] / 1e9, times[-1] / 1e9) if len(times) else (0.0, 0.0)
        return BagInfo(path=Path(path), storage=f"pcap ({fmt.model})", start_s=start, end_s=end,
                       message_count=len(times), topics=(TopicInfo(pcap.PCAP_TOPIC, POINTCLOUD2, len(times)),))
    p, storage = _resolve(path)
    with open_bag(p) as reader:
        topics = []
        for name, info in sorted(reader.topics.items()):
            layout = None
            if info.msgtype == POINTCLOUD2 and info.msgcount:
                for _, _t_ns, msg in _messages(reader, p, name, list(info.connections)):
                    layout = {"fields": field_layout(msg), "point_step": int(msg.point_step),
                              "row_step": int(msg.row_step), "height": int(msg.height), "width": int(msg.width),
                              "is_bigendian": bool(msg.is_bigendian), "frame_id": str(msg.header.frame_id)}
                    break
            topics.append(TopicInfo(name=name, msgtype=str(info.msgtype), count=int(info.msgcount),
                                    cloud_layout=layout))
        count = int(reader.message_count)
        start = reader.start_time / 1e9 if count else 0.0
        end = reader.end_time / 1e9 if count else 0.0
    return BagInfo(path=p, storage=storage, start_s=start, end_s=end, message_count=count, topics=tuple(topics),
                   checksums=verify_bag(p) or BagInfo.checksums)


#: Bags whose CRCs passed in this process: file identity -> what :func:`verify_bag` found.
_VERIFIED: dict[tuple, str] = {}


def verify_bag(path: str | Path, *, topics: Collection[str] | None = None) -> str | None:
    """Check every CRC of the MCAP file(s) of the bag ``path`` (:func:`rainfall_core.io.mcapcrc.verify_mcap`:
    one pass over the file) and describe them; None for a bag of another storage.

    A bag passes once per process and file version (path, size, modification time); a damaged one
    raises :class:`BagError` naming the chunk and the messages of each of ``topics`` (default:
    every topic) in it, every time.
    """
    from rainfall_core.io.mcapcrc import verify_mcap

    if _pcap(path):
        return None
    p, storage = _resolve(path)
    if storage != "mcap":
        return None
    files = sorted(p.glob("*.mcap"))
    found = []
    for f in files:
        st = f.stat()
        key = (str(f.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
        if key not in _VERIFIED:
            _VERIFIED[key] = verify_mcap(f, topics=topics).describe()
        found.append(_VERIFIED[key] if len(files) == 1 else f"{f.name}: {_VERIFIED[key]}")
    return "; ".join(found) or None


def _pcap(path: str | Path) -> bool:
    return pcap.is_pcap(path)


def _capture(path: str | Path):
    """The reader of a capture: ``io.ouster_pcap`` when its Ouster metadata JSON is beside it,
    else the Velodyne one (``io.pcap_index``)."""
    from rainfall_core.io import ouster_pcap

    if not Path(path).is_file():
        raise BagError(f"{path}: capture not found")
    return ouster_pcap if ouster_pcap.is_ouster_capture(path) else pcap_index


def _ns(t_s: float | None) -> int | None:
    return None if t_s is None else int(round(t_s * 1e9))


def iter_clouds(path: str | Path, topic: str, start_s: float | None = None, stop_s: float | None = None, *,
                bounds: Bounds | None = None, label_field: str = "label",
                select: Callable[[float], bool] | None = None, loss: ReadLoss | None = None) -> Iterator[Frame]:
    """Decode the PointCloud2 messages of ``topic`` in bag-time order.

    Args:
        path: the bag.
        topic: a ``sensor_msgs/PointCloud2`` topic.
        start_s, stop_s: only messages with bag time in ``[start_s, stop_s)`` (unix s). Adjacent
            ranges that share a bound cover every message exactly once.
        bounds: crop while decoding (see :func:`decode_pointcloud2`).
        label_field: name of the per-point class field.
        select: called with each frame's ``t_s``; where it returns False the points are not
            decoded and the frame is yielded with ``points=None`` (time, index and message size
            are still there).
        loss: None (default): a message that cannot be read raises :class:`BagError` naming the
            bag, topic and position. Given: such messages are skipped and counted in it.

    Yields:
        :class:`Frame` with ``t_s`` from ``header.stamp`` (the bag time if the stamp is zero) and
        the decoded points (non-finite points dropped).
    """
    if _pcap(path):
        yield from _capture(path).iter_pcap_frames(path, start_s, stop_s, bounds=bounds, select=select, loss=loss)
        return
    p, _ = _resolve(path)
    with open_bag(p) as reader:
        conns = _connections(reader, p, topic, (POINTCLOUD2,))
        for i, t_ns, msg in _messages(reader, p, topic, conns, _ns(start_s), _ns(stop_s), loss=loss):
            stamp = stamp_to_ns(msg.header.stamp)
            t_s = (stamp if stamp > 0 else t_ns) / 1e9
            size = int(msg.height) * int(msg.width)
            if select is not None and not select(t_s):
                yield Frame(t_s=t_s, points=None, index=i, bag_time_ns=t_ns, message_points=size)  # type: ignore[arg-type]
                continue
            where = f"{p} topic {topic} message #{i}"
            try:
                points = decode_pointcloud2(msg, where=where, bounds=bounds, label_field=label_field)
            except RainfallError as exc:
                if loss is None:
                    raise
                loss.add(1, str(exc))  # a damaged cloud in a tolerant read: skipped, counted
                continue
            yield Frame(t_s=t_s, points=points, index=i, bag_time_ns=t_ns, message_points=size)


def bag_time_span_s(path: str | Path) -> tuple[float, float]:
    """(first, last) bag time of any message (unix s), from the bag's index; (0, 0) if empty."""
    if _pcap(path):
        t = _capture(path).pcap_frame_times_ns(path)
        return (t[0] / 1e9, t[-1] / 1e9) if len(t) else (0.0, 0.0)
    p, _ = _resolve(path)
    with open_bag(p) as reader:
        if not reader.message_count:
            return 0.0, 0.0
        return reader.start_time / 1e9, reader.end_time / 1e9


def topic_message_count(path: str | Path, topic: str) -> int:
    """Number of messages of ``topic`` (0 if the bag does not have it), from the bag's index."""
    if _pcap(path):
        return len(_capture(path).pcap_frame_times_ns(path))
    with open_bag(path) as reader:
        info = reader.topics.get(topic)
        return int(info.msgcount) if info is not None else 0


def cloud_times(path: str | Path, topic: str) -> np.ndarray:
    """(F,) int64 bag times (ns) of the messages of a PointCloud2 topic, in order (no decoding)."""
    if _pcap(path):
        return _capture(path).pcap_frame_times_ns(path)
    p, _ = _resolve(path)
    with open_bag(p) as reader:
        conns = _connections(reader, p, topic, (POINTCLOUD2,))
        index = _index_times(reader, p, topic)
        read: list[int] = []
        try:
            read.extend(int(t) for _, t, _ in reader.messages(connections=conns))
        except Exception as exc:
            if index is not None and len(read) < len(index.times):
                k = index.failing_chunk(len(read))
                lost = len(read) + np.flatnonzero(index.chunk[len(read):] == k)
                why = "fails its CRC-32 check" if "checksum" in str(exc).lower() else f"is corrupt ({_reason(exc)})"
                a, b = (int(lost[0]), int(lost[-1])) if len(lost) else (len(read), len(read))
                raise BagError(f"{p}: topic {topic}: {_chunk_note(index, k)} {why}: messages #{a}..#{b} (bag "
                               f"time {index.times[a] / 1e9:.3f}..{index.times[b] / 1e9:.3f} s) cannot be read"
                               ) from None
            raise BagError(f"{p}: topic {topic}: bag is truncated or corrupt: {_reason(exc)}") from None
        times = np.asarray(read, dtype=np.int64)
        expected = index.times if index is not None else None
    if expected is not None and not np.array_equal(np.sort(times), expected):
        missing = np.setdiff1d(expected, times)
        at = f" (first at bag time {missing[0] / 1e9:.3f} s)" if len(missing) else ""
        raise BagError(f"{p}: topic {topic}: {len(expected) - len(times)} of {len(expected)} messages the index "
                       f"lists cannot be read{at}: the bag is corrupt")
    return times


def read_cloud_at(path: str | Path, topic: str, bag_time_ns: int, *, bounds: Bounds | None = None,
                  label_field: str = "label") -> Frame:
    """The cloud of ``topic`` logged at ``bag_time_ns`` (random access through the bag index)."""
    if _pcap(path):
        return _capture(path).read_pcap_frame_at(path, bag_time_ns, bounds=bounds)
    for frame in _clouds_between(path, topic, bag_time_ns, bounds, label_field):
        return frame
    raise BagError(f"{path}: topic {topic} has no message at bag time {bag_time_ns / 1e9:.6f} s")


def _clouds_between(path: str | Path, topic: str, t_ns: int, bounds: Bounds | None,
                    label_field: str) -> Iterator[Frame]:
    p, _ = _resolve(path)
    with open_bag(p) as reader:
        conns = _connections(reader, p, topic, (POINTCLOUD2,))
        for i, log_ns, msg in _messages(reader, p, topic, conns, int(t_ns), int(t_ns) + 1):
            stamp = stamp_to_ns(msg.header.stamp)
            yield Frame(t_s=(stamp if stamp > 0 else log_ns) / 1e9,
                        points=decode_pointcloud2(msg, where=f"{p} topic {topic} at {log_ns}", bounds=bounds,
                                                  label_field=label_field), index=i, bag_time_ns=log_ns,
                        message_points=int(msg.height) * int(msg.width))


def read_float_topic(path: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, values) of a numeric topic (``std_msgs/Float64`` etc., e.g. the disdrometer rate).

    Times are the bag times (these messages have no header). Raises :class:`DataError` for a
    non-finite value and :class:`BagError` for an empty topic.
    """
    p, _ = _resolve(path)
    with open_bag(p) as reader:
        conns = _connections(reader, p, topic, NUMERIC_TYPES)
        ts, vs = [], []
        for i, t_ns, msg in _messages(reader, p, topic, conns):
            v = float(msg.data)
            if not np.isfinite(v):
                raise DataError(f"{p}: topic {topic} message #{i} (bag time {t_ns / 1e9:.3f} s) has value {v}")
            ts.append(t_ns / 1e9)
            vs.append(v)
    if not ts:
        raise BagError(f"{p}: topic {topic} has no messages")
    return np.asarray(ts, dtype=np.float64), np.asarray(vs, dtype=np.float64)


def read_poses(path: str | Path, topic: str, *, child_frame: str | None = None) -> PoseTrack:
    """The pose track of ``topic``: ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped``,
    ``PoseWithCovarianceStamped`` or ``tf2_msgs/TFMessage``.

    For a tf topic, ``child_frame`` picks the transform (needed when the topic carries several);
    times come from the header stamps.
    """
    p, _ = _resolve(path)
    ts, pos, quat = [], [], []
    frame_id, child = "", child_frame or ""
    with open_bag(p) as reader:
        conns = _connections(reader, p, topic, POSE_TYPES)
        children: set[str] = set()
        for _i, t_ns, msg in _messages(reader, p, topic, conns):
            if hasattr(msg, "transforms"):
                for tr in msg.transforms:
                    children.add(tr.child_frame_id)
                    if child_frame is None and len(children) > 1:
                        raise BagError(f"{p}: tf topic {topic} has transforms to several frames "
                                       f"({', '.join(sorted(children))}); name the child frame")
                    if child_frame is not None and tr.child_frame_id != child_frame:
                        continue
                    tt, r = tr.transform.translation, tr.transform.rotation
                    ts.append(stamp_to_ns(tr.header.stamp) or t_ns)
                    pos.append((tt.x, tt.y, tt.z))
                    quat.append((r.x, r.y, r.z, r.w))
                    frame_id, child = tr.header.frame_id, tr.child_frame_id
                continue
            pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
            ts.append(stamp_to_ns(msg.header.stamp) or t_ns)
            pos.append((pose.position.x, pose.position.y, pose.position.z))
            o = pose.orientation
            quat.append((o.x, o.y, o.z, o.w))
            frame_id = msg.header.frame_id
            child = getattr(msg, "child_frame_id", child)
    if not ts:
        extra = f" for child frame {child_frame}" if child_frame else ""
        raise BagError(f"{p}: topic {topic} has no poses{extra}")
    return PoseTrack.from_samples(np.asarray(ts, dtype=np.float64) / 1e9, np.asarray(pos, dtype=np.float64),
                                  np.asarray(quat, dtype=np.float64), frame_id=frame_id, child_frame_id=child,
                                  where=f"{p} topic {topic}")
