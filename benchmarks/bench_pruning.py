"""Leave out what a scene does not need: cost of the orchestration against plain SPH.

    python benchmarks/bench_pruning.py [--steps 200]

(a) `Simulation.step()` on a scene without magnets (the full product path), against
(b) the same SPH kernels called in a bare loop with the same dt sequence (no magnetics, no
    stats, no checks): "plain SPH".
(c) the same scene with one magnet (magnetization.method = "external"), for scale.
Runs alternate (a)/(b) in blocks to cancel drift in machine load; prints ms per step and
the ratio a/b (target: within 5 %).
"""
import argparse
import time

import numpy as np
import taichi as ti

from ferro_art.engine import backend
from ferro_art.engine.density import compute_density
from ferro_art.engine.boundary import CLAMP_MARGIN, drift_and_contain
from ferro_art.engine.integrate import clear_and_gravity
from ferro_art.engine.simulation import Simulation
from ferro_art.engine.surface_tension import add_akinci_surface_tension, compute_normals
from ferro_art.engine.viscosity import add_viscosity


def scene(magnet=False):
    d = {
        "version": 1,
        "container": {"size": [0.05, 0.05, 0.05]},
        "fluid": [{"min": [0, 0, 0], "max": [0.05, 0.05, 0.009]}],
        "particles": {"spacing": 0.0015},
        "solver": {"max_dt": 0.002},
    }
    if magnet:
        d["magnets"] = [{"type": "bar", "position": [0.025, 0.025, -0.02], "strength": 50.0}]
        d["magnetization"] = {"method": "external"}
    return d


def plain_step(sim, dt):
    p = sim.p
    p.neighbours()
    compute_density(p)
    sim.pressure.compute_factor()
    sim.pressure.divergence_solve(dt)
    clear_and_gravity(p, sim.gravity)
    add_viscosity(p, sim.scene.material.viscosity)
    compute_normals(p)
    add_akinci_surface_tension(p, sim.scene.material.surface_tension)
    sim.pressure.advance_velocities(dt)  # the kick, then the density solve
    drift_and_contain(p, dt, ti.Vector(list(map(float, sim.size))), CLAMP_MARGIN * p.spacing)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--arch", default="auto")
    a = ap.parse_args()
    arch = backend.init(a.arch)
    full, bare, mag = Simulation(scene(), arch=arch), Simulation(scene(), arch=arch), Simulation(scene(True), arch=arch)
    for s in (full, bare, mag):
        s.advance(0.05)  # compile and settle
    dt = 0.002
    ta, tb, tc = [], [], []
    block = 20
    for _ in range(max(1, a.steps // block)):
        ti.sync(); t0 = time.perf_counter()
        for _ in range(block):
            full.step(max_dt=dt)
        ti.sync(); ta.append((time.perf_counter() - t0) / block)
        t0 = time.perf_counter()
        for _ in range(block):
            plain_step(bare, dt)
        ti.sync(); tb.append((time.perf_counter() - t0) / block)
        t0 = time.perf_counter()
        for _ in range(block):
            mag.step(max_dt=dt)
        ti.sync(); tc.append((time.perf_counter() - t0) / block)
    a_ms, b_ms, c_ms = (np.median(x) * 1e3 for x in (ta, tb, tc))
    print(f"arch={arch} N={full.n} steps={a.steps} (blocks of {block}, medians)")
    print(f"(a) Simulation.step, no magnets : {a_ms:7.2f} ms/step")
    print(f"(b) plain SPH kernels           : {b_ms:7.2f} ms/step")
    print(f"(c) with one magnet (external H): {c_ms:7.2f} ms/step")
    print(f"a/b = {a_ms / b_ms:.3f}  (target <= 1.05)")


if __name__ == "__main__":
    main()
