"""SPH step cost by stage at N = 4k, 16k and 40,960 particles on the current arch.

    python benchmarks/bench_sph.py [--arch cpu|cuda|auto] [--steps 30] [--sizes 4k 16k 40,960] [--tsv FILE]

``--sizes`` takes the labels below or particle counts (4096, 16384, 40960 are the labelled pools;
another count N gets a pool 4 layers deep, about N particles). ``--tsv FILE`` appends one
tab-separated line per timing: bench, arch, N, stage, ms (for benchmarks/gpu_check.sh).

A pool at rest-density spacing in the paper's box, settled for a few steps first (not timed).
Prints ms per step for each stage (neighbours, density, divergence solve, forces, pressure solve,
integrate), mean pressure iterations, and the scaling exponent of total time with N (log-log fit),
plus each size's time as a ratio to the 4k run in the same process.
"""
import argparse
import time

import numpy as np

import ferro_art
from ferro_art.engine import backend
from ferro_art.engine.simulation import Simulation


def pool(n_side_xy: int, n_layers: int, dx=0.0015):
    side = n_side_xy * dx
    return {
        "version": 1,
        "container": {"size": [side, side, max(side, 2.5 * n_layers * dx)]},
        "fluid": [{"min": [0, 0, 0], "max": [side, side, n_layers * dx]}],
        "particles": {"spacing": dx},
        "material": {"viscosity": 5e-6, "surface_tension": 0.025},
        "solver": {"max_dt": 0.002},
    }


SIZES = {"4k": (32, 4), "16k": (64, 4), "40,960": (64, 10)}


def size_arg(v: str):
    """A label of SIZES or a particle count -> (label, (n_side_xy, n_layers))."""
    if v in SIZES:
        return v, SIZES[v]
    try:
        n = int(v.replace(",", "").replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r}: one of {list(SIZES)} or a particle count") from None
    for label, (nxy, nz) in SIZES.items():
        if nxy * nxy * nz == n:
            return label, (nxy, nz)
    if n < 4:
        raise argparse.ArgumentTypeError(f"{v!r}: at least 4 particles")
    return str(n), (max(1, round((n / 4) ** 0.5)), 4)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="auto")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--sizes", type=size_arg, nargs="+", default=list(SIZES.items()), metavar="SIZE",
                    help=f"labels {list(SIZES)} or particle counts (default: all three)")
    ap.add_argument("--tsv", default="", help="append bench/arch/N/stage/ms lines to this file")
    a = ap.parse_args()
    arch = backend.init(a.arch)
    rows = []
    for label, (nxy, nz) in a.sizes:
        sim = Simulation(pool(nxy, nz), arch=arch)
        for _ in range(5):
            sim.step()  # compile + settle
        sim.profile, sim.timings = True, {}
        its = []
        t0 = time.perf_counter()
        for _ in range(a.steps):
            sim.step()
            its.append(sim.stats.density_iterations + sim.stats.divergence_iterations)
        total = (time.perf_counter() - t0) / a.steps * 1e3
        per = {k: v / a.steps * 1e3 for k, v in sim.timings.items()}
        rows.append((label, sim.n, total, per, np.mean(its)))
    print(f"arch={arch}  ferro-art {ferro_art.__version__}  steps per size={a.steps}")
    stages = list(rows[0][3])
    print(f"{'N':>8} " + " ".join(f"{s[:14]:>14}" for s in stages) + f" {'total ms':>9} {'iters':>6} {'vs 4k':>6}")
    for label, n, total, per, it in rows:
        print(f"{n:>8} " + " ".join(f"{per[s]:>14.2f}" for s in stages) + f" {total:>9.2f} {it:>6.1f} {total / rows[0][2]:>6.2f}")
    if a.tsv:
        with open(a.tsv, "a") as f:
            for label, n, total, per, it in rows:
                for s in stages:
                    f.write(f"sph\t{arch}\t{n}\t{s}\t{per[s]:.4f}\n")
                f.write(f"sph\t{arch}\t{n}\tstep total\t{total:.4f}\n")
    ns = np.array([r[1] for r in rows], float)
    if len(set(ns)) < 2:
        return
    ts = np.array([r[2] for r in rows])
    k = np.polyfit(np.log(ns), np.log(ts), 1)[0]
    print(f"scaling exponent (ms per step ~ N^k): k = {k:.2f}")


if __name__ == "__main__":
    main()
