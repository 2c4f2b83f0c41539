"""Stress cases (presets/stress): within per-case bounds a few times what healthy runs reach, finite,
contained; a case that blows up fails; the adaptive step shrinks a too-large max_dt; a refused case
names the key; the CLI report writes its table and exit code."""
import argparse
import csv
import functools
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from ferro_art.report import stability
from ferro_art.report.stability import run_case

STRESS = Path(__file__).resolve().parents[1] / "presets" / "stress"
STIFF = Path(__file__).resolve().parent / "data" / "stiff"
STEPS = 60  # the first steps are where a stiff case blows up (viscosity_x1000 did at step 4); 60 also
# catches the magnet cases' first surge (magnet_inside_fluid peaks at step ~50)

G, DX, RHO0 = 9.81, 0.002, 1200.0  # every stress case: 9.81 m/s^2, 2 mm spacing, 1200 kg/m^3
A_CAP = 200 * G  # kelvin_force_max 200 g (the default) in every magnet case
DEPTH = 0.008  # m, the 3 cm pool of most cases
V_SETTLE = math.sqrt(2 * G * DX)  # 0.198 m/s: a lattice particle falls about one spacing before the pressure holds it
V_KELVIN = math.sqrt(2 * A_CAP * DEPTH)  # 5.6 m/s: the capped Kelvin acceleration acting over the pool depth


def v_capillary(sigma):
    """Taylor-Culick retraction speed of a sheet one spacing thick, sqrt(2 sigma / (rho0 dx)): how fast
    surface tension pulls in a corner or edge of the particle lattice."""
    return math.sqrt(2 * sigma / (RHO0 * DX))


def mass(r):
    return RHO0 * DX**3 * r.n


@functools.lru_cache(maxsize=None)
def run(case, steps=STEPS):
    """Each stress case is run once per session; several tests read its result. Cases of one shape share
    a Simulation, reset in place (the same numbers as a new one, measured; it saves the compiles)."""
    return run_case(STRESS / f"{case}.toml", steps=steps, arch="cpu", reuse=True)


# Per-case bounds on the max speed (m/s) and the max kinetic energy (J) over STEPS steps: within a few
# times (2-5x) what the healthy runs reach, from the physics of the case where it has a scale. Measured:
# the max over the 60 steps on commit 1b11790 (walls as a density map, 2 CPU cores); the boundary
# particles before it gave up to 4x more in the resting pools. A bound is a number or a function of
# the CaseResult r.
BOUNDS = {
    # resting pools (the lattice settles under its weight; v_settle = 0.198 m/s is the scale)
    # measured 0.067 m/s, 1.7e-6 J (chi = 10 pulls the pool down with at most 83 m/s^2, Krylov converged)
    "chi_10": (1.5 * V_SETTLE, 7e-6),
    # 0.160 m/s, 7.7e-6 J (no free surface: nothing but the settling moves it)
    "filled_to_brim": (2 * V_SETTLE, 3e-5),
    # 0.088 m/s, 1.1e-6 J (dt is set by the acceleration limit, <= 4.7 ms)
    "max_dt_x100": (1.5 * V_SETTLE, 5e-6),
    # nu = 5e-3: the settling is viscous, a spacing falls at v_visc = g dx^2 / nu = 7.8 mm/s (Stokes-like):
    # measured 3.7 mm/s, 5.8e-9 J
    "viscosity_x1000": (1.5 * G * DX**2 / 5e-3, 2e-8),
    # dt = 1.1 us: 60 steps are 69 us; the surface and floor layers move at ~2.5 g t (measured 1.72 mm/s,
    # 2.5e-9 J); KE <= M (2 g t)^2 / 2 (all of it at that speed)
    "wcsph_stiffness_x100": (lambda r: 6 * G * r.sim_time, lambda r: 0.5 * mass(r) * (2 * G * r.sim_time) ** 2),
    # free fall from z = 15 mm onto the floor: v <= sqrt(2 g z0) = 0.542 (measured 0.526: it stops on the
    # floor's wall layer), and exactly no energy from nowhere: KE <= M g z0 (measured 0.95 of it)
    "one_particle": (1.05 * math.sqrt(2 * G * 0.015), lambda r: mass(r) * G * 0.015),
    "coincident_particles": (1.05 * math.sqrt(2 * G * 0.015), lambda r: mass(r) * G * 0.015),
    # the density solve removes at most 0.2 rho0 per step (MAX_DECOMPRESSION), a velocity of 0.2 dx / dt
    # = 0.2 m/s at dt = 2 ms: measured 0.523 m/s, 2.6e-4 J; KE <= M (0.2 dx / dt)^2 = 5e-4 J
    "overlapping_blocks": (5 * 0.2 * DX / 0.002, lambda r: mass(r) * (0.2 * DX / 0.002) ** 2),
    # a 16 mm cube rounds off: v_capillary(0.025) = 0.144 m/s (measured 0.170); the energy a cube of side a
    # releases becoming a sphere, sigma (6 a^2 - 4 pi R^2) = 7.4e-6 J (measured 8.2e-6)
    "zero_gravity": (3 * v_capillary(0.025),
                     3 * 0.025 * (6 * 0.016**2 - 4 * math.pi * (3 * 0.016**3 / (4 * math.pi)) ** (2 / 3))),
    # sigma = 2.5: v_capillary = 1.44 m/s (measured 1.95); the flat lattice surface is not at rest under the
    # discrete model and gives off ~0.8 sigma A (A = 9e-4 m^2 free surface; measured 1.9e-3 J)
    "surface_tension_x100": (3 * v_capillary(2.5), 2 * 2.5 * 0.03 * 0.03),
    # magnets: poles in or under the pool, Kelvin force capped at 200 g. V_KELVIN (5.6 m/s) is the speed
    # the cap gives over the pool depth; a pole inside the pool or 100x strength pulls the fluid through
    # the pole and it overshoots (2x). KE: measured, no closed form (the cap binds near the poles only).
    # measured 3.22 m/s, 2.9e-3 J
    "magnet_inside_fluid": (2 * V_KELVIN, 1e-2),
    # 5.34 m/s, 7.1e-3 J
    "magnet_strength_x100": (2 * V_KELVIN, 3e-2),
    # 2.06 m/s, 5.4e-4 J
    "magnet_toggle_every_frame": (V_KELVIN, 2e-3),
    # 1.22 m/s, 1.5e-4 J
    "magnet_touching_container": (V_KELVIN, 6e-4),
}


def test_every_stress_case_has_bounds():
    cases = {p.stem for p in STRESS.glob("*.toml")} - {"max_dt_x1000_refused"}
    assert cases == set(BOUNDS)


@pytest.mark.parametrize("case", sorted(BOUNDS))
def test_stress_case_stays_within_its_bounds(case):
    r = run(case)
    assert r.status == "ok", r.reason  # finite, contained, compression, and the health monitor held
    assert r.steps == STEPS
    v_bound, ke_bound = (b(r) if callable(b) else b for b in BOUNDS[case])
    assert math.isfinite(r.max_speed) and r.max_speed <= v_bound, (r.max_speed, v_bound)
    assert r.max_ke <= ke_bound, (r.max_ke, ke_bound)
    # and within the report's / health monitor's bounds (looser: for any scene)
    assert r.max_speed <= r.speed_bound and r.max_ke <= r.energy_bound
    assert r.max_compression <= stability.COMPRESSION_BOUND
    # the clock: the simulated time is the steps' dts summed, from 0 (cases of one shape share a
    # Simulation, reset in place: a reset must restart it), each dt within the case's max_dt.
    # 1e-12: both sums are float64 in one order (60 terms of <= 2e-3 s: rounding ~1e-17 s)
    assert r.sim_time == pytest.approx(sum(r.dt_trace), rel=1e-12, abs=0) and r.dt_max <= r.requested_max_dt


def test_a_case_that_blows_up_fails():
    """Surface tension at the schema's top value (100 N/m) flings a 3 cm pool against the lid at 5-17 m/s
    within a few ms: the run stays finite, and the health bounds (4.25 m/s, 0.012 J here) fail it
    (measured: 0.013 J after the first step, 12 m/s within 60 steps)."""
    r = run_case(STIFF / "surface_tension_max.toml", steps=STEPS, arch="cpu")
    assert r.status == "failed" and "health warning" in r.reason, r.reason
    assert r.max_speed > 2 * r.speed_bound and r.max_ke > r.energy_bound


def test_one_particle_falls_freely_without_nan():
    """A lone particle has no neighbours: no pressure, viscosity or surface tension, so the symplectic
    Euler step (v += g dt; x += v dt) gives exactly z_n = z0 - g dt^2 n (n + 1) / 2 until the floor."""
    from ferro_art.engine.simulation import Simulation

    sim = Simulation(STRESS / "one_particle.toml", arch="cpu")
    z0 = float(sim.positions()[0, 2])
    dts = [sim.step() for _ in range(15)]
    dt = dts[0]
    assert np.allclose(dts, dt)  # no force changes: the same limit every step
    n = len(dts)
    expect = z0 - 9.81 * dt * dt * n * (n + 1) / 2
    assert expect > 0.004  # still above the floor's boundary layer: free flight
    # f32 positions of ~1e-2 m: 1e-6 m is ~100 ulp
    assert abs(float(sim.positions()[0, 2]) - expect) < 1e-6
    r = run("one_particle")  # 60 steps: it lands on the floor
    assert r.status == "ok", r.reason


def test_coincident_particles_stay_finite_and_together():
    r = run("coincident_particles")
    assert r.status == "ok", r.reason
    assert r.n == 2 and np.isfinite([r.max_speed, r.max_ke, r.max_density_error]).all()
    # two particles on one spot fall as one: kinetic energy of two free-falling particles at most
    # (mass 2 m, fallen at most the 15 mm to the floor)
    m = 1200.0 * 0.002**3
    assert r.max_ke <= 2 * m * 9.81 * 0.015 * 1.02


def test_too_large_max_dt_is_reduced_by_the_adaptive_step():
    r = run("max_dt_x100")
    assert r.status == "ok", r.reason
    assert r.requested_max_dt == pytest.approx(0.2)
    assert "max_dt" not in r.dt_limits  # some physical limit set every step
    # every particle feels at least ~g, so the acceleration limit 0.25 sqrt(h / g) bounds dt
    # (5 % slack: surface particles whose other forces partly cancel gravity): 5.3 ms, under 3 % of
    # the 0.2 s asked for
    h = 2 * 0.002
    assert r.dt_max <= 0.25 * math.sqrt(h / 9.81) * 1.05


def test_refused_case_names_the_key():
    r = run_case(STRESS / "max_dt_x1000_refused.toml", steps=STEPS, arch="cpu")
    assert r.status == "refused" and r.steps == 0
    assert "solver.max_dt" in r.reason and "out of range" in r.reason


def test_report_writes_table_and_fails_on_a_failing_case(tmp_path, capsys):
    d = tmp_path / "cases"
    d.mkdir()
    shutil.copy(STRESS / "one_particle.toml", d)
    shutil.copy(STRESS / "max_dt_x1000_refused.toml", d)
    ns = argparse.Namespace(preset_dir=str(d), out=str(tmp_path / "out"), steps=5, quick=False, arch="cpu")
    assert stability.run(ns) == 0  # a refused case is not a failure
    rows = list(csv.DictReader(open(tmp_path / "out" / "stability.csv")))
    assert {"case", "steps", "dt_min", "dt_mean", "max_speed", "max_density_error", "status", "reason"} <= set(rows[0])
    assert {r["case"]: r["status"] for r in rows} == {"one_particle": "ok", "max_dt_x1000_refused": "refused"}
    assert "ferro-art report stability" in (tmp_path / "out" / "stability.md").read_text()
    # stiff WCSPH needs dt ~ 1 us; with min_dt 1e-5 the engine stops cleanly: status failed, exit 1
    txt = (STRESS / "wcsph_stiffness_x100.toml").read_text().replace("[solver]\n", "[solver]\nmin_dt = 1e-5\n")
    (d / "wcsph_min_dt.toml").write_text(txt)
    assert stability.run(ns) == 1
    rows = {r["case"]: r for r in csv.DictReader(open(tmp_path / "out" / "stability.csv"))}
    assert rows["wcsph_min_dt"]["status"] == "failed" and "min_dt" in rows["wcsph_min_dt"]["reason"]


def test_overlapping_blocks_relax_without_a_burst():
    """Two interleaved blocks start at up to 2 rho0. Corrected in one step this burst at 3.4 m/s with
    ~50x the kinetic energy gravity released; the density solve now removes at most 0.2 rho0 per step,
    and the energy bound counts what that cap lets a compressed start give (report._decompression_energy)."""
    r = run("overlapping_blocks")
    assert r.steps == STEPS and math.isfinite(r.max_speed)
    assert r.max_ke <= r.energy_bound  # no energy from nowhere, from the first step on
    assert r.max_speed < 1.0  # measured 0.52 m/s with the cap (3.4 m/s without)
