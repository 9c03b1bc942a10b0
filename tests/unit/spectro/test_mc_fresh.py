"""The shipped table against fresh Monte Carlo runs (pmcxcl on the CPU through POCL).

Each fresh run is at the physical mu_s' (no scaling), with its own seed, a random source point
per photon and the exact share of its exit circle on the detector face (no binning, no
interpolation, no pair quadrature): what the table's lookup, scaling and fibre averaging
must reproduce within the two estimates' statistical errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.spectro.mc_build import McSettings, fresh_fibre_average
from services.spectro.mc_table import DEFAULT_TABLE_PATH, ReflectanceTable, pair_distance_quantiles

#: mu_a* >= 0.02 here: paths beyond 100 transport mean free paths carry < 0.1 % of the light.
FAST = McSettings(n_out=1.46, box_star=20.0, depth_star=10.0, lmax_star=100.0)
PHOTONS = 150_000


@pytest.fixture(scope="module")
def table() -> ReflectanceTable:
    return ReflectanceTable.load(DEFAULT_TABLE_PATH)


@pytest.mark.parametrize("musp, seed", [(1.0, 901), (2.0, 902)])
def test_table_agrees_with_a_fresh_run_within_its_errors(table, musp, seed):
    mua = np.array([0.02, 0.1, 0.5])
    fresh = fresh_fibre_average(mua, musp, 0.2, 1.0, PHOTONS, seed, FAST, table.na)
    rho = pair_distance_quantiles(0.2, 1.0)
    ms = np.full_like(mua, musp)
    for na, got, err in ((False, fresh.r_all, fresh.r_all_sem), (True, fresh.r_na, fresh.r_na_sem)):
        want = table.mean_reflectance_mm2("contact", rho, mua, ms, na=na)
        table_rel = table.mean_relative_sem("contact", rho, mua, ms, na=na)
        rel = np.sqrt((err / got) ** 2 + table_rel**2)
        dev = want / got - 1.0
        # 3 sigma plus 1 % for the lookup's interpolation and the pair quadrature
        assert np.all(np.abs(dev) < 3.0 * rel + 0.01), (na, dev, rel)
        assert np.all(err / got < 0.1), err / got  # the check has teeth: errors of a few per cent


def test_another_geometry_agrees_too(table):
    """The table serves any fibre spacing (the CLI's --sds-mm): 2 mm, one fresh run."""
    mua = np.array([0.05])
    far = fresh_fibre_average(mua, 1.0, 0.2, 2.0, 50_000, 904, FAST, table.na)
    want = table.mean_reflectance_mm2("contact", pair_distance_quantiles(0.2, 2.0), mua, np.ones(1))[0]
    assert math.isclose(far.r_all[0], want, rel_tol=3 * far.r_all_sem[0] / far.r_all[0] + 0.02)


def test_build_lut_writes_a_table_the_model_reads(tmp_path):
    """``drs spectro build-lut`` end to end, with few photons (the shipped table used 1.5e6 + 5e5)."""
    from drs_scan.cli import main

    out = tmp_path / "lut.npz"
    assert main(["spectro", "build-lut", "--contact-photons", "6000", "--air-photons", "4000", "--batches", "2",
                 "--out", str(out)]) == 0
    small = ReflectanceTable.load(out)
    assert small.meta["boundaries"]["contact"]["photons"] == 6000 and small.meta["boundaries"]["air"]["batches"] == 2
    rho = pair_distance_quantiles(0.2, 1.0)
    r = small.mean_reflectance_mm2("contact", rho, np.array([0.02, 0.5]), np.ones(2))
    assert r[0] > r[1] > 0
