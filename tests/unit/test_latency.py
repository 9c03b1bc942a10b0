"""Pairing and statistics of ``drs bench latency`` on hand-made arrivals (no processes)."""

from __future__ import annotations

import numpy as np
import pytest

from drs_scan.latency import Arrivals, frame_age_ms_robot, pair, stage_at, stats, stream_rtf, summarise

MS = 1_000_000


def _loop(n: int = 10, hop1_ms: float = 20.0, hop2_ms: float = 3.0, repeats: int = 2) -> Arrivals:
    """Frames every 100 ms wall (robot stamps every 33 ms); each feature ``hop1_ms`` after its
    frame, each fresh twist ``hop2_ms`` after its feature, then ``repeats`` held repeats."""
    arr = Arrivals(statuses=[(0, "idle"), (1 * 33 * MS, "approach"), (6 * 33 * MS, "scan"), (9 * 33 * MS, "done")])
    for i in range(n):
        stamp, wall = (i * 33 + 1) * MS, 10_000 * MS + i * 100 * MS
        arr.frames.append((stamp, wall))
        arr.features.append((stamp, wall + int(hop1_ms * MS), i % 3 == 0))
        t_wall = wall + int((hop1_ms + hop2_ms) * MS)
        arr.twists.append((stamp + MS, stamp, t_wall))
        for k in range(repeats):  # a held command: same source stamp, later
            arr.twists.append((stamp + (k + 2) * MS, stamp, t_wall + (k + 1) * 10 * MS))
    return arr


def test_stage_at_takes_the_latest_status() -> None:
    st = [(10, "approach"), (0, "idle"), (20, "scan")]
    assert stage_at(np.array([-1, 0, 15, 20, 99]), st) == ["idle", "idle", "approach", "scan", "scan"]


def test_pairs_only_fresh_twists_in_approach_and_scan() -> None:
    p = pair(_loop())
    # frames 1..8 are stamped in approach or scan (twist stamp = frame stamp + 1 ms); 0 idle, 9 done
    assert p.counts["fresh_twists"] == 10
    assert p.counts["fresh_active"] == 8 == p.counts["paired"]
    assert p.e2e_ms == pytest.approx(np.full(8, 23.0))
    assert p.frame_to_features_ms == pytest.approx(np.full(8, 20.0))
    assert p.features_to_twist_ms == pytest.approx(np.full(8, 3.0))
    assert p.predicted.tolist() == [i % 3 == 0 for i in range(1, 9)]


def test_unmatched_and_out_of_range_are_counted_not_paired() -> None:
    arr = _loop(repeats=0)
    arr.frames = [f for f in arr.frames if f[0] != (2 * 33 + 1) * MS]  # frame 2 never seen
    arr.features = [f for f in arr.features if f[0] != (3 * 33 + 1) * MS]  # features of frame 3 never seen
    s4 = (4 * 33 + 1) * MS
    arr.twists = [(t, s, w + 6000 * MS) if s == s4 else (t, s, w) for t, s, w in arr.twists]  # 6 s late
    arr.twists.append((5 * 33 * MS, 0, 0))  # no features yet: source stamp 0
    p = pair(arr)
    assert (p.counts["no_frame"], p.counts["no_features"], p.counts["out_of_range"]) == (1, 1, 1)
    assert p.counts["paired"] == 5


def test_late_copies_are_counted_and_kept() -> None:
    arr = _loop(n=3, repeats=0)
    s1 = arr.frames[1][0]
    arr.frames[1] = (s1, arr.frames[1][1] + 21 * MS)  # our frame copy arrives after the features
    arr.twists = [(t, s, w - 4 * MS) if s == s1 else (t, s, w) for t, s, w in arr.twists]  # twist before features
    p = pair(arr)
    assert (p.counts["frame_after_features"], p.counts["features_after_twist"]) == (1, 1)
    assert p.e2e_ms == pytest.approx([-2.0, 23.0])


def test_first_arrival_of_a_stamp_counts() -> None:
    arr = _loop(n=3, repeats=0)
    arr.frames.append((arr.frames[1][0], arr.frames[1][1] + 50 * MS))  # a duplicate later
    assert pair(arr).e2e_ms == pytest.approx([23.0, 23.0])


def test_stats_percentiles() -> None:
    s = stats(np.arange(1.0, 101.0))
    assert s["n"] == 100 and s["p50"] == pytest.approx(50.5) and s["p99"] == pytest.approx(99.01)
    assert s["max"] == 100.0 and s["mean"] == pytest.approx(50.5)
    assert stats(np.zeros(0))["p99"] is None


def test_rtf_and_frame_age_from_robot_states() -> None:
    arr = Arrivals(states=[(i * 5 * MS, 1_000 * MS + i * 20 * MS) for i in range(100)],  # 5 ms robot / 20 ms wall
                   frames=[(100 * MS, 1_000 * MS + 30 * 20 * MS)])  # arrives when robot time is 150 ms
    assert stream_rtf(arr) == pytest.approx(0.25)
    assert frame_age_ms_robot(arr) == pytest.approx([50.0])


def test_summary_fields_and_json_round_trip() -> None:
    arr = _loop()
    back = Arrivals.from_json(arr.to_json())
    assert back == arr
    out = summarise(pair(back), back)
    assert out["e2e_latency_ms_p50"] == pytest.approx(23.0) and out["e2e_latency_ms_p99"] == pytest.approx(23.0)
    assert out["samples"] == 8
    assert out["hops_ms"]["frame_to_features"]["p99"] == pytest.approx(20.0)
    assert out["e2e_ms_measured_features"]["n"] + out["e2e_ms_predicted_features"]["n"] == 8


def test_image_stamp_from_the_head_of_the_payload() -> None:
    from common.codec import encode
    from common.schemas import Image
    from drs_scan.latency import image_stamp

    img = Image.from_array(np.zeros((480, 640, 3), np.uint8), stamp_ns=123_456_789_012, seq=7, camera="scene")
    assert image_stamp(encode(img)) == 123_456_789_012
    assert image_stamp(b"\x93\x01\x02\x03") is None and image_stamp(b"") is None
