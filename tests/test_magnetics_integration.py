"""Magnetics inside the simulation: the fluid is pulled toward the magnet; stiff cases stay finite;
a scene without magnets never touches the magnetics modules."""
import subprocess
import sys

import numpy as np

from ferro_art.engine.simulation import Simulation


def pool_with_magnet(strength, z=-0.004, chi=1.0, method="krylov", kind="dipole"):
    return {
        "version": 1,
        "container": {"size": [0.03, 0.03, 0.03]},
        "fluid": [{"min": [0, 0, 0], "max": [0.03, 0.03, 0.006]}],
        "particles": {"spacing": 0.002},
        "material": {"viscosity": 2e-5, "susceptibility": chi},
        "magnets": [{"type": kind, "position": [0.015, 0.015, z], "strength": strength}],
        "magnetization": {"method": method},
    }


def heights(sim):
    x = sim.positions()
    r = np.linalg.norm(x[:, :2] - 0.015, axis=1)
    top = lambda m: np.percentile(x[m, 2], 95)  # noqa: E731
    return top(r < 0.004), top(r > 0.011)


def test_strong_magnet_below_raises_the_fluid_above_it():
    sim = Simulation(pool_with_magnet(strength=1.0), arch="cpu")
    c0, e0 = heights(sim)
    sim.advance(0.3)
    c, e = heights(sim)
    # Kelvin force points to the stronger field: fluid heaps over the magnet (by > one spacing)
    assert c - e > 0.002, (c, e)
    assert np.isfinite(sim.positions()).all()
    H = sim.magnetic_field()
    assert H.shape == (sim.n, 3) and np.isfinite(H).all()
    # the field points along the dipole (up) above it
    assert np.median(H[:, 2]) > 0
    # the Kelvin force presses the pool onto the floor: the walls' pressure holds it, the clamp
    # behind them catches at most 1 % in any step (measured: none)
    assert sim.clamped_worst <= 0.01 * sim.n, sim.clamped_worst


def test_no_magnet_no_force():
    d = pool_with_magnet(strength=1.0)
    d["magnets"] = []
    sim = Simulation(d, arch="cpu")
    sim.advance(0.3)
    c, e = heights(sim)
    assert abs(c - e) < 0.001  # flat to a half spacing
    assert sim.magnetics is None and sim.magnetic_field() is None


def test_magnet_touching_the_wall_with_chi_10_stays_finite():
    # magnet centre 1 mm under the floor, chi = 10, a bar at 10x the default strength
    sim = Simulation(pool_with_magnet(strength=500.0, z=-0.001, chi=10.0, kind="bar"), arch="cpu")
    sim.advance(0.05)
    assert np.isfinite(sim.positions()).all() and np.isfinite(sim.velocities()).all()
    x = sim.positions()
    assert (x >= 0).all() and (x <= 0.03).all()
    assert np.isfinite(sim.magnetic_field()).all()
    # up to 200 g of Kelvin force (the default cap) into the floor: the clamp catches a few (measured 8 of 675)
    assert sim.clamped_worst <= 0.03 * sim.n, sim.clamped_worst


def test_scene_without_magnets_never_imports_magnetics():
    code = (
        "import sys, ferro_art\n"
        "sim = ferro_art.Simulation({'version': 1, 'container': {'size': [0.02]*3},"
        " 'fluid': [{'min': [0,0,0], 'max': [0.02,0.02,0.006]}], 'particles': {'spacing': 0.002}}, arch='cpu')\n"
        "sim.advance(0.01)\n"
        "bad = [m for m in sys.modules if m.startswith(('ferro_art.engine.magnet', 'ferro_art.engine.kelvin',"
        " 'ferro_art.render', 'ferro_art.spikes', 'ferro_art.io'))]\n"
        "print('LOADED', bad)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "LOADED []" in r.stdout, r.stdout
