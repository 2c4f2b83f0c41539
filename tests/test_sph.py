"""SPH engine against physics: rest density, hydrostatic pressure, energy, containment, determinism."""
import numpy as np
import pytest
import taichi as ti

import ferro_art
from ferro_art.engine import kernels
from ferro_art.engine.simulation import Simulation, SimulationError


def column(pressure="dfsph", st="none", **solver):
    """A deep narrow column (16 layers): deep enough that a band of particles lies more than one
    support radius from both the floor and the free surface, where hydrostatics can be read."""
    return {
        "version": 1,
        "container": {"size": [0.024, 0.024, 0.04]},
        "fluid": [{"min": [0, 0, 0], "max": [0.024, 0.024, 0.032]}],
        "particles": {"spacing": 0.002},
        "material": {"viscosity": 1e-5, "surface_tension_model": st},
        "solver": {"pressure": pressure, **solver},
    }


def test_cubic_kernel_taichi_matches_numpy_and_is_normalised():
    h = 0.004
    r = np.linspace(0, 1.2 * h, 97).astype(np.float32)
    out = ti.field(ti.f32, len(r))
    gout = ti.Vector.field(3, ti.f32, len(r))
    rf = ti.field(ti.f32, len(r))
    rf.from_numpy(r)

    @ti.kernel
    def ev():
        for i in range(r.shape[0]):
            out[i] = kernels.cubic(rf[i], h)
            gout[i] = kernels.cubic_grad(ti.Vector([rf[i], 0.0, 0.0]), h)

    ev()
    ref = kernels.cubic_np(r, h)
    assert np.allclose(out.to_numpy(), ref, rtol=1e-5, atol=1e-6 * ref.max())
    gref = kernels.cubic_grad_np(np.stack([r, 0 * r, 0 * r], 1), h)
    assert np.allclose(gout.to_numpy(), gref, rtol=1e-4, atol=1e-5 * np.abs(gref).max())
    # integral over R^3 = 1 (radial quadrature, 1e-4: trapezoid error at 4000 points)
    rr = np.linspace(0, h, 4001)
    assert abs(np.trapezoid(4 * np.pi * rr**2 * kernels.cubic_np(rr, h), rr) - 1) < 1e-4


@pytest.fixture(scope="module")
def settled_column():
    sim = Simulation(column(), arch="cpu")
    sim.advance(0.6)
    P, X, R = [], [], []
    while sim.time < 1.0:  # time average: a pressure solve leaves step-to-step noise
        sim.step()
        P.append(sim.pressures())
        X.append(sim.positions())
        R.append(sim.densities())
    return sim, np.mean(P, 0), np.mean(X, 0), np.mean(R, 0)


def test_still_column_density_within_1_percent(settled_column):
    sim, P, X, R = settled_column
    rho0 = sim.scene.material.rest_density
    top = np.percentile(X[:, 2], 99)
    inner = np.all((X[:, :2] > 0.004) & (X[:, :2] < 0.020), axis=1) & (X[:, 2] < top - 0.004)
    dev = R[inner] / rho0 - 1
    assert np.sqrt(np.mean(dev**2)) < 0.01
    assert abs(np.mean(dev)) < 0.01


def test_still_column_pressure_is_hydrostatic_within_5_percent(settled_column):
    sim, P, X, R = settled_column
    rho0, g = sim.scene.material.rest_density, 9.81
    top = np.percentile(X[:, 2], 99) + 0.5 * sim.p.spacing  # free surface: half a spacing above the top layer
    band = np.all((X[:, :2] > 0.005) & (X[:, :2] < 0.019), axis=1) & (X[:, 2] > 0.006) & (X[:, 2] < top - 0.006)
    slope, _ = np.polyfit(X[band, 2], P[band], 1)
    assert abs(-slope / (rho0 * g) - 1) < 0.05, -slope / (rho0 * g)
    ratio = np.median(P[band] / (rho0 * g * (top - X[band, 2])))
    assert abs(ratio - 1) < 0.05, ratio


def dam_break(pressure):
    # WCSPH stores elastic energy in a jittered lattice (~30 % of the potential energy at c = 12 m/s,
    # measured), which the energy bound below does not count: it starts from the plain lattice.
    return {
        "version": 1,
        "seed": 3,
        "container": {"size": [0.08, 0.03, 0.05]},
        "fluid": [{"min": [0, 0, 0], "max": [0.024, 0.03, 0.036]}],
        "particles": {"spacing": 0.003, "jitter": 0.05 if pressure == "dfsph" else 0.0},
        "material": {"viscosity": 1e-5},
        "solver": {"pressure": pressure, "stiffness": 20.0},
    }


@pytest.mark.parametrize("pressure", ["dfsph", "wcsph"])
def test_dam_break_contained_finite_and_no_energy_gain(pressure):
    sim = Simulation(dam_break(pressure), arch="cpu")
    pe0 = sim.potential_energy()
    size = np.asarray(sim.scene.container.size)
    worst = -np.inf  # the most kinetic energy above the potential energy released, over the frames
    for _ in range(12):
        sim.advance(1.0 / 30)
        x, v = sim.positions(), sim.velocities()
        assert np.isfinite(x).all() and np.isfinite(v).all()
        assert (x >= 0).all() and (x <= size).all(), "a particle left the container"
        worst = max(worst, sim.kinetic_energy() - (pe0 - sim.potential_energy()))
    # KE can never exceed the potential energy released (viscosity and the pressure solve only
    # remove energy); 1e-3 pe0 absorbs the settling of the initial lattice (its own small release)
    print(f"{pressure}: worst KE - PE released = {worst / pe0:.2e} pe0")
    assert worst <= 1e-3 * pe0, f"energy from nowhere: KE exceeded the PE released by {worst / pe0:.2e} pe0"
    assert sim.positions()[:, 0].max() > 0.05, "the column did not collapse"
    # the walls hold by pressure: the clamp behind them catches at most 1 % in any step (DFSPH,
    # measured 0.2 %); WCSPH takes the plain wall image (walls.py) and its impact on the far wall
    # pushes more particles into the clamp's margin (measured 2.8 %)
    bound = 0.01 if pressure == "dfsph" else 0.05
    assert sim.clamped_worst <= bound * sim.n, (sim.clamped_worst, sim.n)


def test_same_preset_and_seed_give_identical_runs():
    runs = []
    for _ in range(2):
        sim = Simulation(dam_break("dfsph"), arch="cpu")
        sim.advance(0.05)
        runs.append((sim.positions(), sim.velocities(), sim.steps))
    assert runs[0][2] == runs[1][2]
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_nan_stops_with_a_message():
    sim = Simulation(dam_break("dfsph"), arch="cpu")
    v = sim.p.v.to_numpy()
    v[5] = np.nan
    sim.p.v.from_numpy(v)
    with pytest.raises(SimulationError, match="NaN/Inf"):
        sim.step()


def test_read_outs_have_documented_shapes_and_units():
    sim = Simulation(dam_break("dfsph"), arch="cpu")
    dt = sim.step()
    n = sim.n
    assert sim.positions().shape == (n, 3) and sim.velocities().shape == (n, 3) and sim.densities().shape == (n,)
    # densities in kg/m^3 (the engine keeps rho / rho0): the block's bulk is at rest density after a
    # step (the median: a fifth of the block is free surface, short of neighbours; 5 % for the jitter)
    assert np.median(sim.densities()) == pytest.approx(sim.scene.material.rest_density, rel=0.05)
    assert 0 < dt <= sim.scene.solver.max_dt and sim.time == pytest.approx(dt, rel=1e-12)  # time is the steps'
    assert sim.magnetic_field() is None  # no magnets: no field, not zeros
    assert ferro_art.Simulation is Simulation  # the package's public face is the engine's class


def _sliver_burst(monkeypatch=None):
    """Kinetic energy of a settled pool before, and after a 10 us step followed by a full one."""
    sim = Simulation(column(), arch="cpu")
    sim.advance(0.3)
    before = sim.kinetic_energy()
    sim.step(max_dt=1e-5)  # a sliver: its k carries 1 / (1e-5 s)^2
    sim.step()
    sim.step()
    return before, sim.kinetic_energy()


def test_a_sliver_step_does_not_burst_the_next(monkeypatch):
    # two causes, both in pressure_dfsph: the sliver's density solve must remove only its share
    # dt / dt_prev of the density error (all of it in 10 us takes ~0.2 m/s), and its stiffness
    # k ~ error / dt^2, handed on as the warm start of a 100x longer step, must be scaled by
    # (dt_then / dt)^2 (DFSPH.warm_factor). Measured on this column: KE 5.9e-5 -> 4.3e-5 J with
    # both; 7.8e-4 J without the warm-start scaling, 0.17 J without the share, 7.9 J without either.
    before, after = _sliver_burst()
    assert after < 3.0 * before
    from ferro_art.engine import pressure_dfsph

    assert pressure_dfsph.DFSPH.warm_factor(1e-5, 1e-3, 2) == pytest.approx(1e-4)
    assert pressure_dfsph.DFSPH.warm_factor(1e-3, 1e-5, 2) == 1.0  # a shorter step keeps it
    assert pressure_dfsph.DFSPH.warm_factor(None, 1e-3, 1) == 1.0
