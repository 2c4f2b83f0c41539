"""Kelvin force: the difference-form SPH gradient does not levitate the free surface.

A flat pool in a uniform vertical applied field H0 has, by the closed form, a uniform inner
field H0 / (1 + chi) (flat layer, normal field), hence grad(mu0 chi |H|^2 / 2) = 0 in the bulk:
no body force. A sum of phi (eq. 12's phi_j, or its symmetric variant phi_i + phi_j, measured here)
still produces a large force at the free surface (the surface artefact of dipole SPH); the
difference form we use should not.
"""
import numpy as np
import pytest

from ferro_art.engine.density import compute_density
from ferro_art.engine.kelvin_force import add_kelvin_force
from ferro_art.engine.simulation import Simulation

pytestmark = pytest.mark.gpu  # small scenes: also in the --arch vulkan CI subset (tests/README.md)


@pytest.fixture(scope="module")
def pool_in_uniform_field():
    d = {
        "version": 1,
        "container": {"size": [0.04, 0.04, 0.02]},
        "fluid": [{"min": [0, 0, 0], "max": [0.04, 0.04, 0.008]}],
        "particles": {"spacing": 0.002},
        "material": {"susceptibility": 1.0},
        "magnets": [{"type": "dipole", "position": [0.02, 0.02, -1.0], "strength": 1.0}],
    }
    sim = Simulation(d, arch="cpu")
    st = sim.magnetics
    H0 = 2.0e4
    st.h_ext.from_numpy(np.tile(np.array([0.0, 0.0, H0], np.float32), (sim.n, 1)))
    info = st.solver.solve(sim.p.x, sim.n, st.h_ext, sim.p.V0, 1.0, sim.p.spacing, method="krylov", tol=1e-6, max_iter=200)
    assert info["converged"]
    sim.p.neighbours()
    compute_density(sim.p)
    return sim, H0


def kelvin_acc(sim, symmetric):
    sim.p.a.fill(0.0)
    add_kelvin_force(sim.p, sim.magnetics.solver.H, 1.0, 1e9, int(symmetric))
    return sim.p.a.to_numpy()


def test_inner_field_of_a_flat_layer(pool_in_uniform_field):
    sim, H0 = pool_in_uniform_field
    x, H = sim.positions(), sim.magnetic_field()
    # the middle of the layer, away from the side walls: H0 / (1 + chi) within 10 % (a 4-layer
    # slab of 20 x 20 particles is not an infinite layer: its finite width raises the inner field)
    mid = np.all((x[:, :2] > 0.012) & (x[:, :2] < 0.028), axis=1) & (x[:, 2] > 0.002) & (x[:, 2] < 0.006)
    assert abs(np.median(H[mid, 2]) / (H0 / 2.0) - 1) < 0.10


def test_difference_form_does_not_levitate_the_surface(pool_in_uniform_field):
    sim, H0 = pool_in_uniform_field
    x = sim.positions()
    top = (x[:, 2] > 0.006) & np.all((x[:, :2] > 0.008) & (x[:, :2] < 0.032), axis=1)
    a_diff = kelvin_acc(sim, symmetric=False)[top, 2]
    a_sym = kelvin_acc(sim, symmetric=True)[top, 2]
    g = 9.81
    # measured (2 mm particles, H0 = 20 kA/m, chi = 1): difference form 0.075 g, symmetric form 3.9 g
    # (into the fluid: the spurious force is normal to the surface)
    assert np.mean(np.abs(a_diff)) < 0.1 * g, np.mean(np.abs(a_diff)) / g
    assert np.mean(np.abs(a_sym)) > 10 * np.mean(np.abs(a_diff))
