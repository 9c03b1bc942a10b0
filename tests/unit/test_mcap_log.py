"""Recordings read back whole, and a file cut anywhere still yields its complete messages."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader

from common.mcap_log import McapLog, read_messages
from common.schemas import Height, Spectrum


def _write(path, n: int) -> None:
    with McapLog(path) as rec:
        for i in range(n):
            rec.write_message("drs/perception/height", Height(i * 10, i, 0.1 * i, 0.05, True), log_time_ns=i + 1)
            rec.write_message("drs/spectro/spectrum", Spectrum(i, i, np.arange(3.0), np.ones(3), 1.0, "scan", "l",
                                                               [0, 0, 0], 1000, "sim"), log_time_ns=i + 1)


def test_round_trip_and_standard_reader(tmp_path) -> None:
    path = tmp_path / "s.mcap"
    _write(path, 20)
    msgs = list(read_messages(path))
    assert len(msgs) == 40
    heights = [m.json()["height_mm"] for m in msgs if m.topic == "drs/perception/height"]
    assert heights == [0.1 * i for i in range(20)]
    with open(path, "rb") as f:  # the standard reader, with the summary
        assert sum(1 for _ in make_reader(f).iter_messages()) == 40


def test_truncated_file_yields_complete_messages(tmp_path) -> None:
    path = tmp_path / "s.mcap"
    _write(path, 20)
    data = path.read_bytes()
    counts = []
    for cut in range(40, len(data), max(1, len(data) // 37)):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        counts.append(len(list(read_messages(part))))
    assert counts == sorted(counts) and counts[-1] >= 38 and counts[0] <= 1
