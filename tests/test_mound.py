"""The mound over a magnet follows the ferrohydrodynamic Bernoulli balance (issue 11 item 4).

Along the free surface of a resting linear ferrofluid h - mu0 (Mbar H + M_n^2 / 2) / (rho g) is
constant (Rosensweig, Ferrohydrodynamics: the Bernoulli equation with the magnetic normal traction;
Mbar H = chi H^2 / 2, H and M = chi H inside the fluid, M_n normal to the surface). The scene
(tests/data/mound.toml) is a 12 mm trough over a dipole; after 1 s it is settled and 11 snapshots
over 0.5 s are averaged (ferro_art/report/mound.py: the height of a column is its top particle's
z, H is the solved field at that particle, normals from the mean height map).

Measured (2 CPU threads, ~40 s with the build): dh_sim 8.28 +- 0.26 mm against dh_pred 8.55 mm (ratio
0.969; 0.956 without the pressure gauge of kelvin_force.py, which took 2.4x the steps); the Mbar H term
alone predicts 2.4 mm. Before the normal traction was in
the Kelvin force (kelvin_force.py) the same scene settled at 4.2 mm against 11.9 (ratio 0.35): the
SPH body force alone makes only the Mbar H part (4.8 mm predicted there, ratio 0.87). The traction
is off by default (the preset key magnetization.normal_traction: with it the SPH surface also goes
Rosensweig-unstable above onset); the scene turns it on.
"""
from pathlib import Path

import numpy as np
import pytest

from ferro_art.engine.simulation import Simulation
from ferro_art.report.mound import measure

SCENE = Path(__file__).parent / "data" / "mound.toml"
SETTLE = 1.0  # s: the mound forms in ~0.3 s; after 1 s it drifts by < 0.2 mm (measured)
WINDOW, EVERY = 0.5, 0.05  # s: 11 snapshots
# Tolerance 25 % (the issue's). What it has to hold, measured on this scene:
# - where the balance is read: the difference-form Kelvin gradient of the top layer takes half of the
#   potential's slope (consistency sum 0.51 against 1.02 in the bulk), so the SPH's p = 0 level lies on
#   the top particles' centres; read half a spacing higher (the continuum surface, H scaled by the
#   applied field's change) the prediction is ~20 % lower (8.3 -> 6.8 mm). The test reads H at the
#   top particles, where the discrete balance sits.
# - the engine's traction takes M . up for M_n: on the rim's ~17 degree flank that is 0.4 Pa for 7.4,
#   +0.5 mm (6 %) on the mound it makes (dh_up 8.6 mm against dh_full 8.2).
# - noise: the DFSPH noise floor of a pool under ~40 g at the floor (v_rms ~ 2 cm/s) scatters the
#   mound by 0.2 mm between snapshots (2.5 %); the density solve's tolerance is 5e-4.
# With the pressure gauge (docs/physics.md 6.6) the ratio is 0.969 (0.956 without it): 10 % is about
# three times the snapshot scatter (3 %) away from it.
TOL = 0.10


@pytest.fixture(scope="module")
def settled():
    sim = Simulation(str(SCENE), arch="cpu")
    assert sim.magnetics.normal_traction  # magnetization.normal_traction in the scene (off by default)
    # plain steps (no max_dt): a step shortened to end exactly on a sampling time can be tiny, and the
    # DFSPH warm start carried from a tiny step into a normal one bursts (measured: KE 1e-5 -> 3e-2 J)
    while sim.time < SETTLE:
        sim.step()
    snaps, ke, t_next = [], [], sim.time
    while len(snaps) < round(WINDOW / EVERY) + 1:
        while sim.time < t_next:
            sim.step()
        snaps.append((sim.positions(), sim.magnetic_field()))
        ke.append(sim.kinetic_energy())
        t_next += EVERY
    return sim, snaps, np.array(ke)


def centre(cx, cy):  # the 4 x 8 columns over the dipole (x within 4 mm of it), 2 columns clear of the side walls
    return (np.abs(cx - 0.036) < 0.004) & (cy > 0.004) & (cy < 0.020)


def rim(cx, cy):  # 26-32 mm from the axis: 2-5 columns from the end walls
    return (np.abs(cx - 0.036) > 0.026) & (np.abs(cx - 0.036) < 0.032) & (cy > 0.004) & (cy < 0.020)


def test_the_pool_is_settled_and_the_balance_is_uncapped(settled):
    sim, snaps, ke = settled
    dx = sim.p.spacing
    half = len(snaps) // 2
    mat = sim.scene.material
    first = measure(snaps[:half], dx, sim.size, centre, rim, mat.susceptibility, mat.rest_density)
    second = measure(snaps[half:], dx, sim.size, centre, rim, mat.susceptibility, mat.rest_density)
    # at rest: the mound does not drift across the window (measured 8.3 / 8.1 mm) and the kinetic
    # energy is at the noise floor, not growing (measured ~9e-6 J both halves, v_rms ~ 2.7 cm/s)
    assert abs(first["dh_sim"] - second["dh_sim"]) < 0.25 * dx, (first["dh_sim"], second["dh_sim"])
    assert ke[half:].mean() < 2.0 * ke[:half].mean() and ke.mean() < 3e-5, ke
    # the Kelvin force never reaches its cap (a capped force is not a gradient: no Bernoulli balance);
    # and with the pressure gauge the largest non-pressure acceleration is the one near the surface (measured 6.5 g),
    # not the 40 g the pressure balances at the floor over the dipole (the time step follows it)
    a = np.linalg.norm(sim.p.a.to_numpy()[: sim.n], axis=1).max()
    assert a < 0.2 * sim.scene.magnetization.kelvin_force_max * 9.81, a / 9.81
    assert a < 10 * 9.81, a / 9.81
    assert sim.magnetics.unconverged == 0
    assert sim.clamped_worst <= 0.01 * sim.n


def test_mound_height_follows_the_ferrohydrodynamic_bernoulli_balance(settled):
    sim, snaps, _ = settled
    dx = sim.p.spacing
    mat = sim.scene.material
    m = measure(snaps, dx, sim.size, centre, rim, mat.susceptibility, mat.rest_density, up=sim.magnetics.up)
    sim_dh, pred = m["dh_sim"], m["dh_full"]
    msg = {k: round(m[k] * 1e3, 2) for k in ("dh_sim", "dh_sim_std", "dh_full", "dh_mbar", "dh_up")}
    # the mound is resolved: 4 spacings (measured 8.2 mm), 40x its scatter between snapshots (0.2 mm)
    assert pred >= 2 * dx and pred >= 10 * m["dh_sim_std"], msg
    assert abs(sim_dh - pred) <= TOL * pred, msg
    # and the traction is in: the Mbar H term alone (measured 2.3 mm) is 3.5x too small
    assert sim_dh > 2.0 * m["dh_mbar"], msg


def test_the_bulk_holds_the_ferrohydrostatic_balance_with_the_gauge_pressure(settled):
    """At rest p - phi + rho g z is constant in the bulk (phi the Kelvin potential with the traction
    term, p the pressure Simulation.pressures() reports: the solver's plus the part (phi - C)+ that
    the pressure gauge keeps out of it). Measured over 5 snapshots: its spread 16-20 Pa against the
    pressure's own 460 Pa (4 %); the solver's part alone 410 Pa. The gauge's ceiling C: ~200 J/m^3
    against the potential's 3,000 at the floor (93 % of it goes to the pressure)."""
    sim, _, _ = settled
    x, P = sim.positions(), sim.pressures()
    pot = sim.magnetics.potential_numpy()
    rho0 = sim.scene.material.rest_density
    bulk = (sim.densities() > 0.99 * rho0) & (sim.p.k.to_numpy()[: sim.n] > 0) & (x[:, 2] < x[:, 2].max() - 0.006)
    assert bulk.sum() > 0.5 * sim.n
    B = P - pot + rho0 * 9.81 * x[:, 2]
    # 15 %: 3.5x the measured 4 % (SPH pressure noise of a pool under ~40 g at the floor)
    assert B[bulk].std() < 0.15 * P[bulk].std(), (B[bulk].std(), P[bulk].std())
    cap = float(sim.magnetics.potential_cap[None])
    assert 0 < cap < 0.2 * pot.max(), (cap, pot.max())  # the gauge acted
    k_only = sim.pressure.pressure_ratio(sim.n) * rho0 - pot + rho0 * 9.81 * x[:, 2]
    assert k_only[bulk].std() > 0.5 * P[bulk].std()  # and the add-back is what makes the balance
