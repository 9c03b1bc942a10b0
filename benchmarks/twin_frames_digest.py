"""SHA-256 of every twin frame robot_io publishes in 1 s of robot time (FakeBus, seed 0, 5 mm/s
along x, not paced): the same digest from two trees shows their twin camera path gives the same
bytes. Run from a tree's root: ``MUJOCO_GL=egl PYTHONPATH=. python benchmarks/twin_frames_digest.py``
(docs/robot_io.md, Cameras).
"""

import hashlib
import json

from common.bus import FakeBus, FakeHub
from common.codec import decode
from common.keys import Keys
from common.schemas import Image, Twist
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap


def main() -> None:
    """Print the digests as JSON."""
    hub = FakeHub()
    cfg = RobotIoConfig(real_time_factor=0.0)
    cfg.safety.require_servo_liveliness = False
    svc = bootstrap(cfg, bus=FakeBus(hub))
    peer = FakeBus(hub)
    keys = Keys()
    boxes = {k: peer.subscribe(k, 1000) for k in (keys.camera_scene, keys.camera_wrist)}
    for i in range(200):  # 1 s of robot time, moving along x at 5 mm/s
        if i % 4 == 0:
            peer.publish(keys.twist, Twist(stamp_ns=svc.arm.time_ns(), seq=i // 4, linear_m_s=[0.005, 0.0, 0.0]))
        svc.step_once()
    svc.close()
    out = {}
    for k, box in boxes.items():
        # the frame still rendering when the run stops may or may not be out: frames before 0.95 s only
        imgs = [m for m in (decode(r.payload, Image) for r in box.drain()) if m.stamp_ns < 950_000_000]
        out[k] = {"n": len(imgs), "stamps": [m.stamp_ns for m in imgs][:3],
                  "sha256": hashlib.sha256(b"".join(m.data for m in imgs)).hexdigest()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
