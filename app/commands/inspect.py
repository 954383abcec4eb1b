"""`rainfall inspect BAG|SESSION`: topics, types, message counts, time range and PointCloud2
layouts of a bag; for a session directory also the dataset checks
(:mod:`rainfall_core.session_checks`): segments, validation ranges, the parts the ground truth
keeps after its trim and the windows each split will get, with a warning for an empty split.

``--json`` prints one object: a bag's description, or for a session ``{"manifest", "bags",
"checks"}``."""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "inspect", help="list a bag's topics, message counts, time range and PointCloud2 field layout; "
                        "a session's segments, kept parts and windows per split",
        description="Read a ROS 1 .bag, a ROS 2 bag folder (sqlite3 or MCAP) or a session directory and "
                    "print what it holds; for a session also the segments, validation ranges, the parts kept "
                    "after the ground-truth trim and the training/validation windows each split will get.")
    p.add_argument("bag", type=Path, help="bag file/folder, or a session directory (every recording)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="window length the session checks count windows of (default: the session's)")
    p.add_argument("--step", type=float, default=None, metavar="S",
                   help="window step of the checks (default: the session's)")
    p.add_argument("--allow-partial", action="store_true",
                   help="describe a damaged pcap capture anyway (what is damaged is listed; by default an error)")
    p.set_defaults(func=run)


def _iso(t_s: float) -> str:
    return datetime.fromtimestamp(t_s, tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _describe(path: Path, *, allow_partial: bool = False) -> dict:
    from rainfall_core.io.bags import inspect_bag
    from rainfall_core.io.frame import ReadLoss

    loss = ReadLoss() if allow_partial else None
    info = inspect_bag(path, loss=loss)
    out = {"path": str(info.path), "storage": info.storage, "start_s": info.start_s, "end_s": info.end_s,
           "duration_s": info.duration_s, "message_count": info.message_count, "checksums": info.checksums,
           "topics": [{"name": t.name, "type": t.msgtype, "count": t.count, "cloud_layout": t.cloud_layout}
                      for t in info.topics]}
    if loss is not None and loss.notes:
        out["damage"] = list(loss.notes)
    return out


def _print(d: dict) -> None:
    print(f"{d['path']}  ({d['storage']})")
    if d["message_count"]:
        print(f"  time     {_iso(d['start_s'])} .. {_iso(d['end_s'])}  ({d['duration_s']:.3f} s, "
              f"{d['message_count']} messages)")
    else:
        print("  no messages")
    print(f"  checksums {d['checksums']}")
    for note in d.get("damage", []):
        print(f"  damaged: {note}")
    width = max([len(t["name"]) for t in d["topics"]] + [5])
    twidth = max([len(t["type"]) for t in d["topics"]] + [4])
    print(f"  {'topic':<{width}}  {'type':<{twidth}}  {'count':>8}")
    for t in d["topics"]:
        print(f"  {t['name']:<{width}}  {t['type']:<{twidth}}  {t['count']:>8}")
    for t in d["topics"]:
        lay = t["cloud_layout"]
        if not lay:
            continue
        endian = "big-endian" if lay["is_bigendian"] else "little-endian"
        print(f"  PointCloud2 {t['name']}: frame '{lay['frame_id']}', {lay['height']} x {lay['width']} points, "
              f"point_step {lay['point_step']}, row_step {lay['row_step']}, {endian}")
        for f in lay["fields"]:
            count = f" x{f['count']}" if f["count"] != 1 else ""
            print(f"    {f['name']:<14} offset {f['offset']:>3}  {f['datatype']}{count}")


def run(args: argparse.Namespace) -> int:
    from rainfall_core.io.session import is_session_dir, load_session

    path: Path = args.bag
    if not is_session_dir(path):
        d = _describe(path, allow_partial=args.allow_partial)
        if args.json:
            print(json.dumps(d, indent=2))
        else:
            _print(d)
        return 0
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.session_checks import check_session, format_check

    session = load_session(path)
    bags = [_describe(r.bag, allow_partial=args.allow_partial) | {"recording": r.name} for r in session.recordings]
    check = check_session(DatasetConfig.from_session(session, duration_s=args.duration, step_s=args.step))
    if args.json:
        print(json.dumps({"manifest": str(session.manifest_path), "bags": bags, "checks": check.to_dict()}, indent=2))
        return 0
    for d in bags:
        print(f"recording '{d['recording']}':")
        _print(d)
        print()
    print(format_check(check))
    return 0
