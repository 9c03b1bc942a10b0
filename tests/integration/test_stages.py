"""``drs bench stages``: every stage of the loop is timed, on real Zenoh and the real twin, with
servo in approach so that twists are made and delivered."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.integration

STAGES = {"render_scene", "render_wrist", "encode_frames", "publish_scene", "publish_wrist", "decode", "net_tip",
          "net_tip_fine", "net_light", "net_height", "prepost", "filters_publish", "servo_tick", "twist_delivery",
          "total"}


def test_every_stage_of_the_loop_is_timed() -> None:
    from drs_scan.stages import run_stages

    res = run_stages(frames=4)
    assert set(res["stages_ms"]) == STAGES
    assert res["active"] and res["twists"] > 0
    ms = res["stages_ms"]
    assert ms["render_scene"]["p50"] > 0 and ms["net_light"]["p50"] > 0 and ms["twist_delivery"]["p50"] > 0
    parts = sum(v["mean"] for k, v in ms.items() if k not in ("total", "twist_delivery"))
    assert ms["total"]["mean"] >= parts - 1e-6  # the total is the sum of the parts (twist: not every frame)
