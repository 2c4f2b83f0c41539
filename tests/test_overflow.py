"""No silent truncation (issue 22, item 7): a step whose neighbour lists overflow says so.

A compressed column (three lattices of the same block, shifted by fractions of a spacing: ~3x the
rest density, ~100 neighbours inside against a list of 80) is counted in the step's stats exactly as
a brute force over the positions the step's build saw; a still pool counts 0; the health monitor
warns with the count and the value of particles.max_neighbours that would hold the lists, and
`simulate --strict` stops there (exit 3). Nothing here depends on the trajectory: the counts are of
the first build, from the start positions.
"""
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ferro_art.engine.health import HealthMonitor, neighbour_advice
from ferro_art.engine.neighbours import MAX_NEIGHBOURS
from ferro_art.scene import load_preset

ROOT = Path(__file__).resolve().parents[1]
DX = 0.002

HEAD = """version = 1
name = "{name}"
seed = 3
[container]
size = [0.024, 0.024, 0.03]
[particles]
spacing = 0.002
jitter = 0.1
capacity = 1200
[material]
rest_density = 1200.0
viscosity = 1e-5
surface_tension = 0.025
[solver]
max_dt = 0.002
"""
BLOCK = "[[fluid]]\nmin = [{0}, {0}, {0}]\nmax = [{1}, {1}, {2}]\n"


def column_preset(tmp_path) -> Path:
    """Three 6 x 6 x 10 blocks, each shifted by 0, 0.35 and 0.65 spacings along the diagonal."""
    blocks = "".join(BLOCK.format(0.006 + o * DX, 0.018 + o * DX, 0.02 + o * DX) for o in (0.0, 0.35, 0.65))
    f = tmp_path / "column.toml"
    f.write_text(HEAD.format(name="compressed-column") + blocks)
    return f


def pool_preset(tmp_path) -> Path:
    f = tmp_path / "pool.toml"
    f.write_text(HEAD.format(name="still-pool") + BLOCK.format(0.0, 0.024, 0.008))
    return f


def brute_overflow(x, h, width=MAX_NEIGHBOURS):
    """(dropped, particles) of lists of ``width`` over positions x, as bounds (lo, hi): a pair within
    1e-5 h of the radius may round either way in float32."""
    d = np.sqrt(((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    sure, maybe = (d < h * (1 - 1e-5)).sum(1), (d < h * (1 + 1e-5)).sum(1)
    return sure, maybe


def test_compressed_column_counts_its_overflow_in_the_stats_and_a_still_pool_none(tmp_path):
    from ferro_art.engine.simulation import Simulation

    sim = Simulation(load_preset(column_preset(tmp_path)), arch="cpu")
    x0 = sim.positions()  # what the first step's build sees
    sure, maybe = brute_overflow(x0, sim.h)
    assert sure.max() > MAX_NEIGHBOURS and sure.min() < 40
    sim.step()
    st = sim.stats
    lo, hi = np.maximum(sure - MAX_NEIGHBOURS, 0).sum(), np.maximum(maybe - MAX_NEIGHBOURS, 0).sum()
    assert lo <= st.neighbour_overflow <= hi and st.neighbour_overflow > 1000, (st.neighbour_overflow, lo, hi)
    assert (sure > MAX_NEIGHBOURS).sum() <= st.neighbour_overflow_particles <= (maybe > MAX_NEIGHBOURS).sum()
    assert sure.max() <= st.neighbour_max <= maybe.max()
    assert sim.neighbour_overflow_steps == 1 and sim.neighbour_max_worst == st.neighbour_max
    assert sim.neighbour_overflow_worst == st.neighbour_overflow

    # the monitor after that step: one warning naming the count and what to set
    mon = HealthMonitor(sim.scene, n_particles=sim.n)
    new = mon.observe_step(sim)
    assert [w.kind for w in new] == ["neighbours"]
    w = new[0]
    assert w.value == st.neighbour_overflow and w.bound == MAX_NEIGHBOURS
    text = str(w)
    assert f"{st.neighbour_overflow} neighbours dropped" in text and "particles.max_neighbours = " in text
    want = int(re.search(r"set particles.max_neighbours = (\d+)", text).group(1))
    assert st.neighbour_max <= want <= 2 * st.neighbour_max and want % 16 == 0
    assert "neighbour lists overflowed in 1 step(s)" in mon.summary()
    assert mon.stats()["peaks"]["neighbour_max"] == st.neighbour_max

    # a still pool of the same shape (the same fields and kernels): nothing truncated, the counters
    # of the column gone with the reset
    sim.reset(load_preset(pool_preset(tmp_path)))
    assert sim.neighbour_overflow_steps == 0
    sure, _ = brute_overflow(sim.positions(), sim.h)
    assert sure.max() < 40
    mon.reset(sim.scene, n_particles=sim.n)
    for _ in range(5):
        sim.step()
        assert sim.stats.neighbour_overflow == sim.stats.neighbour_overflow_particles == sim.stats.neighbour_max == 0
        assert mon.observe_step(sim) == []
    assert sim.neighbour_overflow_steps == 0 and "neighbour" not in mon.summary()


class _Sim:
    """A stand-in with the Simulation's overflow stats and counters (no Taichi)."""

    def __init__(self, scene):
        self.scene, self.time = scene, 0.0
        self.stats = SimpleNamespace(max_speed=0.0, magnetization_converged=True, neighbour_overflow=0,
                                     neighbour_overflow_particles=0, neighbour_max=0)
        self.neighbour_overflow_steps = self.neighbour_overflow_worst = self.neighbour_max_worst = 0

    def step(self, dropped=0, particles=0, most=0):
        self.time += 0.001
        st = self.stats
        st.neighbour_overflow, st.neighbour_overflow_particles, st.neighbour_max = dropped, particles, most
        if dropped:
            self.neighbour_overflow_steps += 1
            self.neighbour_overflow_worst = max(self.neighbour_overflow_worst, dropped)
            self.neighbour_max_worst = max(self.neighbour_max_worst, most)


def test_a_monitor_that_looks_once_a_frame_sees_an_overflow_between_its_looks():
    """live checks once a frame: a step that overflowed in the middle of the frame, the last step
    clean, still warns (from the Simulation's counters since its reset), once."""
    s = load_preset(ROOT / "presets" / "test_small.toml")
    mon, sim = HealthMonitor(s), _Sim(s)
    sim.step()
    assert mon.observe_step(sim) == []
    sim.step(dropped=37, particles=5, most=95)
    sim.step()  # the frame's last step: clean
    new = mon.observe_step(sim)
    assert [w.kind for w in new] == ["neighbours"] and new[0].value == 37
    assert "1 step(s) since the last check" in str(new[0]) and "set particles.max_neighbours = 128" in str(new[0])
    sim.step(dropped=500, particles=40, most=120)
    assert mon.observe_step(sim) == []  # each kind once
    assert mon.observe_step(sim) == []  # a second look at the same step (offline: check() at a frame's end)
    assert mon.peaks.neighbour_overflow_steps == 2 and mon.peaks.neighbour_max == 120
    assert "the most 120 of 80" in mon.summary()


def test_the_advice_names_a_width_or_the_compression():
    assert neighbour_advice(81).startswith("set particles.max_neighbours = 112")
    assert neighbour_advice(102).startswith("set particles.max_neighbours = 128")
    far = neighbour_advice(1000)  # beyond the schema's 512: no width helps, the fluid is crushed
    assert "set particles" not in far and "compressed ~30" in far and "512" in far


def test_max_neighbours_is_a_schema_key_and_part_of_the_shape(tmp_path):
    from ferro_art.engine.simulation import _shape_diff, state_shape
    from ferro_art.scene import PresetError

    base = pool_preset(tmp_path)
    s80 = load_preset(base)
    assert s80.particles.max_neighbours == MAX_NEIGHBOURS
    assert "max_neighbours" not in dict(state_shape(s80))  # the default keeps the shapes of before
    f = tmp_path / "wide.toml"
    f.write_text(base.read_text().replace("capacity = 1200", "capacity = 1200\nmax_neighbours = 128"))
    s128 = load_preset(f)
    assert dict(state_shape(s128))["max_neighbours"] == 128
    assert _shape_diff(state_shape(s80), state_shape(s128)) == "max_neighbours: 80 -> 128"
    f.write_text(base.read_text().replace("capacity = 1200", "capacity = 1200\nmax_neighbours = 10"))
    with pytest.raises(PresetError, match="max_neighbours"):
        load_preset(f)


def test_strict_simulate_stops_on_an_overflow_and_says_what_to_change(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ferro_art.cli", "simulate", str(column_preset(tmp_path)), "--seconds", "0.034",
                        "--fps", "30", "--out", str(tmp_path / "out"), "--strict", "--arch", "cpu"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    err = r.stderr
    assert r.returncode == 3, err[-2000:]
    assert "simulation stopped: health warning" in err and "--strict" in err and "Traceback" not in err, err[-2000:]
    assert re.search(r"\d+ neighbours dropped from full lists \(particles.max_neighbours = 80\)", err), err[-2000:]
    assert "set particles.max_neighbours = " in err
    assert "health: 1 warning(s): neighbours" in err
