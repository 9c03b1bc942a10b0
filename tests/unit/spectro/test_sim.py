"""The sim forward model: tissue-like spectra, height and pressure effects, detector."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.schemas import SimTruth
from services.spectro import optics
from services.spectro.config import SimSpectrometerConfig
from services.spectro.scenarios import CalibratedSim, calibrated_sim
from services.spectro.sim import SimSpectrometer


def _local_minima(wl: np.ndarray, mu: np.ndarray, lo: float, hi: float) -> np.ndarray:
    sel = (wl >= lo) & (wl <= hi)
    w, m = wl[sel], mu[sel]
    is_min = (m[1:-1] < m[:-2]) & (m[1:-1] <= m[2:])
    return w[1:-1][is_min]


def _contrast(wl: np.ndarray, mu: np.ndarray) -> float:
    at = lambda nm: float(np.interp(nm, wl, mu))  # noqa: E731
    return 1.0 - 0.5 * (at(542.0) + at(576.0)) / at(560.0)


def _mu(cs: CalibratedSim, sid: str, h: float = 0.0, f: float = 0.0, xy=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    p = cs.spectrum(sid, h, f, xy)
    return p.wavelength_nm, p.mu_drs[0]


def test_oxygenated_samples_show_hbo2_dips_at_542_and_576(ideal):
    oxy_liver = replace(optics.SAMPLES["lamb_liver"], sto2=0.7)  # in vivo saturation
    ideal.sim.model.set_model("oxy_liver", oxy_liver)
    try:
        for sid in ("rump_steak", "oxy_liver"):
            wl, mu = _mu(ideal, sid)
            minima = _local_minima(wl, mu, 520.0, 600.0)
            assert any(abs(m - 542) <= 5 for m in minima), (sid, minima)
            assert any(abs(m - 576) <= 5 for m in minima), (sid, minima)
            assert _contrast(wl, mu) > 0.1
    finally:
        ideal.sim.model.models.pop("oxy_liver")


def test_deoxygenated_liver_shows_one_broad_band_near_555(ideal):
    deoxy = replace(optics.SAMPLES["lamb_liver"], sto2=0.0)
    ideal.sim.model.set_model("deoxy_liver", deoxy)
    try:
        wl, mu = _mu(ideal, "deoxy_liver")
    finally:
        ideal.sim.model.models.pop("deoxy_liver")
    minima = _local_minima(wl, mu, 525.0, 595.0)
    assert len(minima) == 1 and 545 <= minima[0] <= 565, minima


@pytest.mark.parametrize("sid", ["liver_phantom", "stomach_phantom"])
def test_silicone_phantoms_show_no_haemoglobin_bands(ideal, sid):
    """No dip where haemoglobin's bands are (535–600 nm). Below, where the pigment's absorption
    levels off while scattering keeps falling with wavelength, the Monte Carlo reflectance at
    the probe's 1 mm (which rises with mu_s' faster than diffusion theory's) has one shallow,
    broad minimum (~4 % over 60 nm): at most one, and no band contrast."""
    wl, mu = _mu(ideal, sid)
    assert len(_local_minima(wl, mu, 535.0, 600.0)) == 0
    minima = _local_minima(wl, mu, 500.0, 620.0)
    assert len(minima) == 0 or np.ptp(minima) < 5.0, minima  # one broad minimum (pixels of its flat bottom)
    assert _contrast(wl, mu) < 0.01
    blood_wl, blood_mu = _mu(ideal, "rump_steak")
    assert _contrast(blood_wl, blood_mu) > 10 * max(_contrast(wl, mu), 1e-3)


def test_lifting_the_probe_raises_then_lowers_intensity_and_dilutes_the_bands(ideal):
    mu_i = {h: ideal.spectrum("rump_steak", h).intensity[0] for h in (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)}
    assert mu_i[1.0] > mu_i[0.0], "specular reflection and short paths brighten a small gap"
    assert mu_i[1.0] > mu_i[2.0] > mu_i[5.0] > mu_i[10.0] > mu_i[20.0], "collection falls with height"
    c0 = _contrast(*_mu(ideal, "rump_steak", 0.0))
    c1 = _contrast(*_mu(ideal, "rump_steak", 1.0))
    assert c1 < 0.6 * c0, "the flat specular part dilutes the haemoglobin contrast"


def test_steady_pressure_pushes_blood_out_saturating(ideal):
    forces = (0.0, 0.05, 0.2, 1.0, 3.0)
    mu_i = [ideal.spectrum("lamb_liver", -0.5, f).intensity[0] for f in forces]
    assert all(b > a for a, b in zip(mu_i, mu_i[1:-1], strict=False)), mu_i
    assert (mu_i[4] - mu_i[3]) < 0.2 * (mu_i[1] - mu_i[0] + mu_i[2] - mu_i[1]), "response saturates"
    c_free = _contrast(*_mu(ideal, "rump_steak", -0.5, 0.0))
    c_pressed = _contrast(*_mu(ideal, "rump_steak", -0.5, 1.0))
    assert c_pressed < c_free


def _truth(t_s: float, force: float, sid: str = "lamb_liver") -> SimTruth:
    return SimTruth(int(round(t_s * 1e9)), 0, [0, 0], [0, 0], [0, 0, 0], [0, 0, 0], -0.5, force, True, sid, [0, 0])


def test_pressure_response_lags_with_its_time_constant_on_robot_time():
    sim = SimSpectrometer(SimSpectrometerConfig(noise=False))
    resp = optics.SAMPLES["lamb_liver"].pressure
    force = 0.3
    target = 1 - math.exp(-force / (math.pi * 3.175**2) * 1000 / resp.p0_kpa)
    sim.update_truth(_truth(0.0, force))
    for k in range(1, 31):  # 30 Hz for tau_press
        sim.update_truth(_truth(k * resp.tau_press_s / 30, force))
    assert sim.pressure.s == pytest.approx(target * (1 - math.exp(-1)), rel=1e-6)
    for k in range(1, 301):  # settle
        sim.update_truth(_truth(resp.tau_press_s + k * 0.1, force))
    s_hold = sim.pressure.s
    t0 = resp.tau_press_s + 30.0
    sim.update_truth(_truth(t0, 0.0))
    sim.update_truth(_truth(t0 + resp.tau_press_s, 0.0))
    released = 1 - sim.pressure.s / s_hold
    assert released == pytest.approx(1 - math.exp(-resp.tau_press_s / resp.tau_release_s), rel=1e-6)
    assert released < 1 - math.exp(-1), "release (blood refill) is slower than pressing"


def test_same_stamps_give_the_same_state_whatever_the_call_pacing():
    a = SimSpectrometer(SimSpectrometerConfig(noise=False))
    b = SimSpectrometer(SimSpectrometerConfig(noise=False))
    times = np.arange(0, 5, 1 / 30)
    for t in times:
        a.update_truth(_truth(float(t), 0.4 if t > 1 else 0.0))
    for t in times[::3]:  # a slower twin publishes fewer truth messages at the same stamps
        b.update_truth(_truth(float(t), 0.4 if t > 1 else 0.0))
    assert a.pressure.s == pytest.approx(b.pressure.s, abs=0.02)


def test_spatial_variation_is_smooth_deterministic_and_seeded(ideal):
    wl, here = _mu(ideal, "rump_steak", xy=(3.0, -2.0))
    _, again = _mu(ideal, "rump_steak", xy=(3.0, -2.0))
    _, there = _mu(ideal, "rump_steak", xy=(-9.0, 7.0))
    np.testing.assert_array_equal(here, again)
    assert np.abs(here - there).max() > 1e-3
    other_seed = calibrated_sim(5, noise=False)
    _, seeded = _mu(other_seed, "rump_steak", xy=(3.0, -2.0))
    assert np.abs(here - seeded).max() > 1e-4
    same_seed = calibrated_sim(0, noise=False)
    np.testing.assert_allclose(_mu(same_seed, "rump_steak", xy=(3.0, -2.0))[1], here)


def test_phantoms_vary_less_over_the_surface_than_animal_tissue(ideal):
    pts = np.random.default_rng(1).uniform(-15, 15, size=(25, 2))

    def spread(sid: str) -> float:
        fps = np.concatenate([ideal.spectrum(sid, 0.0, 0.0, tuple(p)).fingerprint for p in pts])
        return float(fps.std(axis=0).mean())

    assert spread("stomach_phantom") < spread("lamb_liver")
    assert spread("liver_phantom") < spread("lamb_liver")


def test_detector_saturates_at_full_scale_and_dark_is_the_offset():
    sim = SimSpectrometer(SimSpectrometerConfig(seed=2), integration_time_us=60000)
    with sim.reference_conditions("white"):
        white = sim.read_counts()
    assert white.max() == sim.info.max_counts
    with sim.reference_conditions("dark"):
        dark = np.stack([sim.read_counts() for _ in range(20)])
    cfg = sim.cfg
    expected = cfg.offset_counts + cfg.gain_counts_per_e * cfg.dark_current_e_per_s * 0.06
    assert abs(dark.mean() - expected) < 3 * cfg.offset_pattern_sigma_counts


def test_detector_noise_is_shot_plus_read_noise():
    sim = SimSpectrometer(SimSpectrometerConfig(seed=3))
    sim.set_contact("stomach_phantom", 0.0)
    shots = np.stack([sim.read_counts() for _ in range(200)])
    mean_e = sim.signal_e() + sim.cfg.dark_current_e_per_s * sim.integration_time_us() * 1e-6
    expected_var = sim.cfg.gain_counts_per_e**2 * mean_e + sim.cfg.read_noise_counts**2
    band = slice(400, 1000)
    ratio = shots[:, band].var(axis=0, ddof=1) / expected_var[band]
    assert 0.9 < ratio.mean() < 1.1


def test_first_read_after_an_integration_change_is_stale():
    sim = SimSpectrometer(SimSpectrometerConfig(noise=False), integration_time_us=10000)
    sim.set_contact("stomach_phantom", 0.0)
    at_10ms = sim.read_counts()
    sim.set_integration_time_us(20000)
    stale, fresh = sim.read_counts(), sim.read_counts()
    np.testing.assert_array_equal(stale, at_10ms)
    assert fresh[600] > stale[600] * 1.5


def test_probe_refuses_a_table_built_for_another_na():
    from common.errors import ConfigError
    from services.spectro.config import ProbeConfig
    from services.spectro.sim import ProbeOptics

    with pytest.raises(ConfigError, match="NA"):
        ProbeOptics(ProbeConfig(na=0.39))


def test_contact_reads_the_probe_face_table_and_a_gap_the_air_table():
    """In contact the diffuse light within the NA is the probe-face table's; a gap well beyond
    the 20 µm film is the air table's with the Fresnel loss of the light going in."""
    from services.spectro.config import ProbeConfig
    from services.spectro.sim import ProbeOptics

    probe = ProbeOptics(ProbeConfig())
    mua, musp = np.array([0.05, 0.5]), np.array([1.0, 1.0])
    area = math.pi * 0.2**2
    contact = probe.table.mean_reflectance_mm2("contact", probe.pair_distances_mm(0.0), mua, musp, na=True)
    assert np.allclose(probe.diffuse_fraction(0.0, mua, musp, 1.4), area * contact)
    air = probe.table.mean_reflectance_mm2("air", probe.pair_distances_mm(0.5), mua, musp, na=True)
    rf = optics.fresnel_normal(1.4)
    assert np.allclose(probe.diffuse_fraction(0.5, mua, musp, 1.4), area * (1 - rf) * air, rtol=1e-9)


def test_a_tissue_of_another_index_than_the_table_is_refused(ideal):
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="rebuild"):
        ideal.sim.model.set_model("glass_like", replace(optics.SAMPLES["lamb_liver"], n=1.5))
