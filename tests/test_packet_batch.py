"""The bulk packet decoder (the pcap reader's) gives velodyne-decoder's points: the same points
(but at the revolution's seam), ring, intensity and return type, positions within 2 mm, for both
models and single / dual return, with the factory tables and the simulator's calibration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_live_packets import T0, _frame

from rainfall_core.io.packet_batch import beam_table, decode_revolution, packet_blocks
from rainfall_core.io.packet_decoder import decode_packets
from rainfall_core.io.velodyne import (
    PACKET_BYTES,
    encode_grid,
    format_for_sensor,
    frame_to_grid,
    sensor_calibration,
)


@pytest.mark.parametrize("name,mode,calibrated", [("vls128", "dual", False), ("vls128", "strongest", True),
                                                  ("vlp32c", "dual", True), ("vlp32c", "last", False)])
def test_bulk_decoder_matches_velodyne_decoder(name, mode, calibrated):
    sensor, pts = _frame(name, mode, rate=60.0)
    fmt = format_for_sensor(sensor)
    grid = frame_to_grid(pts, sensor, fmt, mode)
    period = 1.0 / sensor.frame_rate_hz
    # Two revolutions, the second compared: velodyne-decoder has no azimuth rate for the very
    # first packet of a stream (its points come uncorrected).
    (p0, t0), (packets, times) = (encode_grid(grid, fmt, mode, frame_start_s=T0 + k * period,
                                              frame_rate_hz=sensor.frame_rate_hz) for k in (0, 1))
    calibration = sensor_calibration(sensor) if calibrated else None  # else the factory table (offsets)
    revs = decode_packets(np.concatenate([p0, packets]), fmt, np.concatenate([t0, times]), calibration=calibration,
                          bulk=False)  # velodyne-decoder itself
    assert len(revs) == 2
    ref = revs[1][1]
    max_range = 12.0
    ref = ref[np.sqrt(ref["x"] ** 2 + ref["y"] ** 2 + ref["z"] ** 2) <= max_range - 0.01]
    table = beam_table(fmt, calibration)
    assert table is not None
    buf = np.frombuffer(packets.tobytes(), np.uint8)
    blocks, modes = packet_blocks(buf, np.arange(len(packets)) * PACKET_BYTES)
    got = decode_revolution(blocks, modes, fmt, table, max_range)
    got = got[np.sqrt(got["x"] ** 2 + got["y"] ** 2 + got["z"] ** 2) <= max_range - 0.01]
    # velodyne-decoder cuts revolutions by each point's corrected azimuth, mid-column: a point or
    # two of the first column go to the revolution before. The bulk decoder keeps packets whole.
    seam = 2 * fmt.n_lasers  # one column, both returns
    assert len(ref) > 200 and abs(len(got) - len(ref)) <= seam
    # Matched by position with ring and return type as far-apart extra coordinates: the two echoes
    # of one beam lie a few mm apart and must not be taken for each other.
    def keyed(c):
        return np.stack([c["x"], c["y"], c["z"], 100.0 * c["ring"], 100.0 * c["return_type"]], 1).astype(float)

    d, j = cKDTree(keyed(ref)).query(keyed(got))
    m = d < 0.002
    assert m.sum() >= min(len(ref), len(got)) - seam, np.sort(d)[-5:]
    np.testing.assert_array_equal(got["ring"][m], ref["ring"][j[m]])
    np.testing.assert_array_equal(got["intensity"][m], ref["intensity"][j[m]])
    np.testing.assert_array_equal(got["return_type"][m], ref["return_type"][j[m]])
    assert set(np.unique(got["return_type"])) == set(np.unique(ref["return_type"]))
