"""Reading a recorded session (MCAP from the recorder) back into arrays per target line.

Used by the report and the evaluation. Stages come from ``drs/servo/status``; truth (twin only)
from ``drs/sim/truth``; features from ``drs/perception/features``; spectra from
``drs/spectro/spectrum``. Times are robot-clock seconds.
"""

from __future__ import annotations

import base64
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.keys import Keys
from common.mcap_log import messages_of, read_metadata, read_records

from .metrics import TrialSeries

LOG_NS = "_log_time_ns"
"""Key added to every loaded body: the recorder's log time (wall clock, ns)."""


@dataclass
class Session:
    """Everything of one recording, grouped by topic (JSON bodies in file order)."""

    by_topic: dict[str, list[dict[str, Any]]] = field(default_factory=lambda: defaultdict(list))
    first_scene_jpeg: bytes | None = None
    complete: bool = True
    """False for a file cut short (its writer killed): read up to its last whole message."""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """The file's metadata records by name (``session``, and ``recorder`` once it closed)."""

    def topic(self, key: str) -> list[dict[str, Any]]:
        return self.by_topic.get(key, [])


def load_session(path: str | Path, keys: Keys | None = None) -> Session:
    """Read a session recording (a file cut short is read up to its last complete message)."""
    keys = keys or Keys()
    records, complete = read_records(path)
    s = Session(complete=complete, metadata=read_metadata(records))
    for m in messages_of(records):
        if m.topic.startswith(f"{keys.prefix}/camera/"):
            if m.topic == keys.camera_scene and s.first_scene_jpeg is None:
                s.first_scene_jpeg = base64.b64decode(m.json()["data"])
            continue
        body = m.json()
        body[LOG_NS] = m.log_time_ns
        s.by_topic[m.topic].append(body)
    return s


def of_epoch(messages: list[dict[str, Any]], before_log_ns: int) -> list[dict[str, Any]]:
    """The messages of one key (one publisher's stream, in the order recorded) from the robot
    clock's last restart before ``before_log_ns`` (log time) on: a twin reset shows in the stream
    itself as a message stamped before its predecessor. Stamps of different epochs overlap, so a
    line's messages are taken from its own epoch only. Each key's own stream says where its
    epoch starts: the recorder takes each key in its own delivery thread, so the old clock's
    last messages on one key can be recorded after the new clock's first on another (a demo's
    report once scored a truth sample of the old clock as the scan's start)."""
    start = 0
    for i in range(1, len(messages)):
        if messages[i].get(LOG_NS, 0) > before_log_ns:
            break
        if messages[i]["stamp_ns"] < messages[i - 1]["stamp_ns"]:
            start = i
    return messages[start:]


def decode_jpeg_rgb(data: bytes) -> np.ndarray:
    """JPEG bytes to an RGB array."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("recorded frame is not a decodable JPEG")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


@dataclass
class LineRecord:
    """One target line of a session: its stages over time and the truth/feature series."""

    line_id: str
    start_px: np.ndarray
    end_px: np.ndarray
    sample_id: str
    final_stage: str
    reason: str
    status_t_s: np.ndarray
    status_stage: list[str]
    truth: TrialSeries | None
    features_t_s: np.ndarray
    features_tip_px: np.ndarray
    features_light_px: np.ndarray
    spectra: list[dict[str, Any]]


def _stage_at(times: np.ndarray, status_t: np.ndarray, status_stage: list[str]) -> list[str]:
    idx = np.searchsorted(status_t, times, side="right") - 1
    return [status_stage[i] if i >= 0 else "idle" for i in idx]


def lines_of(session: Session, keys: Keys | None = None) -> list[LineRecord]:
    """Split a session into its target lines (in order of first appearance in servo status)."""
    keys = keys or Keys()
    statuses = [st for st in session.topic(keys.servo_status) if st.get("line_id")]
    targets = {t.get("line_id", ""): t for t in session.topic(keys.target)}
    out: list[LineRecord] = []
    for line_id in dict.fromkeys(st["line_id"] for st in statuses):
        sts = [st for st in statuses if st["line_id"] == line_id]
        t_status = np.array([st["stamp_ns"] for st in sts]) / 1e9
        stages = [st["stage"] for st in sts]
        t0, t1 = t_status[0], t_status[-1]
        tgt = targets.get(line_id, {})
        first_log_ns = sts[0].get(LOG_NS, 0)
        truth = _truth_series(of_epoch(session.topic(keys.sim_truth), first_log_ns), t0, t1, t_status, stages)
        feats = [f for f in of_epoch(session.topic(keys.features), first_log_ns) if t0 <= f["stamp_ns"] / 1e9 <= t1]
        spectra = [sp for sp in session.topic(keys.spectrum) if sp.get("line_id") == line_id]
        out.append(LineRecord(
            line_id=line_id,
            start_px=np.asarray(tgt.get("start_px", [np.nan, np.nan]), float),
            end_px=np.asarray(tgt.get("end_px", [np.nan, np.nan]), float),
            sample_id=tgt.get("sample_id", "") or (truth_sample(session, keys, t0) or ""),
            final_stage=stages[-1], reason=sts[-1].get("reason", ""),
            status_t_s=t_status, status_stage=stages, truth=truth,
            features_t_s=np.array([f["stamp_ns"] for f in feats]) / 1e9,
            features_tip_px=np.array([f["tip_px"] for f in feats]).reshape(-1, 2),
            features_light_px=np.array([f["light_px"] for f in feats]).reshape(-1, 2),
            spectra=spectra,
        ))
    return out


def truth_sample(session: Session, keys: Keys, t_s: float) -> str | None:
    """The sample under the tip at robot time ``t_s`` according to truth (twin only)."""
    for tr in session.topic(keys.sim_truth):
        if tr["stamp_ns"] / 1e9 >= t_s and tr.get("sample_id"):
            return str(tr["sample_id"])
    return None


def _truth_series(truth: list[dict[str, Any]], t0: float, t1: float, status_t: np.ndarray,
                  stages: list[str]) -> TrialSeries | None:
    rows = [tr for tr in truth if t0 <= tr["stamp_ns"] / 1e9 <= t1]
    if not rows:
        return None
    t = np.array([r["stamp_ns"] for r in rows]) / 1e9
    return TrialSeries(
        t_s=t - t0,
        tip_px=np.array([r["tip_px"] for r in rows], float),
        light_px=np.array([r["light_px"] for r in rows], float),
        tip_pos_m=np.array([r["tip_pos_m"] for r in rows], float),
        contact_height_mm=np.array([r["contact_height_mm"] for r in rows], float),
        stage=_stage_at(t, status_t, stages),
    )
