"""Cost of the magnetics stage (H_ext, all-pairs magnetization solve, Kelvin force) against the SPH step.

    python benchmarks/bench_magnetics.py [--preset presets/default.toml] [--t-start 7.4]
        [--warm 100] [--steps 48] [--sizes 3000,13000] [--tol 1e-3] [--every 4] [--check-error]

The preset's scene with its time set to ``--t-start`` (default: 0.6 s before the last keyframe:
the magnet is near the pool and still moving, the case that costs most), ``--warm`` steps to let
the lattice respond to the field (not timed), then ``--steps`` steps (a multiple of
``magnetization.every``, so that the solve's cost is averaged over the every-cycle) with
``Simulation.profile = True``. Printed per step (wall ms, synchronised): H_ext (magnet upload
and field), the solve (and the all-pairs products inside it, with their count per solve), the
between-solves refresh, the Kelvin force, the magnetics total, the SPH rest of the step
(Simulation's per-stage times minus the magnetics), their ratio, and the CPU time of the whole
step and of the magnetics (both threads, ``time.process_time``: steadier than wall time on a
shared machine, whose load is printed), the SPH's as the step's minus the magnetics'.

``--sizes N1,N2``: the same at other particle counts (the preset's pool with its lattice spacing
scaled), each as ratios against the preset's own run (the reference, same process).
``--check-error``: at every step the H the step used against a fresh solve to 1e-7 (not timed).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from ferro_art.engine import backend  # noqa: E402

STAGE_KEYS = ("h_ext", "solve", "refresh", "kelvin")  # what the stage's timings sum over ("products" is inside "solve")


def rel_rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, 1))) / (np.sqrt(np.mean(np.sum(b**2, 1))) or 1.0))


def run_one(scene, args, log):
    from ferro_art.engine.magnetization import MagnetizationSolver
    from ferro_art.engine.simulation import Simulation
    from ferro_art.report.magnetization import final_time
    from ferro_art.scene.load import replace

    changes = {}
    if args.tol is not None:
        changes["tol"] = args.tol
    if args.every is not None:
        changes["every"] = args.every
    if changes:
        scene = replace(scene, magnetization=dict(scene.magnetization.to_dict(), **changes))
    t = time.perf_counter()
    sim = Simulation(scene, arch=args.arch)
    st = sim.magnetics
    if st is None:
        raise SystemExit("the preset has no magnets: nothing to measure")
    t_start = args.t_start if args.t_start is not None else max(0.0, final_time(scene) - 0.6)
    sim.time = t_start
    every = int(st.cfg.every)
    steps = max(every, (args.steps // every) * every)
    for _ in range(args.warm):
        sim.step()
    log(f"  N = {sim.n}: built and warmed ({args.warm} steps from t = {t_start:.2f} s) in {time.perf_counter() - t:.0f} s")
    # start the window on a solve step, so that it holds whole every-cycles
    while st.calls % every:
        sim.step()
    c0 = st.cost()
    sim.timings, st.timings, st.cpu_timings = {}, {}, {}
    sim.profile = True
    cpu0, w0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        sim.step()
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - w0
    sim.profile = False
    c1 = st.cost()
    solves, matvecs = c1["solves"] - c0["solves"], c1["matvecs"] - c0["matvecs"]
    tm = {k: 1e3 * st.timings.get(k, 0.0) / steps for k in STAGE_KEYS + ("products",)}
    mag = sum(tm[k] for k in STAGE_KEYS)
    total = 1e3 * sum(sim.timings.values()) / steps
    sph = total - mag
    mag_cpu = 1e3 * sum(st.cpu_timings.get(k, 0.0) for k in STAGE_KEYS) / steps
    sph_cpu = 1e3 * cpu / steps - mag_cpu
    errs = []
    if args.check_error:  # the next `steps` steps, not timed: the H each step used against a fresh solve
        fresh = MagnetizationSolver(sim.n)
        orig = st.update_field

        def checked(states):
            orig(states)
            fresh.solve(sim.p.x, sim.n, st.h_ext, sim.p.V0, st.chi, sim.p.spacing, "krylov", 1e-7, 300, warm_start=True)
            errs.append(rel_rms(st.solver.field_numpy(sim.n), fresh.field_numpy(sim.n)))

        st.update_field = checked
        for _ in range(steps):
            sim.step()
        st.update_field = orig
    return dict(n=sim.n, every=every, tol=float(st.cfg.tol), steps=steps, solves=solves, matvecs=matvecs,
                mv_per_solve=matvecs / max(solves, 1), product_ms=tm["products"] * steps / max(matvecs, 1),
                magnetics=mag, sph=sph, ratio=mag / sph if sph > 0 else float("nan"), wall=1e3 * wall / steps,
                cpu=1e3 * cpu / steps, mag_cpu=mag_cpu, sph_cpu=sph_cpu,
                ratio_cpu=mag_cpu / sph_cpu if sph_cpu > 0 else float("nan"),
                err_mean=float(np.mean(errs)) if errs else None, err_max=float(np.max(errs)) if errs else None,
                **{f"ms_{k}": v for k, v in tm.items()})


def show(r, log):
    log(f"  N = {r['n']}, every = {r['every']}, tol = {r['tol']:g}, {r['steps']} steps, {r['solves']} solves")
    log(f"    H_ext           {r['ms_h_ext']:8.2f} ms/step")
    log(f"    solve           {r['ms_solve']:8.2f} ms/step  ({r['mv_per_solve']:.2f} products per solve, "
        f"{r['product_ms']:.2f} ms each: {r['ms_products']:.2f} ms/step)")
    log(f"    refresh         {r['ms_refresh']:8.2f} ms/step")
    log(f"    Kelvin force    {r['ms_kelvin']:8.2f} ms/step")
    log(f"    magnetics       {r['magnetics']:8.2f} ms/step")
    log(f"    SPH (the rest)  {r['sph']:8.2f} ms/step")
    log(f"    magnetics / SPH {r['ratio']:8.2f}")
    log(f"    step: wall {r['wall']:.1f} ms, CPU {r['cpu']:.1f} ms (both threads): magnetics {r['mag_cpu']:.1f}, "
        f"SPH {r['sph_cpu']:.1f} ms CPU, ratio {r['ratio_cpu']:.2f}")
    if r["err_mean"] is not None:
        log(f"    H used vs fresh solve (rel. RMS): mean {r['err_mean']:.2e}, max {r['err_max']:.2e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="presets/default.toml")
    ap.add_argument("--arch", default="cpu", choices=backend.ARCHES)
    ap.add_argument("--t-start", type=float, default=None, help="scene time to start at (default: last keyframe - 0.6 s)")
    ap.add_argument("--warm", type=int, default=100, help="steps before timing (the fluid responds to the field)")
    ap.add_argument("--steps", type=int, default=48, help="timed steps (rounded down to a multiple of every)")
    ap.add_argument("--sizes", default="", help="other particle counts, comma separated (scaling against the preset)")
    ap.add_argument("--tol", type=float, default=None, help="override magnetization.tol")
    ap.add_argument("--every", type=int, default=None, help="override magnetization.every")
    ap.add_argument("--check-error", action="store_true", help="H used vs a fresh tight solve at every step")
    args = ap.parse_args()
    backend.init(args.arch)
    import taichi as ti

    from ferro_art.report.magnetization import scaled_scene
    from ferro_art.scene import load_preset

    def log(msg):
        print(msg, flush=True)

    log(f"arch={args.arch}  taichi={ti.__version__}  cores={os.cpu_count()}  load average at start: "
        + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    scene = load_preset(args.preset)
    ref = run_one(scene, args, log)
    show(ref, log)
    rows = [ref]
    for n in [int(v) for v in args.sizes.split(",") if v.strip()]:
        r = run_one(scaled_scene(scene, n), args, log)
        show(r, log)
        rows.append(r)
    log("load average at end: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    if len(rows) > 1:
        log("\nscaling against the reference (the preset, N = %d):" % ref["n"])
        log("(time ratios r / ref; mag/SPH: this run's own ratio, wall and CPU)")
        log(f"{'N':>7} {'N/Nref':>7} {'(N/Nref)^2':>10} {'product':>8} {'magnetics':>10} {'SPH':>7} "
            f"{'mag CPU':>8} {'SPH CPU':>8} {'mag/SPH':>8} {'(CPU)':>6} {'products/solve':>14}")
        for r in rows:
            q = r["n"] / ref["n"]
            log(f"{r['n']:>7} {q:>7.2f} {q * q:>10.2f} {r['product_ms'] / ref['product_ms']:>8.2f} "
                f"{r['magnetics'] / ref['magnetics']:>10.2f} {r['sph'] / ref['sph']:>7.2f} "
                f"{r['mag_cpu'] / ref['mag_cpu']:>8.2f} {r['sph_cpu'] / ref['sph_cpu']:>8.2f} {r['ratio']:>8.2f} "
                f"{r['ratio_cpu']:>6.2f} {r['mv_per_solve']:>14.2f}")


if __name__ == "__main__":
    main()
