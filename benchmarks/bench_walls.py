"""How the walls hold: a resting pool, a dam break and a hydrostatic column, per wall map.

For each scene and each wall map (the steepened image the engine uses, and the plain image), prints
per 0.2 s of simulated time: the share of fluid the container clamp caught (mean and worst step),
the bottom layer's median height in spacings, the rms speed (a resting pool should be still), the
pressure iterations. The column prints the hydrostatic pressure slope against rho g.

    python benchmarks/bench_walls.py [--seconds 1.0] [--maps steep plain] [--tsv FILE]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from ferro_art.engine.simulation import Simulation  # noqa: E402
from ferro_art.engine.walls import wall_tables_np  # noqa: E402

DX = 0.002


def scene(kind):
    fluid = {"pool": [[0, 0, 0], [0.04, 0.04, 0.012]], "dam": [[0, 0, 0], [0.016, 0.04, 0.02]],
             "column": [[0, 0, 0], [0.024, 0.024, 0.032]]}[kind]
    size = [0.024, 0.024, 0.04] if kind == "column" else [0.04, 0.04, 0.04]
    return {
        "version": 1,
        "container": {"size": size},
        "fluid": [{"min": fluid[0], "max": fluid[1]}],
        "particles": {"spacing": DX},
        "material": {"viscosity": 1e-5, "surface_tension": 0.0 if kind == "column" else 0.025},
        "solver": {"max_dt": 0.002},
    }


def build(kind, wall_map):
    sim = Simulation(scene(kind), arch="cpu")
    if wall_map == "plain":  # the same fields, another table: recalibrate through a reset
        sim.p.walls.tab.from_numpy(wall_tables_np(sim.h, DX, steepen=False).astype(np.float32))
        sim.reset(sim.scene)
    return sim


def run(kind, wall_map, seconds, rows):
    sim = build(kind, wall_map)
    t0 = time.perf_counter()
    window, next_t, P, X = [], 0.2, [], []
    while sim.time < seconds - 1e-9:
        sim.step()
        window.append(sim.stats.clamped)
        if kind == "column" and sim.time > 0.6 * seconds:
            P.append(sim.pressures())
            X.append(sim.positions())
        if sim.time >= next_t - 1e-9:
            x, v = sim.positions(), sim.velocities()
            rms = float(np.sqrt((v * v).sum(1).mean()))
            bottom = float(np.median(x[x[:, 2] < DX, 2]) / DX)
            row = (kind, wall_map, round(sim.time, 2), 100 * np.mean(window) / sim.n, 100 * max(window) / sim.n,
                   bottom, rms, sim.stats.density_iterations)
            rows.append(row)
            print("%-6s %-5s t=%4.2f  clamped mean %5.2f %%  worst %5.2f %%  bottom %5.3f dx  rms v %.4f m/s  it %d" % row,
                  flush=True)
            window, next_t = [], next_t + 0.2
    wall = time.perf_counter() - t0
    if kind == "column":
        P, X = np.mean(P, 0), np.mean(X, 0)
        top = np.percentile(X[:, 2], 99) + 0.5 * DX
        band = np.all((X[:, :2] > 0.005) & (X[:, :2] < 0.019), axis=1) & (X[:, 2] > 0.006) & (X[:, 2] < top - 0.006)
        slope = -np.polyfit(X[band, 2], P[band], 1)[0] / (1200.0 * 9.81)
        print(f"column {wall_map}: hydrostatic slope {slope:.4f} x rho g", flush=True)
    print(f"{kind} {wall_map}: {sim.steps} steps, {1e3 * wall / sim.steps:.2f} ms/step, {sim.n} particles", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--maps", nargs="+", default=["steep", "plain"], choices=["steep", "plain"])
    ap.add_argument("--scenes", nargs="+", default=["pool", "dam", "column"], choices=["pool", "dam", "column"])
    ap.add_argument("--tsv")
    a = ap.parse_args(argv)
    print(f"load {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    for kind in a.scenes:
        for m in a.maps:
            run(kind, m, a.seconds, rows)
    if a.tsv:
        with open(a.tsv, "w") as f:
            f.write("scene\tmap\tt\tclamped_mean_pct\tclamped_worst_pct\tbottom_dx\trms_v\titerations\n")
            for r in rows:
                f.write("\t".join(str(v) for v in r) + "\n")


if __name__ == "__main__":
    main()
