"""Time a crop-box change through the API of a running ``rainfall serve`` (or ``rainfall demo``),
as the page and the 3D view make it, and show the progress the answers carry while it runs.

Usage::

    rainfall demo --port 8000 --viser-port 8080 &
    python3 benchmarks/bench_crop_change.py [--url http://127.0.0.1:8000] [--sizes 11,13,14]

For each size: the window features of the session's first recording at that crop box (every
frame: what the 3D view builds; 202 answers with the build's progress until they are there), then
a training job at the size + 0.5 m (the problem's kept frames, then the fit). Nothing is cached
for new sizes, so the times are those of a first change. Say the load (``uptime``) with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.request


def _get(url: str) -> tuple[int, dict]:
    with urllib.request.urlopen(url) as r:
        return r.status, json.load(r)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--sizes", default="11,13,14", help="crop-box sides, m (new ones: nothing cached)")
    args = ap.parse_args(argv)
    base = args.url.rstrip("/")
    sizes = [float(v) for v in args.sizes.split(",")]
    session = _get(f"{base}/api/sessions")[1][0]
    sid, rec = session["id"], session["recordings"][0]["name"]
    print(f"session {sid}, recording {rec}; load average {os.getloadavg()}")
    for size in sizes:
        t0, seen = time.monotonic(), []
        while True:
            status, body = _get(f"{base}/api/sessions/{sid}/recordings/{rec}/features?crop_size_m={size}")
            if status == 200:
                break
            if body.get("progress"):
                seen.append(body["progress"]["text"])
            time.sleep(0.5)
        print(f"window features at {size:g} m: {time.monotonic() - t0:.1f} s"
              + (f"; progress halfway: {seen[len(seen) // 2]}" if seen else ""))
    for size in sizes:
        t0, stages = time.monotonic(), []
        req = urllib.request.Request(f"{base}/api/models", method="POST",
                                     data=json.dumps({"depth": 2, "crop_size_m": size + 0.5}).encode(),
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req) as r:
            job = json.load(r)
        while job["status"] in ("queued", "running"):
            stages.append(job["stage"])
            time.sleep(0.5)
            job = _get(f"{base}/api/jobs/{job['id']}")[1]
        print(f"training job at {size + 0.5:g} m: {time.monotonic() - t0:.1f} s ({job['status']})"
              + (f"; halfway: {stages[len(stages) // 2]}" if stages else ""))
    print(f"load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
