"""The shipped Monte Carlo reflectance table: provenance, physics it must show, the CLI's model.

These read the table with numpy only (no Monte Carlo package); the fresh Monte Carlo runs that
check the table itself are in ``test_mc_fresh.py``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.spectro import optics
from services.spectro.mc_table import DEFAULT_TABLE_PATH, ReflectanceTable, TableError, pair_distance_quantiles
from services.spectro.probe_model import contact_reflectance


@pytest.fixture(scope="module")
def table() -> ReflectanceTable:
    return ReflectanceTable.load(DEFAULT_TABLE_PATH)


def test_table_records_how_it_was_made(table):
    meta = table.meta
    assert set(meta["boundaries"]) == {"contact", "air"}
    assert meta["na"] == 0.22 and meta["n_tissue"] == 1.4 and meta["g"] == 0.9
    for info in meta["boundaries"].values():
        assert info["photons"] >= 500_000 and info["batches"] >= 5 and info["seconds"] > 0
    assert meta["boundaries"]["contact"]["settings"]["n_out"] == 1.46
    assert meta["boundaries"]["air"]["settings"]["n_out"] == 1.0
    assert DEFAULT_TABLE_PATH.stat().st_size < 2_000_000  # shipped small


def test_missing_or_foreign_table_is_a_clear_error(tmp_path):
    with pytest.raises(TableError, match="build-lut"):
        ReflectanceTable.load(tmp_path / "none.npz")
    with np.load(DEFAULT_TABLE_PATH) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    meta["format"] = "other"
    with pytest.raises(TableError, match="format"):
        ReflectanceTable(arrays, meta)


def test_reflectance_falls_with_absorption_and_distance(table):
    rho = np.array([0.5, 1.0, 2.0, 4.0])
    mua = np.geomspace(0.005, 1.0, 9)
    for musp in (0.5, 1.0, 3.0):
        r = table.reflectance_mm2("contact", rho, mua, np.full_like(mua, musp))
        assert np.all(np.diff(r, axis=1) < 0), musp          # more absorption, less light
        assert np.all(np.diff(r, axis=0) < 0), musp          # further out, less light


def test_na_light_is_a_small_part_near_the_lambertian_share(table):
    rho = pair_distance_quantiles(0.2, 1.0)
    mua = np.array([0.01, 0.1, 1.0])
    for boundary, n_out in (("contact", 1.46), ("air", 1.0)):
        r_all = table.mean_reflectance_mm2(boundary, rho, mua, np.ones(3))
        r_na = table.mean_reflectance_mm2(boundary, rho, mua, np.ones(3), na=True)
        share = r_na / r_all
        lambertian = (0.22 / n_out) ** 2
        assert np.all((share > 0.7 * lambertian) & (share < 1.6 * lambertian)), (boundary, share)


def test_total_diffuse_reflectance_matches_the_diffusion_closed_form_at_weak_absorption(table):
    """Integrated over the surface, R gives the total diffuse reflectance; with weak absorption
    (most light back within the table's 15 transport mean free paths) it must match diffusion
    theory's ``Rd = a' / (1 + 2A(1 - a') + (1 + 2A/3) sqrt(3(1 - a')))`` (A from the boundary:
    3.25 for tissue against air, 1 for the nearly index-matched probe face)."""
    edges = np.concatenate([[0.0], np.geomspace(0.02, 15.0, 400)])
    mid = 0.5 * (edges[1:] + edges[:-1])
    ring = math.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    for boundary, n_rel in (("contact", 1.4 / 1.46), ("air", 1.4)):
        r_eff = max(optics.effective_reflection(n_rel), 0.0)
        a_coef = (1.0 + r_eff) / (1.0 - r_eff)
        for mua in (0.01, 0.02):
            total = float((table.r_star(boundary, mid, np.full_like(mid, mua)) * ring).sum())
            alb = 1.0 / (1.0 + mua)
            rd = alb / (1.0 + 2.0 * a_coef * (1.0 - alb) + (1.0 + 2.0 * a_coef / 3.0) * math.sqrt(3.0 * (1.0 - alb)))
            assert abs(total / rd - 1.0) < 0.06, (boundary, mua, total, rd)


def test_farrell_agrees_only_far_from_the_source_with_weak_absorption(table):
    """Diffusion theory (tissue against air, as Farrell assumes) holds at several transport mean
    free paths with mu_a << mu_s'; at the probe's 1 mm with strong absorption it does not."""
    rho = np.array([6.0, 8.0])
    mua = np.array([0.0005, 0.001, 0.002])
    mc = table.reflectance_mm2("air", rho, mua, np.ones(3))
    diffusion = optics.farrell_reflectance(rho, mua, np.ones(3), 1.4)
    assert np.all(np.abs(diffusion / mc - 1.0) < 0.12), diffusion / mc
    near = pair_distance_quantiles(0.2, 1.0)
    strong = np.array([0.02, 0.5])
    ratio = (optics.farrell_reflectance(near, strong, np.ones(2), 1.4).mean(0)
             / table.mean_reflectance_mm2("air", near, strong, np.ones(2)))
    assert ratio[1] / ratio[0] > 1.2, ratio  # diffusion makes the 0.5/0.02 contrast too weak


def test_contact_reflectance_reports_both_quantities():
    out = contact_reflectance(0.1, 1.0)
    area = math.pi * 0.2**2
    assert out["core_diameter_mm"] == pytest.approx(0.4) and out["sds_mm"] == 1.0
    assert 0.0 < out["collected_fraction"] < area * out["fibre_averaged_r_mm2"] * 0.1
    assert out["table"]["photons"] >= 500_000
    wider = contact_reflectance(0.1, 1.0, sds_mm=2.0)
    assert wider["fibre_averaged_r_mm2"] < out["fibre_averaged_r_mm2"]
    with pytest.raises(ValueError):
        contact_reflectance(-0.1, 1.0)
    with pytest.raises(ValueError):
        contact_reflectance(0.1, 1.0, core_diameter_mm=1.2, sds_mm=1.0)
