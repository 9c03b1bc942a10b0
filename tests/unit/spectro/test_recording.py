"""MCAP session files: round trip, standard readers, and files cut short at any byte."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from common.schemas import Spectrum
from services.spectro.calibration import Reference
from services.spectro.recording import (
    TOPIC_SPECTRUM,
    RecordingError,
    SessionRecorder,
    complete_prefix,
    read_recording,
    read_spectra,
)


def _spectrum(i: int) -> Spectrum:
    rng = np.random.default_rng(i)
    return Spectrum(stamp_ns=i * 50_000_000, seq=i, wavelength_nm=np.linspace(468, 720, 50),
                    mu_drs=rng.uniform(0, 1, 50), intensity=0.5, stage="scan" if i % 2 else "approach",
                    line_id="L1", tip_pos_m=[0.5, 0.0, 0.1], integration_time_us=20000, device="SIM:1",
                    sample_id="rump_steak")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A recording of 12 spectra and a reference, left open (as a killed service leaves it),
    with the byte offsets after each spectrum."""
    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    rec = SessionRecorder(path, metadata={"device": "SIM:1"})
    rec.write_reference(Reference("dark", np.full(50, 1500.0), np.linspace(468, 720, 50), 20000, "SIM:1", 3,
                                  1600.0))
    ends = []
    for i in range(12):
        rec.write_spectrum(_spectrum(i))
        ends.append(path.stat().st_size)
    data = path.read_bytes()
    return path, data, ends, rec


def test_round_trip_of_an_open_file(session):
    path, _, _, _ = session
    r = read_recording(path)
    assert not r.complete
    assert [s.seq for s in r.spectra] == list(range(12))
    want = _spectrum(7)
    got = r.spectra[7]
    np.testing.assert_allclose(got.mu_drs, want.mu_drs, atol=1e-7)
    assert (got.stage, got.line_id, got.sample_id, got.tip_pos_m) == (want.stage, want.line_id, want.sample_id,
                                                                      want.tip_pos_m)
    assert r.references[0].kind == "dark" and r.metadata["session"]["device"] == "SIM:1"
    assert [s.seq for s in read_spectra(path, stage="scan")] == list(range(1, 12, 2))


@settings(max_examples=60, deadline=None)
@given(cut=st.integers(min_value=0, max_value=10**9))
def test_a_file_cut_anywhere_yields_every_complete_message(session, tmp_path_factory, cut):
    path, data, ends, _ = session
    cut = cut % (len(data) + 1)
    p = tmp_path_factory.mktemp("cut") / "cut.mcap"
    p.write_bytes(data[:cut])
    if cut < 8:
        with pytest.raises(RecordingError):
            read_recording(p)
        return
    got = [s.seq for s in read_recording(p).spectra]
    assert got == [i for i, end in enumerate(ends) if end <= cut]


def test_closed_file_is_complete_and_standard_readers_see_json_with_schemas(tmp_path):
    path = tmp_path / "c.mcap"
    rec = SessionRecorder(path)
    for i in range(3):
        rec.write_spectrum(_spectrum(i))
    rec.close()
    assert read_recording(path).complete
    end, complete = complete_prefix(path.read_bytes())
    assert complete and end == path.stat().st_size
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3
        msgs = list(reader.iter_messages(topics=[TOPIC_SPECTRUM]))
    schema, channel, message = msgs[0]
    assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
    js = json.loads(schema.data)
    body = json.loads(message.data)
    assert set(js["required"]) <= set(body) and set(body) <= set(js["properties"])
    assert message.log_time == body["stamp_ns"]


def test_not_an_mcap_file_is_refused(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP"):
        read_recording(p)


def test_recorder_refuses_to_overwrite_and_to_write_after_close(tmp_path):
    path = tmp_path / "r.mcap"
    rec = SessionRecorder(path)
    with pytest.raises(RecordingError):
        SessionRecorder(path)
    rec.close()
    with pytest.raises(RecordingError):
        rec.write_spectrum(_spectrum(0))


def test_non_finite_values_are_not_written(tmp_path):
    rec = SessionRecorder(tmp_path / "n.mcap")
    bad = _spectrum(0)
    bad.mu_drs[3] = np.nan
    with pytest.raises(RecordingError):
        rec.write_spectrum(bad)
    rec.close()
    assert read_recording(tmp_path / "n.mcap").spectra == []
