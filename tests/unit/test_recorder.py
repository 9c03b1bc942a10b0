"""The session recorder writes every key (images as foxglove.CompressedImage) and survives junk."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np

from common.bus import FakeBus, FakeHub
from common.keys import Keys
from common.mcap_log import McapLog, read_messages, read_metadata, read_records
from common.schemas import Height, Image, Target
from drs_scan.recorder import RecorderConfig, bootstrap


def test_records_every_key_and_thins_images(tmp_path) -> None:
    hub = FakeHub()
    pub = FakeBus(hub)
    path = tmp_path / "s.mcap"
    rec = bootstrap(RecorderConfig(image_hz=10), bus=FakeBus(hub), keys=Keys(), out=McapLog(path))
    keys = Keys()
    frame = np.zeros((48, 64, 3), np.uint8)
    frame[10:20, 10:20] = 255
    for i in range(30):  # 1 s of 30 Hz frames → 10 kept at 10 Hz
        pub.publish(keys.camera_scene, Image.from_array(frame, stamp_ns=i * 33_333_333, seq=i, camera="scene"))
        rec.poll()
    pub.publish(keys.height, Height(5, 0, 0.5, 0.1, True))
    pub.publish(keys.target, Target([1.0, 2.0], [3.0, 4.0]))
    pub.publish(keys.height, b"\x93junk")
    rec.poll()
    rec.out.close()
    msgs = list(read_messages(path))
    topics = [m.topic for m in msgs]
    assert topics.count(keys.camera_scene) == 10
    assert keys.height in topics and keys.target in topics
    assert rec.decoder.counts[keys.height] == 1
    img_msg = next(m for m in msgs if m.topic == keys.camera_scene)
    assert img_msg.schema_name == "foxglove.CompressedImage"
    jpeg = base64.b64decode(img_msg.json()["data"])
    back = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == (48, 64, 3) and back[15, 15].mean() > 200
    assert json.loads(next(m for m in msgs if m.topic == keys.target).data)["end_px"] == [3.0, 4.0]


def test_the_recording_says_what_never_reached_it(tmp_path) -> None:
    """Messages lost before the recorder (gaps in a publisher's ``seq``) and malformed payloads
    are written, per key, into the file's ``recorder`` metadata record when it closes."""
    hub = FakeHub()
    pub = FakeBus(hub)
    path = tmp_path / "s.mcap"
    rec = bootstrap(RecorderConfig(), bus=FakeBus(hub), keys=Keys(), out=McapLog(path))
    keys = Keys()
    for seq in (0, 1, 4, 5, 9):  # 2, 3 and 6-8 lost on the way
        pub.publish(keys.height, Height(seq, seq, 0.5, 0.1, True))
    pub.publish(keys.features, b"\x93junk")
    rec.poll()
    rec.close()
    records, complete = read_records(path)
    assert complete
    meta = read_metadata(records)["recorder"]
    assert json.loads(meta["missed"]) == {keys.height: 5}
    assert json.loads(meta["malformed"]) == {keys.features: 1}
    assert meta["messages"] == "5" and len(list(read_messages(path))) == 5
