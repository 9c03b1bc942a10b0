"""The margin scene's inclusion (geometry, optics) and the registration of every spectrum."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.codec import decode, encode
from common.errors import ConfigError
from common.schemas import Spectrum
from drs_scan.margin_map import hb_index
from services.servo.camera import PinholeCamera
from services.spectro import margin
from services.spectro.config import MarginConfig, RegistrationConfig, SimSpectrometerConfig
from services.spectro.registration import Registrar, SceneCamera
from services.spectro.scenarios import calibrated_sim

INC = margin.Inclusion.from_config(MarginConfig(enabled=True))


def test_inclusion_inside_outside_and_signed_distance():
    cx, cy = INC.centre_mm
    assert INC.inside(np.array([cx, cy]))
    assert not INC.inside(np.array([cx + 30.0, cy]))
    line = INC.polyline_mm(512)
    np.testing.assert_allclose(INC.distance_mm(line[::7]), 0.0, atol=0.05)
    # a point 3 mm outside along the radius is 3 mm away (the curve is smooth at that scale)
    th = 0.3
    r = float(INC.radius_at(np.array([th]))[0])
    p = np.array([[cx + (r + 3.0) * math.cos(th), cy + (r + 3.0) * math.sin(th)]])
    assert 2.0 < INC.signed_distance_mm(p)[0] <= 3.0
    q = np.array([[cx + (r - 3.0) * math.cos(th), cy + (r - 3.0) * math.sin(th)]])
    assert -3.0 <= INC.signed_distance_mm(q)[0] < -2.0


def test_boundary_is_curved_not_a_circle():
    r = INC.radius_at(np.linspace(0, 2 * math.pi, 360))
    assert r.max() / r.min() > 1.3


def test_sim_sees_the_tumour_only_inside_and_only_when_enabled():
    on = calibrated_sim(0, noise=False, cfg=replace(SimSpectrometerConfig(), margin=MarginConfig(enabled=True)))
    off = calibrated_sim(0, noise=False)
    centre = tuple(INC.centre_mm)
    far = (INC.centre_mm[0] + 28.0, INC.centre_mm[1])
    p_in, p_out = on.spectrum("lamb_liver", 0.0, 0.05, centre), on.spectrum("lamb_liver", 0.0, 0.05, far)
    assert on.sim.model.tissue_id(on.sim.state) == "lamb_liver"
    on.sim.set_contact("lamb_liver", 0.0, 0.05, centre)
    assert on.sim.model.tissue_id(on.sim.state) == margin.TUMOUR_ID
    # more blood inside: deeper haem bands (a higher haemoglobin index)
    assert hb_index(p_in.wavelength_nm, p_in.mu_drs)[0] > hb_index(p_out.wavelength_nm, p_out.mu_drs)[0] + 0.2
    q = off.spectrum("lamb_liver", 0.0, 0.05, centre)
    off.sim.set_contact("lamb_liver", 0.0, 0.05, centre)
    assert off.sim.model.tissue_id(off.sim.state) == "lamb_liver"
    assert not np.allclose(q.mu_drs, p_in.mu_drs, rtol=0.05)
    # another sample is never the inclusion's host
    on.sim.set_contact("rump_steak", 0.0, 0.05, centre)
    assert on.sim.model.tissue_id(on.sim.state) == "rump_steak"


@pytest.fixture
def camera_file(tmp_path):
    cam = PinholeCamera.look_at(fx_px=962.6, fy_px=962.6, cx_px=319.5, cy_px=239.5,
                                position_m=np.array([0.59, -0.40, 0.40]), target_m=np.array([0.60, 0.0, 0.13]))
    path = tmp_path / "cam.npz"
    np.savez(path, m_K=cam.K, m_R=cam.R, m_t=cam.t)
    return cam, path


def test_registration_pixel_sample_frame_and_uncertainty(camera_file):
    cam, path = camera_file
    reg = Registrar(replace(RegistrationConfig(), camera_model_path=str(path)))
    tip = [0.645 + 0.003, -0.045 - 0.002, 0.07]
    r = reg.register(tip)
    np.testing.assert_allclose(r.tip_px, cam.project(np.asarray(tip)), atol=1e-9)
    assert r.sample_frame == "lamb_liver"
    np.testing.assert_allclose(r.surface_xy_mm, [3.0, -2.0], atol=1e-9)
    assert r.surface_sigma_mm == pytest.approx(math.hypot(0.2, 0.5))
    assert 0.5 <= r.tip_px_sigma < 2.0  # camera 0.5 px (+) the tip's 0.2 mm at ~0.5 mm/px
    off = reg.register([0.60, 0.0, 0.07])  # between the samples: a pixel, no sample frame
    assert off.sample_frame == "" and off.surface_xy_mm == [] and len(off.tip_px) == 2
    assert reg.register([float("nan"), 0.0, 0.0]).tip_px == []


def test_registration_without_a_camera_model_still_gives_the_sample_point(tmp_path):
    reg = Registrar(replace(RegistrationConfig(), camera_model_path=str(tmp_path / "missing.npz")))
    r = reg.register([0.555, 0.045, 0.07])
    assert r.tip_px == [] and r.sample_frame == "liver_phantom"
    np.testing.assert_allclose(r.surface_xy_mm, [0.0, 0.0], atol=1e-9)
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ConfigError, match="scene camera"):
        SceneCamera.load(bad)
    with pytest.raises(ConfigError, match="half_size"):
        Registrar(replace(RegistrationConfig(), samples={"x": [0.0, 0.0]}))


def test_shipped_camera_model_agrees_with_the_configured_camera():
    shipped = SceneCamera.load("models/jacobian/analytic.npz")
    cam = PinholeCamera.look_at(fx_px=962.6, fy_px=962.6, cx_px=319.5, cy_px=239.5,
                                position_m=np.array([0.59, -0.40, 0.40]), target_m=np.array([0.60, 0.0, 0.13]))
    pts = np.array([[0.645, -0.045, 0.07], [0.555, 0.045, 0.075], [0.62, 0.02, 0.06]])
    assert np.abs(shipped.project(pts) - cam.project(pts)).max() < 3.0


def test_registered_spectrum_round_trips_the_codec():
    s = Spectrum(1, 0, np.linspace(468, 720, 5), np.ones(5), 1.0, "scan", "a1", [0.6, 0.0, 0.07], 20000, "SIM",
                 tip_px=[100.0, 200.0], tip_px_sigma=0.6, sample_frame="lamb_liver", surface_xy_mm=[1.0, 2.0],
                 surface_sigma_mm=0.54)
    back = decode(encode(s), Spectrum)
    assert back.tip_px == [100.0, 200.0] and back.sample_frame == "lamb_liver" and back.surface_xy_mm == [1.0, 2.0]
    assert Spectrum.VERSION == 2


def test_service_registers_every_spectrum_from_robot_state_only(spectro_cfg):
    from common.keys import Keys
    from common.schemas import ServoStatus
    from tests.unit.spectro.test_service import Rig, _state

    keys = Keys()
    cfg = replace(spectro_cfg, registration=replace(spectro_cfg.registration,
                                                    camera_model_path="models/jacobian/analytic.npz"))
    rig = Rig(cfg)
    try:
        rig.calibrate()
        tip = (0.645 + 0.004, -0.045 + 0.001, 0.07)
        for i in range(100):  # 1 s at 100 Hz, no simulation truth at all
            t_ns = i * 10_000_000
            if i % 10 == 0:
                rig.peer.publish(keys.servo_status, ServoStatus(t_ns, i, "scan", "a1"))
            rig.peer.publish(keys.robot_state, _state(t_ns, tip=tip))
            rig.svc.poll_once(0.0)
        got = rig.received()
        assert len(got) == 20
        cam = SceneCamera.load("models/jacobian/analytic.npz")
        for s in got:
            assert s.sample_frame == "lamb_liver"
            np.testing.assert_allclose(s.surface_xy_mm, [4.0, 1.0], atol=1e-6)
            np.testing.assert_allclose(s.tip_px, cam.project(np.asarray(tip))[0], atol=1e-6)
            assert s.tip_px_sigma > 0 and s.surface_sigma_mm > 0
    finally:
        rig.svc.close()
