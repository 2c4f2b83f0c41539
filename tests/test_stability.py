"""Stress cases (presets/stress): bounded, finite, contained; the adaptive step shrinks a too-large
max_dt; a refused case names the key; the CLI report writes its table and exit code."""
import argparse
import csv
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from ferro_art.report import stability
from ferro_art.report.stability import run_case

STRESS = Path(__file__).resolve().parents[1] / "presets" / "stress"
STEPS = 30  # few steps: the first steps are where a stiff case blows up (viscosity_x1000 did at step 4)


@pytest.mark.parametrize(
    "case", ["viscosity_x1000", "surface_tension_x100", "zero_gravity", "magnet_inside_fluid", "chi_10", "filled_to_brim"]
)
def test_stress_case_stays_within_its_bounds(case):
    r = run_case(STRESS / f"{case}.toml", steps=STEPS, arch="cpu")
    assert r.status == "ok", r.reason
    assert r.steps == STEPS
    assert math.isfinite(r.max_speed) and r.max_speed <= r.speed_bound
    # no energy from nowhere (bound stated in stability.py: PE released + surface energy + 2 %, or the
    # capped magnetic work M (a_cap + g) L)
    assert r.max_ke <= r.energy_bound
    assert r.max_compression <= stability.COMPRESSION_BOUND
    eps = 1e-9 * r.dt_max  # the mean of equal dts may round below their value
    assert 0 < r.dt_min <= r.dt_mean + eps and r.dt_mean <= r.dt_max + eps and r.dt_max <= r.requested_max_dt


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
    r = run_case(STRESS / "one_particle.toml", steps=60, arch="cpu")  # 60 steps: it lands on the floor
    assert r.status == "ok", r.reason


def test_coincident_particles_stay_finite_and_together():
    r = run_case(STRESS / "coincident_particles.toml", steps=60, arch="cpu")
    assert r.status == "ok", r.reason
    assert r.n == 2 and np.isfinite([r.max_speed, r.max_ke, r.max_density_error]).all()
    # two particles on one spot fall as one: kinetic energy of two free-falling particles at most
    # (mass 2 m, fallen at most the 15 mm to the floor)
    m = 1200.0 * 0.002**3
    assert r.max_ke <= 2 * m * 9.81 * 0.015 * 1.02


def test_too_large_max_dt_is_reduced_by_the_adaptive_step():
    r = run_case(STRESS / "max_dt_x100.toml", steps=STEPS, arch="cpu")
    assert r.status == "ok", r.reason
    assert r.requested_max_dt == pytest.approx(0.2)
    assert "max_dt" not in r.dt_limits  # some physical limit set every step
    # every particle feels at least ~g, so the acceleration limit 0.25 sqrt(h / g) bounds dt
    # (5 % slack: surface particles whose other forces partly cancel gravity)
    h = 2 * 0.002
    assert r.dt_max <= 0.25 * math.sqrt(h / 9.81) * 1.05
    assert r.dt_max < 0.05 * r.requested_max_dt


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
    ~50x the kinetic energy gravity released; the density solve now removes at most 0.2 rho0 per step."""
    r = run_case(STRESS / "overlapping_blocks.toml", steps=20, arch="cpu")
    assert r.steps == 20 and math.isfinite(r.max_speed)
    assert r.max_ke <= r.energy_bound  # no energy from nowhere, from the first step on
    assert r.max_speed < 1.0  # measured 0.35 m/s with the cap (3.4 m/s without)
