"""The health monitor (engine/health.py): bounds from the scene, each warning once, and `simulate` /
`render` that say when a run goes wrong (and stop with exit code 3 under --strict, keeping the frames).

The stiff cases are test data (tests/data/stiff), not shipped presets: a pool with surface tension at
the schema's top value, and a fixed-point magnetization solve at chi = 10 that diverges. Before the
monitor both ran to exit 0 without a word while the pool hit the lid.
"""
import math
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ferro_art.engine.health import (SPEED_FLOOR, SPEED_SAFETY, UNCONVERGED_SOLVES, HealthMonitor, health_bounds,
                                     min_free_area)
from ferro_art.scene import load_preset

ROOT = Path(__file__).resolve().parents[1]
STIFF = Path(__file__).resolve().parent / "data" / "stiff"
G = 9.81


def cli(*args):
    r = subprocess.run([sys.executable, "-m", "ferro_art.cli", *args, "--arch", "cpu"], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    return r.returncode, r.stderr


# ---- bounds -------------------------------------------------------------------------------------

def test_bounds_of_a_pool_are_free_fall_over_the_height():
    s = load_preset(ROOT / "presets" / "test_small.toml")  # 4 cm box, 12 mm pool, no magnet
    b = health_bounds(s)
    assert b.height == pytest.approx(0.04) and b.a_cap == 0
    # a pool across the floor is (nearly) the smallest free surface its volume can have: an edge
    # quarter-cylinder is 3 % smaller, so surface tension could release only sigma * 4.7e-5 m^2
    assert b.surface_release < 0.025 * 5e-5
    assert b.speed == pytest.approx(SPEED_SAFETY * math.sqrt(2 * G * 0.04), rel=1e-3)  # 3.54 m/s
    m = 1200 * 0.002**3 * 20 * 20 * 6
    assert b.mass == pytest.approx(m)
    assert b.kinetic_energy == pytest.approx(2 * m * G * 0.04 + m * SPEED_FLOOR**2 / 2, rel=1e-3)


def test_bounds_with_a_magnet_add_the_kelvin_cap_over_the_box():
    b = health_bounds(load_preset(ROOT / "presets" / "stress" / "chi_10.toml"))
    a_cap = 200 * 9.81
    assert b.a_cap == pytest.approx(a_cap) and b.length == pytest.approx(0.03)
    assert b.speed == pytest.approx(SPEED_SAFETY * math.sqrt(2 * (G * 0.03 + a_cap * 0.03)), rel=1e-3)


def test_bounds_in_zero_gravity_come_from_the_surface_and_the_floor():
    b = health_bounds(load_preset(ROOT / "presets" / "stress" / "zero_gravity.toml"))
    # a 16 mm cube mid-box: its 6 faces are free; the smallest free surface of its volume in the box is a
    # corner eighth-sphere, (pi / 2) r^2 with (pi / 6) r^3 = V
    v = 0.016**3
    r = (6 * v / math.pi) ** (1 / 3)
    assert min_free_area(v, (0.03, 0.03, 0.03)) == pytest.approx(math.pi / 2 * r * r)
    assert b.surface_release == pytest.approx(0.025 * (6 * 0.016**2 - math.pi / 2 * r * r), rel=1e-3)
    assert b.height == 0 and b.speed == SPEED_FLOOR  # 4 x 0.097 m/s is below the floor


# ---- the monitor, on a stand-in for a Simulation (no Taichi) --------------------------------------

class FakeSim:
    def __init__(self, scene, magnets=False, every=1):
        self.scene, self.time, self.n = scene, 0.0, 4
        self.stats = SimpleNamespace(max_speed=0.0, magnetization_converged=True)
        self.v = np.zeros((self.n, 3))
        self.particle_mass = 1e-5
        self.magnetics = SimpleNamespace(unconverged=0, calls=0, cfg=SimpleNamespace(every=every),
                                         last_info={"reason": "diverged"}) if magnets else None

    def velocities(self):
        return self.v

    def step(self, converged=True):
        self.time += 0.001
        m = self.magnetics
        if m is not None:
            if m.calls % m.cfg.every == 0:  # a solve, as MagneticsStage.update_field
                self.stats.magnetization_converged = converged
                m.unconverged += not converged
            m.calls += 1


def test_monitor_warns_once_per_kind_with_time_value_and_bound():
    s = load_preset(ROOT / "presets" / "test_small.toml")
    seen = []
    mon = HealthMonitor(s, on_warning=seen.append)
    sim = FakeSim(s)
    for _ in range(3):
        sim.step()
        assert mon.check(sim) == []
    sim.step()
    sim.v[0] = (0.0, 0.0, 5.0)  # above 3.54 m/s
    new = mon.check(sim)
    assert [w.kind for w in new] == ["speed"] and seen == new
    w = new[0]
    assert w.time == pytest.approx(0.004) and w.value == pytest.approx(5.0) and w.bound == pytest.approx(mon.bounds.speed)
    assert "max speed 5 m/s above the bound 3.54 m/s" in str(w)
    sim.step()
    sim.v[:] = 9.0  # faster still, and now the kinetic energy too: only the new kind is reported
    assert [w.kind for w in mon.check(sim)] == []  # KE 0.5 * 4e-5 * 243 = 4.9e-3 J < 0.021 J
    sim.v[:] = 40.0
    assert [w.kind for w in mon.check(sim)] == ["kinetic_energy"]
    assert [w.kind for w in mon.warnings] == ["speed", "kinetic_energy"] and len(seen) == 2
    assert "2 warning(s): speed, kinetic_energy" in mon.summary()
    assert mon.stats()["ok"] is False and mon.stats()["warnings"][0]["kind"] == "speed"
    mon.reset()
    assert mon.ok and mon.warnings == []


def test_a_nan_speed_trips_the_speed_bound():
    s = load_preset(ROOT / "presets" / "test_small.toml")
    mon, sim = HealthMonitor(s), FakeSim(s)
    sim.step()
    sim.stats.max_speed = float("nan")
    assert [w.kind for w in mon.observe_step(sim)] == ["speed"]


@pytest.mark.parametrize("per_step", [True, False])
def test_monitor_counts_unconverged_solves_in_a_row(per_step):
    """Every 4th step solves; only UNCONVERGED_SOLVES failures in a row warn, a converged solve starts
    the count over. Observed after every step the count is exact; once per 'frame' of 8 steps it is
    the same here (every solve of a frame failed) or a lower bound."""
    s = load_preset(ROOT / "presets" / "stress" / "chi_10.toml")
    mon, sim = HealthMonitor(s), FakeSim(s, magnets=True, every=4)

    def run(steps, converged):
        out = []
        for k in range(steps):
            sim.step(converged)
            if per_step or k % 8 == 7:
                out += mon.observe_step(sim)
        return out

    assert run(4 * (UNCONVERGED_SOLVES - 1), converged=False) == []  # 9 failed solves
    assert run(8, converged=True) == [] and mon._run == 0
    assert run(4 * (UNCONVERGED_SOLVES - 1), converged=False) == []
    new = run(8, converged=False)
    assert [w.kind for w in new] == ["magnetization"] and new[0].value >= UNCONVERGED_SOLVES
    assert "diverged" in str(new[0]) and s.magnetization.method in str(new[0])


# ---- the commands ---------------------------------------------------------------------------------

def test_stiff_surface_tension_warns_once_and_strict_exits_3(tmp_path):
    """sigma = 100 N/m: the pool leaves the floor at 5 m/s in the first ms (today's code: 9-14 m/s at
    every frame, pressed against the lid, exit 0 without a word). Two frames: 1/30 s."""
    rc, err = cli("simulate", str(STIFF / "surface_tension_max.toml"), "--seconds", "0.034", "--fps", "30",
                  "--out", str(tmp_path / "a"))
    assert rc == 0, err[-2000:]
    warnings = [line for line in err.splitlines() if line.startswith("health warning")]
    assert len(warnings) == 2, err[-2000:]  # each kind once, though it stays above the bound all along
    assert "max speed" in warnings[0] and "kinetic energy" in warnings[1]
    assert "health: 2 warning(s): speed, kinetic_energy" in err
    assert len(list((tmp_path / "a").glob("frame_*.npz"))) == 2

    rc, err = cli("simulate", str(STIFF / "surface_tension_max.toml"), "--seconds", "0.034", "--fps", "30",
                  "--out", str(tmp_path / "b"), "--strict")
    assert rc == 3, err[-2000:]
    assert "simulation stopped: health warning" in err and "--strict" in err and "Traceback" not in err
    written = int(re.search(r"simulate: (\d+) frames written", err).group(1))
    assert written == len(list((tmp_path / "b").glob("frame_*.npz"))) == 1  # frame 0; it tripped in frame 1
    np.load(tmp_path / "b" / "frame_00000.npz")["positions"]  # complete


def test_diverging_fixed_point_magnetization_strict_exits_3(tmp_path):
    """chi = 10 with the paper's fixed point: every solve diverges (residual ~1e3); the capped Kelvin
    force keeps the state finite and the pool climbs to the lid at 1-1.7 m/s by t = 0.3 s (exit 0 before)."""
    rc, err = cli("simulate", str(STIFF / "chi_10_fixed_point.toml"), "--seconds", "0.1", "--out", str(tmp_path / "c"),
                  "--strict")
    assert rc == 3, err[-2000:]
    assert "unconverged magnetization solves in a row" in err and "fixed_point" in err, err[-2000:]
    assert "health: 1 warning(s): magnetization" in err


def test_healthy_preset_gets_no_warning(tmp_path):
    rc, err = cli("simulate", str(ROOT / "presets" / "test_small.toml"), "--seconds", "0.3", "--out", str(tmp_path / "d"),
                  "--strict")
    assert rc == 0, err[-2000:]
    assert "health warning" not in err and "health: ok" in err, err[-2000:]
    assert len(list((tmp_path / "d").glob("frame_*.npz"))) == 10


def test_strict_render_stops_and_leaves_a_playable_mp4(tmp_path):
    """The diverging solve trips after 10 steps (t ~ 0.02 s): at 240 fps in frame ~5. The render stops
    as on an interrupt: the MP4 is closed and holds the frames before it. (A small, plain render: the
    renderer's compile is most of the time.)"""
    import imageio_ffmpeg

    f = tmp_path / "chi.toml"
    f.write_text((STIFF / "chi_10_fixed_point.toml").read_text()
                 + "\n[render]\nwidth = 64\nheight = 48\ngrid = 16\naa = false\n[spikes]\nenabled = false\n")
    out = tmp_path / "r.mp4"
    rc, err = cli("render", str(f), "--frames", "30", "--fps", "240", "--out", str(out), "--strict")
    assert rc == 3, err[-2000:]
    assert "unconverged magnetization solves in a row" in err
    written = int(re.search(r"render: (\d+) frames written", err).group(1))
    assert 2 <= written < 30
    n, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == written
