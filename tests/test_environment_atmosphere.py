"""Exponential atmosphere (Vallado Table 8-4): continuity, monotonicity, table values, eclipse halving."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.environment import precompute
from testbed.environment.atmosphere import ATMOSPHERE_TABLE, R_EARTH_M, altitude_m, density_kg_m3
from testbed.scenario import EnvironmentConfig, thesis

# Each band's scale height is fitted to the next band's ρ0, so the density is continuous at the edges up to
# the 4-significant-figure rounding of the printed ρ0 and H: measured ≤ 0.02 % at every edge except 25 km
# (0.14 %: the 0–25 km band's H is not fitted to 25 km).
EDGE_REL_TOL = 2e-3
EDGE_REL_TOL_ABOVE_25KM = 2e-4


def test_table_values_at_base_altitudes():
    for h0, rho0, _ in ATMOSPHERE_TABLE:
        assert density_kg_m3(h0 * 1e3) == pytest.approx(rho0, rel=1e-12)
    assert density_kg_m3(500e3) == pytest.approx(6.967e-13)


def test_continuous_at_band_edges():
    for h0, rho0, _ in ATMOSPHERE_TABLE[1:]:
        below = float(density_kg_m3(h0 * 1e3 - 1e-6))
        rel = abs(below - rho0) / rho0
        assert rel < (EDGE_REL_TOL if h0 == 25.0 else EDGE_REL_TOL_ABOVE_25KM), (h0, rel)


def test_monotone_decreasing():
    h = np.linspace(0.0, 1500e3, 150001)
    rho = density_kg_m3(h)
    assert np.all(np.diff(rho) < 0.0)
    assert rho[-1] > 0.0


def test_altitude_spherical_earth_and_bad_altitudes():
    r = np.array([[R_EARTH_M + 500e3, 0.0, 0.0], [0.0, 0.0, -(R_EARTH_M + 1.0)]])
    np.testing.assert_allclose(altitude_m(r), [500e3, 1.0])
    with pytest.raises(ValueError, match=r"atmosphere\.altitude_m: must be finite and >= 0"):
        density_kg_m3(np.array([100.0, -5.0]))
    with pytest.raises(ValueError, match=r"atmosphere\.altitude_m"):
        density_kg_m3(np.nan)


def test_density_halved_in_eclipse_when_configured():
    env = precompute(thesis())
    full = density_kg_m3(env.altitude_m)
    np.testing.assert_allclose(env.density_kg_m3[env.eclipse], 0.5 * full[env.eclipse], rtol=1e-15)
    np.testing.assert_allclose(env.density_kg_m3[~env.eclipse], full[~env.eclipse], rtol=1e-15)
    s = thesis().replace(environment=EnvironmentConfig(halve_density_in_eclipse=False))
    np.testing.assert_allclose(precompute(s).density_kg_m3, full, rtol=1e-15)
    # ~497 km: 7e-13 to 8e-13 kg/m³ in sunlight
    assert 5e-13 < full.min() and full.max() < 1e-12
