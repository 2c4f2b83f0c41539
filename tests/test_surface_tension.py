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
