"""Surface tension against the Laplace pressure of a resting droplet, dp = 2 sigma / R."""
import numpy as np
import pytest

from ferro_art.engine.simulation import Simulation


@pytest.mark.parametrize("model", ["akinci2013", "paper"])
def test_droplet_laplace_pressure(model):
    sigma = 0.025
    d = {
        "version": 1,
        "container": {"size": [0.05, 0.05, 0.05]},
        "fluid": [{"min": [0.013] * 3, "max": [0.037] * 3}],
        "particles": {"spacing": 0.002},
        "material": {"viscosity": 2e-5, "surface_tension": sigma, "surface_tension_model": model},
        "solver": {"gravity": [0.0, 0.0, 0.0]},
    }
    sim = Simulation(d, arch="cpu")
    sim.advance(0.6)  # the cube rounds off
    ps, Rs = [], []
    while sim.time < 1.0:
        sim.advance(0.02)
        x = sim.positions()
        c = np.median(x, 0)
        r = np.linalg.norm(x - c, axis=1)
        body = r < 0.02  # the drop; beyond: spray stuck on the walls (the box is 25 mm from the centre)
        R = np.sqrt(5.0 / 3.0 * np.mean(r[body] ** 2))  # rms radius of a uniform ball is sqrt(3/5) R
        ps.append(sim.pressures()[r < 0.5 * R].mean())
        Rs.append(R)
    laplace = 2 * sigma / np.mean(Rs)
    # 35 %: a 1,728-particle droplet has pressure noise of ~10 % of a 3 Pa signal after averaging,
    # and the calibration constant itself was fitted on this set-up to ~10 %
    assert abs(np.mean(ps) / laplace - 1) < 0.35, (np.mean(ps), laplace)
    # and it is round: the cube's corners (at 1.73 x half-side) have been pulled in. akinci2013
    # sheds spray from the corners at t = 0 (measured 2.6 % of particles, stuck on the walls), the
    # paper's purely attractive model none; bound the spray at 5 %
    assert np.mean(~body) < 0.05
    assert np.percentile(r[body], 99) < 1.2 * np.mean(Rs), (np.percentile(r[body], 99), np.mean(Rs))


def _droplet(model, side, sigma=0.025, settle=0.6, until=1.0):
    """A cube of fluid of ``side`` in zero gravity rounds into a drop: (mean pressure in its inner half
    radius over [settle, until] s, its radius R from the rms distance to the centre)."""
    box = max(0.05, side + 0.026)  # at least 13 mm between the cube and the walls
    lo = (box - side) / 2
    d = {
        "version": 1,
        "container": {"size": [box] * 3},
        "fluid": [{"min": [lo] * 3, "max": [lo + side] * 3}],
        "particles": {"spacing": 0.002},
        "material": {"viscosity": 2e-5, "surface_tension": sigma, "surface_tension_model": model},
        "solver": {"gravity": [0.0, 0.0, 0.0]},
    }
    sim = Simulation(d, arch="cpu")
    sim.advance(settle)
    ps, Rs = [], []
    while sim.time < until:
        sim.advance(0.02)
        x = sim.positions()
        r = np.linalg.norm(x - np.median(x, 0), axis=1)
        body = r < 0.8 * side  # beyond: spray stuck on the walls
        R = np.sqrt(5.0 / 3.0 * np.mean(r[body] ** 2))
        ps.append(sim.pressures()[r < 0.5 * R].mean())
        Rs.append(R)
    return float(np.mean(ps)), float(np.mean(Rs))


@pytest.mark.parametrize("model, large, settle, until", [
    ("akinci2013", 0.032, 0.6, 1.0),
    # the paper model's drop pressure is steady (sd 3 %): a shorter run and a 28 mm cube show it
    pytest.param("paper", 0.028, 0.4, 0.6, marks=pytest.mark.xfail(strict=True, reason=(
        "measured: the paper's eq. 3 gives ~3.1-3.4 Pa inside drops of R = 9.8 to 20.1 mm alike (ratio "
        "0.53-0.63): a radius-independent offset of 2.9 Pa (the purely attractive cohesion's internal "
        "pressure, which the pressure solve carries) plus a curvature part ~10x weaker than 2 sigma / R; "
        "its calibration matches 2 sigma / R only at the fitted 24 mm drop"))),
])
def test_laplace_pressure_scales_as_sigma_over_r(model, large, settle, until):
    """Laplace: dp = 2 sigma / R, so two drops of radii R1 < R2 have p1 / p2 = R2 / R1. Checked on a
    16 mm and a 32 mm cube (R about 10 and 20 mm; the calibration was fitted on the 24 mm one between).

    Tolerance 25 %: the mean pressure of a drop scatters by ~10 % (it still oscillates: sd of the 20
    samples 15 % for the small drop, 8 % for the large one, correlated in time), so the ratio by ~15 %.
    Measured akinci2013: ratio 1.05 (6.70 Pa at R = 10.35 mm, 3.27 Pa at R = 20.27 mm; 1.00 with the
    boundary particles before the wall map). 25 % still tells 2 sigma / R from a pressure that does
    not depend on R (ratio 0.5 here), or from p = K + C / R with a bulk offset K above the large
    drop's own C / R2 (ratio (K R1 + C) / (K R2 + C) < 0.75 for R2 = 2 R1).
    """
    p1, r1 = _droplet(model, 0.016, settle=settle, until=until)
    p2, r2 = _droplet(model, large, settle=settle, until=until)
    assert r2 / r1 > 1.6, (r1, r2)  # two radii, a lever of ~1.8-2
    ratio = (p1 / p2) / (r2 / r1)
    offset = (p2 * r2 - p1 * r1) / (r2 - r1)  # K in p = K + C / R
    assert abs(ratio - 1) < 0.25, f"p1 {p1:.3f} Pa at R1 {r1 * 1e3:.2f} mm, p2 {p2:.3f} Pa at R2 {r2 * 1e3:.2f} mm: " \
        f"(p1/p2)/(R2/R1) = {ratio:.3f}; offset K = {offset:.2f} Pa"
