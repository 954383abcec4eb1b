"""The command line's last tracebacks and wrong exits (issue 22), each one line and exit 2 now:
a full disk at the output of train, predict and tune; tune --seed -1; a problem CSV field over
the csv module's limit; a bag with garbage metadata; an error printed once, not after a warning
with the same text. And --workers above the CPU count is capped with a one-line note."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cliutil import one_line_error
from synthetic_session import Spec, flip_point_data, strip_mcap_crcs, write_session

from app.cli import main
from rainfall_core.problem import make_problem, save_problem


@pytest.fixture(scope="module")
def problem_file(tmp_path_factory) -> Path:
    """Windows of 6 groups (segments) at set rates, as `rainfall features` writes them."""
    rng = np.random.default_rng(4)
    rates = np.repeat([5.0, 12.0, 25.0, 35.0, 50.0, 60.0], 30)
    y = rates * (1 + 0.03 * rng.standard_normal(len(rates)))
    X = np.column_stack([40 * y + rng.normal(0, 20, len(y)), rng.normal(10, 1, len(y))])
    groups = np.repeat([f"run:{k}" for k in range(6)], 30)
    path = tmp_path_factory.mktemp("problem") / "p.npz"
    save_problem(make_problem(X[::2], y[::2], X[1::2], y[1::2], ["a", "b"], group_train=groups[::2],
                              group_val=groups[1::2]), path)
    return path


@pytest.fixture(scope="module")
def model_file(problem_file, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "m.rfm"
    assert main(["train", str(problem_file), "--out", str(path), "--quiet"]) == 0
    return path


def _commands(problem: Path, model: Path, out_dir: Path) -> dict[str, list[str]]:
    return {"train": ["train", str(problem), "--out", str(out_dir / "m.rfm"), "--quiet"],
            "predict": ["predict", str(model), str(problem), "--out", str(out_dir / "p.csv")],
            "tune": ["tune", str(problem), "--out", str(out_dir / "t.rfm"), "--depths", "0,1", "--degrees", "1",
                     "--folds", "2", "--workers", "1", "--quiet"]}


@pytest.mark.parametrize("command", ["train", "predict", "tune"])
def test_a_full_disk_at_the_output_is_one_line(problem_file, model_file, tmp_path, capsys, monkeypatch,
                                               command) -> None:
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    def full(fd: int) -> None:  # the data reaches the disk at the sync: there it does not fit
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    line = one_line_error(capsys, _commands(problem_file, model_file, out_dir)[command])
    assert line.startswith(f"rainfall {command}: error: {out_dir}") and "No space left on device" in line
    assert "nothing was written" in line
    assert list(out_dir.iterdir()) == []  # no output, no temporary


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A real, nearly full file system (a 1 MiB tmpfs with 8 KiB left); skipped where it cannot be mounted."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (not root?)")
    try:
        free = shutil.disk_usage(disk).free
        (disk / "filler").write_bytes(b"\0" * (free - 8192))
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


@pytest.mark.parametrize("command", ["train", "predict"])
def test_a_really_full_disk_at_the_output_is_one_line(problem_file, model_file, small_disk, capsys,
                                                      command) -> None:
    line = one_line_error(capsys, _commands(problem_file, model_file, small_disk)[command])
    assert "No space left on device" in line and str(small_disk) in line
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_tune_refuses_a_negative_seed(problem_file, tmp_path, capsys) -> None:
    line = one_line_error(capsys, ["tune", str(problem_file), "--out", str(tmp_path / "t.rfm"), "--seed", "-1"])
    assert "seed must be >= 0" in line and "-1" in line


def test_a_problem_csv_field_over_the_csv_limit_is_one_line(tmp_path, capsys) -> None:
    csv_file = tmp_path / "p.csv"
    csv_file.write_text("a,rain_rate\n1.0,2.0\n" + "1" * (200 * 1024) + ",3.0\n", encoding="utf-8")
    line = one_line_error(capsys, ["train", str(csv_file), "--out", str(tmp_path / "m.rfm")])
    assert f"{csv_file}:3: malformed CSV" in line and "field larger than field limit" in line


def test_a_bag_with_garbage_metadata_is_one_line(tmp_path, capsys) -> None:
    session = write_session(tmp_path / "s", Spec(rates_mmh=(10.0,), segment_s=10.0))
    (session.recordings[0].bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [unclosed\n"
                                                             "  : : :\n", encoding="utf-8")
    line = one_line_error(capsys, ["inspect", str(session.recordings[0].bag)])
    assert "metadata.yaml" in line and "at line 3, column 3" in line


@pytest.mark.parametrize("crcs", [True, False])
def test_a_damaged_bag_is_reported_once(tmp_path, capsys, crcs) -> None:
    """features printed the session check's warning, then the same text as its error."""
    import struct

    from rosbags.rosbag2.storage_mcap import McapReader

    session = write_session(tmp_path / "s", Spec(rates_mmh=(10.0, 40.0)))
    bag = session.recordings[0].bag
    if crcs:
        flip_point_data(bag, "/lidar/rain_noise")
    else:  # as rosbags writes it, with a record length in the middle chunk made huge
        strip_mcap_crcs(bag)
        mcap = next(bag.glob("*.mcap"))
        reader = McapReader(mcap)
        reader.open()
        chunk = reader.chunks[len(reader.chunks) // 2]
        reader.close()
        data = bytearray(mcap.read_bytes())
        at = chunk.chunk_start_offset + 9 + 40 + len(chunk.compression)  # the chunk's first record
        data[at], data[at + 1:at + 9] = 0x7F, struct.pack("<Q", 2**40)
        mcap.write_bytes(bytes(data))
    line = one_line_error(capsys, ["features", str(session.root), "--out", str(tmp_path / "p.npz"), "--quiet"])
    assert str(bag) in line and "--allow-partial" in line


def test_workers_above_the_cpu_count_are_capped_with_a_note(problem_file, tmp_path, capsys, monkeypatch) -> None:
    import concurrent.futures

    import rainfall_core.workers as workers

    sizes: list[int] = []
    real_init = concurrent.futures.ProcessPoolExecutor.__init__

    def counting_init(self, max_workers=None, *args, **kwargs):
        sizes.append(max_workers)
        real_init(self, max_workers, *args, **kwargs)

    monkeypatch.setattr(concurrent.futures.ProcessPoolExecutor, "__init__", counting_init)
    cpus = os.cpu_count() or 1
    if hasattr(workers, "usable_cpus"):
        cpus = workers.usable_cpus()
    many = str(cpus + 10)
    session = write_session(tmp_path / "s", Spec(rates_mmh=(10.0, 40.0), segment_s=60.0))
    assert main(["features", str(session.root), "--out", str(tmp_path / "p.npz"), "--workers", many, "--quiet",
                 "--no-cache"]) == 0
    assert main(["tune", str(problem_file), "--out", str(tmp_path / "t.rfm"), "--depths", "0,1", "--degrees", "1",
                 "--folds", "2", "--workers", many, "--quiet"]) == 0
    err = capsys.readouterr().err
    note = f"note: --workers {many} is more than the {cpus} CPUs this process can use; using {cpus}"
    assert f"rainfall features: {note}" in err and f"rainfall tune: {note}" in err
    assert sizes and max(sizes) <= cpus, sizes
