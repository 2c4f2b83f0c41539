"""The time step follows what the fluid does (issue 21, item 1).

presets/live.toml has its magnet 12 mm under the pool's floor. At the floor the Kelvin acceleration
is ~25 g, and the pressure balances it. Before the pressure gauge (kelvin_force.py, docs/physics.md
6.6), that balanced force set every step through the acceleration limit `0.25 sqrt(h / a)`: 1.0 ms,
against the preset's max_dt of 3 ms. Only dropping the limit made the floor particles shake
(0.8-1.3 m/s, 12 clamped a step). With the gauge, the force left in the step is the one within h of
the surface, and the rest is pressure.

Measured here over 0.3-1.5 s (one run each, the same start): with the gauge, mean dt 2.07 ms
(min 1.69), v_max <= 0.09 m/s, the centre's top at 8.93 mm; without it, 1.01 ms, v_max <= 0.26
m/s, 8.92 mm. Nothing was clamped in either.
"""
from pathlib import Path

import numpy as np
import pytest

from ferro_art.engine.simulation import Simulation
from ferro_art.scene import load_preset

PRESET = Path(__file__).resolve().parents[1] / "presets" / "live.toml"


def window(sim, t0, t1):
    """Steps over [t0, t1] from a fresh start: their dts, the fastest particle, the centre's top."""
    sim.advance(t0)  # the first steps have no pressure yet, so no gauge: the limit acts there
    dts, vmax = [], 0.0
    while sim.time < t1:
        sim.step()
        dts.append(sim.stats.dt)
        vmax = max(vmax, sim.stats.max_speed)
    x = sim.positions()
    centre = np.linalg.norm(x[:, :2] - np.asarray(sim.scene.magnets[0].position[:2]), axis=1) < 0.004
    return np.array(dts), vmax, float(x[centre, 2].max())


def test_the_pressure_gauge_doubles_the_step_over_a_magnet_and_keeps_the_mound():
    scene = load_preset(PRESET)
    assert scene.magnetization.pressure_gauge  # the default
    off = load_preset(PRESET).to_dict()
    off["magnetization"]["pressure_gauge"] = False

    sim = Simulation(scene, arch="cpu")
    dt_on, v_on, z_on = window(sim, 0.3, 0.7)
    clamped_on = sim.clamped_worst
    sim.reset(load_preset(off))  # the same fields and kernels: only the gauge differs
    dt_off, v_off, z_off = window(sim, 0.3, 0.7)
    # the step: measured 2.07 against 1.01 ms (2.05x); 1.6x leaves room for another CPU's trajectory
    assert dt_on.mean() > 1.6 * dt_off.mean(), (dt_on.mean(), dt_off.mean())
    # the same flow: the gauge only moves force into the pressure. The mound over the magnet stands as
    # high (measured 8.93 / 8.92 mm; 0.5 mm = a quarter spacing, its scatter between snapshots ~0.2 mm)
    assert abs(z_on - z_off) < 0.5e-3, (z_on, z_off)
    # and quiet at the longer step: a few cm/s (measured <= 0.09 m/s; shaking floors reached 0.8-1.3)
    assert v_on < 0.2, v_on
    assert clamped_on == 0 and sim.magnetics.unconverged == 0


def test_the_net_acceleration_limit_puts_the_live_step_at_max_dt_with_the_same_pool():
    """Issue 21.1: with the gauge, the non-pressure force left near the surface (~6 g, balanced by the
    pressure: those particles' net acceleration is ~1 g) still set the step at ~2.1 ms. The limit now
    reads the acceleration the pressure has not balanced (timestep.py: the net one over the last step
    plus the force's change since, between gravity's and the non-pressure one). Measured over 0.3-1.5 s,
    one run each: dt mean 2.82 ms (median 3.0 = max_dt, 56 % of the steps) against 2.07; v_max 0.099
    m/s both; the centre's top (t > 1 s) 9.02 against 8.89 mm; nothing clamped. The other steps are
    the limit catching the floor particles over the magnet (k ~ 0.25 m^2/s^2), whose net acceleration
    grows over some 3 ms steps (10 -> 50 m/s^2) and falls back at ~2.3 ms."""
    scene = load_preset(PRESET)
    max_dt = scene.solver.max_dt
    sim = Simulation(scene, arch="cpu")
    assert sim.net_acceleration_limit  # the default
    dt_net, v_net, z_net = window(sim, 0.3, 0.7)
    clamped = sim.clamped_worst
    sim.reset()
    sim.net_acceleration_limit = False  # the non-pressure forces' limit alone, as before
    dt_f, v_f, z_f = window(sim, 0.3, 0.7)
    # the step sits at max_dt most of the time (measured over 0.3-1.5 s: median 3.0 ms, 56 % of the steps)
    assert np.median(dt_net) == pytest.approx(max_dt), np.median(dt_net)
    assert (dt_net >= max_dt * (1 - 1e-9)).mean() > 0.5, (dt_net >= max_dt * (1 - 1e-9)).mean()
    assert dt_net.mean() > 1.25 * dt_f.mean(), (dt_net.mean(), dt_f.mean())  # measured 1.36x
    # the same pool: as quiet (a 3x faster particle is what only dropping the limit gave) and the same
    # mound (0.5 mm: a quarter spacing; its scatter between snapshots ~0.2 mm)
    assert v_net < 0.2 and v_net < 2 * v_f, (v_net, v_f)
    assert abs(z_net - z_f) < 0.5e-3, (z_net, z_f)
    assert clamped == 0 and sim.clamped_worst == 0 and sim.magnetics.unconverged == 0
