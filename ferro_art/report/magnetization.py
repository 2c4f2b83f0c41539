"""Magnetization solvers: error against iterations and wall time (paper Fig. 4), and re-solving every k-th step.

``ferro-art report magnetization PRESET --out DIR [--sizes 4096,16384,40960] [--quick]`` writes
DIR/magnetization.csv (long format, one row per iterate or per step), DIR/magnetization.png and
DIR/magnetization.md (tables and a discussion generated from the numbers).

Study 1 ("convergence"): the preset's pool (its initial lattice, nothing settled) at several
particle counts N (the lattice spacing is scaled to get each N), the magnet at its last keyframe.
For each susceptibility (the preset's, the paper's 0.01, and one above the fixed point's limit)
the RMS error of H against a converged reference (Krylov to a relative residual of 1e-7, or a
dense direct solve for N <= 1100), after every iteration, for: the paper's all-particle fixed
point, the paper's literal neighbours-only fixed point, Krylov (GMRES) from the cold start, and
Krylov warm-started from the solution with the magnet ``every`` steps earlier on its path (what
the simulation's magnetics stage does), and that warm start plus the change of H_ext.

Study 2 ("every"): the SPH simulation with magnets (after ``--warm-steps`` steps near the last
keyframe), magnetization re-solved every k-th step (k = 1, 2, 4, 8, 16) from the same state; at
each step the H the step used is compared against a freshly converged H at the same positions;
wall time per step; also the error if a kept H followed the external field (H - H_ext kept).

Study 3 ("tol"): the same at the preset's k for several solver tolerances (``--tols``): products
per solve against the error of the H each step used.

CSV columns (``CSV_COLUMNS``): study (convergence | every | tol), n, chi, method, every (k), step,
iteration, seconds (since the solve's start | wall time of the step), residual, rmse (relative),
tol (the stage's solver tolerance), matvecs (all-pairs products of the step's solve).

Every solver is driven through the public API of ``ferro_art.engine.magnetization``
(``solver_for``, ``MagnetizationSolver.configure / dipole_sum / solve / reset / warm_state /
set_warm_start``) and of the magnetics stage (``reset``, ``update_field``, ``last_info``).

Imports nothing heavy at import time (the CLI lists the report kinds by importing them).
"""
from . import tables
import os
import time

CSV_COLUMNS = (
    "study", "n", "chi", "method", "every", "step", "iteration", "seconds", "residual", "rmse", "tol", "matvecs",
)
# convergence study: the methods and how they are labelled in the table / plot
METHODS = (
    ("fixed_point", "fixed point (all particles)"),
    ("neighbours_fixed_point", "neighbours only (paper, fixed point)"),
    ("krylov", "Krylov (GMRES), cold"),
    ("krylov_warm", "Krylov (GMRES), warm start"),
    ("krylov_warm_shifted", "Krylov, warm start + H_ext change"),
)
RUN_TOL = 1e-6  # relative residual at which a history stops (RMSE then ~1e-6, the float32 floor)
REF_TOL = 1e-7  # reference solve
DENSE_MAX_N = 1100  # reference by a dense direct solve up to here (3N x 3N float64: 75 MB at 1024)
CHI_DIVERGE = 5.0  # above the fixed point's limit on a flat layer: |2 chi / (3 + chi)| > 1 for chi > 3
RMSE_TARGET = 1e-3  # "converged enough" for the time-to-accuracy columns
EVERY_OK = 0.01  # largest relative RMS error of H for choosing k, for accuracy (force ~ H^2: ~2 %)
EVERY_VISUAL = 0.05  # ... for the picture (spike amplitude and criterion move by the same fraction)
FOLLOW = "kept_minus_ext_plus_ext"  # every-k rows of the H_ext-refreshing variant
FALLBACK_SPEED = 0.0042  # m/s: the default preset's magnet speed (33.5 mm in 8 s)
TOLS = "1e-4,3e-4,1e-3,3e-3,1e-2"  # solver tolerances of study 3 (at the preset's k)
TOL_SLACK = 1.05  # study 3 recommends the cheapest tol whose mean and max error stay within 5 % of the tightest's


def add_arguments(parser):
    parser.add_argument("preset", help="preset TOML (its pool and magnet set the geometry)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--sizes", default="4096,16384,40960", help="particle counts for the convergence study")
    parser.add_argument("--chis", default="", help="susceptibilities (default: the preset's, 0.01 and 5)")
    parser.add_argument("--every", default="1,2,4,8,16", help="re-solve intervals k for the every-k study")
    parser.add_argument("--steps", type=int, default=48, help="SPH steps per k in the every-k study")
    parser.add_argument("--tols", default=TOLS, help="solver tolerances for the tolerance study (at the preset's k)")
    parser.add_argument("--warm-steps", type=int, default=200,
                        help="SPH steps (preset's k) before the every-k study, for the fluid to respond to the field")
    parser.add_argument("--max-iter", type=int, default=40, help="iterations per method in the convergence study")
    parser.add_argument("--diverge-max-n", type=int, default=16384,
                        help="largest N for the chi = 5 case (it only shows the fixed point's divergence)")
    parser.add_argument("--quick", action="store_true", help="small and fast (N ~ 1-2k, few iterations): for tests")


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def _ints(s):
    return [int(v) for v in str(s).split(",") if v.strip()]


def _rel_rms(a, b):
    """RMS of |a - b| over particles relative to the RMS of |b|."""
    import numpy as np

    d = np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1)))
    r = np.sqrt(np.mean(np.sum(b**2, axis=1))) or 1.0
    return float(d / r)


def with_magnet(scene):
    """The scene itself if it has magnets; else a copy with the default preset's bar magnet scaled
    to this container (rising from -Lz to -0.33 Lz below the floor in 8 s) and a note saying so."""
    from ferro_art.scene.load import replace

    if scene.magnets:
        return scene, ""
    sx, sy, sz = scene.container.size
    c = [0.5 * sx, 0.5 * sy]
    mag = dict(type="bar", position=c + [-0.33 * sz], direction=[0.0, 0.0, 1.0], strength=50.0, length=0.02,
               keyframes=[dict(t=0.0, position=c + [-sz]), dict(t=8.0, position=c + [-0.33 * sz])])
    note = (f"The preset has no magnet: a bar magnet (q_m = 50 A m, L = 2 cm, the default preset's) rises "
            f"under the floor's centre from z = {-sz:.4g} m to {-0.33 * sz:.4g} m in 8 s.")
    return replace(scene, magnets=[mag]), note


def final_time(scene):
    return max([0.0] + [k.t for m in scene.magnets for k in (m.keyframes or ())])


def scaled_scene(scene, n_target):
    """The scene with its lattice spacing scaled so that the pool holds about n_target particles."""
    from ferro_art.scene.load import count_fluid_particles, replace

    s = float(scene.particles.spacing)
    best = scene
    for _ in range(4):  # the lattice floors its counts: correct the spacing a few times
        n = count_fluid_particles(best)
        s *= (n / n_target) ** (1.0 / 3.0)
        cand = replace(scene, particles=dict(scene.particles.to_dict(), spacing=s))
        if abs(count_fluid_particles(cand) - n_target) <= abs(count_fluid_particles(best) - n_target):
            best = cand
    return best


def _history(solver, x, b, chi, volume, spacing, ref, method, max_iter, x0=None):
    """Iterates of one solve: rows (iteration, seconds, residual, rmse vs ref); the cost of
    measuring the error is kept out of the wall time. ``x0``: the initial guess (a warm start);
    None: the cold start (the solver's own warm start is reset first)."""
    import numpy as np

    n = len(x)
    solver.reset()
    h0 = b / (1.0 + chi / 3.0) if x0 is None else np.asarray(x0, float)
    rows = [dict(iteration=0, seconds=0.0, residual=float("nan"), rmse=_rel_rms(h0, ref))]
    clock = dict(start=0.0, paused=0.0)

    def record(it, hk, est):
        t_in = time.perf_counter()
        hk = np.asarray(hk, float).reshape(-1, 3)
        rows.append(dict(iteration=it, seconds=t_in - clock["start"] - clock["paused"],
                         residual=float("nan") if est is None else float(est), rmse=_rel_rms(hk, ref)))
        clock["paused"] += time.perf_counter() - t_in

    clock["start"] = time.perf_counter()
    info = solver.solve(x, n, b, volume, chi, spacing, method, RUN_TOL, max_iter, warm_start=False,
                        callback=record, x0=x0)
    rows[-1]["residual"] = info["residual"]  # the solver's own (true) residual at the end
    # the returned H is the best iterate (fixed point: never a diverged one; for a converged
    # solve it is the last iterate)
    info["rmse_returned"] = _rel_rms(solver.field_numpy(n), ref)
    return rows, info


def convergence_study(scene, sizes, chis, max_iter, diverge_max_n, log):
    """Rows of the convergence study (CSV rows) and a summary per (n, chi, method)."""
    import warnings

    import numpy as np

    from ferro_art.engine import magnetization as mz
    from ferro_art.engine import magnets as mg
    from ferro_art.engine.simulation import fluid_positions
    from ferro_art.scene.animation import magnet_states

    every = int(scene.magnetization.every)
    dt = float(scene.solver.max_dt)
    t1 = final_time(scene)
    st1 = magnet_states(scene.magnets, t1)
    st0 = magnet_states(scene.magnets, max(0.0, t1 - every * dt))
    moved = any(np.linalg.norm(np.subtract(a.position, b.position)) > 0 for a, b in zip(st0, st1))
    if not moved:  # a still magnet: move it down as the default preset's moves in `every` steps
        from dataclasses import replace as dc_replace

        st0 = [dc_replace(s, position=tuple(np.add(s.position, (0.0, 0.0, -FALLBACK_SPEED * every * dt)))) for s in st1]
    shift = float(max(np.linalg.norm(np.subtract(a.position, b.position)) for a, b in zip(st0, st1)))
    rows, summary = [], []
    for n_target in sizes:
        sc = scaled_scene(scene, n_target)
        x = fluid_positions(sc).astype(float)
        n = len(x)
        s = float(sc.particles.spacing)
        vol = s**3
        b1 = mg.external_field(st1, x)
        b0 = mg.external_field(st0, x)
        solver = mz.solver_for(n)
        solver.configure(x, n, vol, 1.0, s)
        solver.dipole_sum(b1), solver.dipole_sum(b1, True)  # compile both products before timing
        t = time.perf_counter()
        solver.dipole_sum(b1)
        matvec = time.perf_counter() - t
        for chi in chis:
            if chi >= CHI_DIVERGE and n > diverge_max_n:
                continue
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if n <= DENSE_MAX_N:
                    ref = mz.solve_dense(x, vol, chi, b1, s)
                    ref_info = dict(residual=0.0, iterations=0, method="dense")
                    prev = mz.solve_dense(x, vol, chi, b0, s)
                else:
                    ref, ref_info = mz.solve_magnetization(x, vol, chi, b1, "krylov", REF_TOL, 500, s, return_info=True)
                    prev = mz.solve_magnetization(x, vol, chi, b0, "krylov", REF_TOL, 500, s)
            ref_s = time.perf_counter() - t
            log(f"  N={n} chi={chi:g}: reference residual {ref_info['residual']:.1e} ({ref_s:.1f} s), matvec {matvec * 1e3:.0f} ms")
            for key, _label in METHODS:
                method = "krylov" if key.startswith("krylov") else key
                # warm starts: the earlier solution, or it plus the change of the external field
                # (the particles' own field kept, the magnet's motion added: a cheap better guess)
                x0 = dict(krylov_warm=prev, krylov_warm_shifted=prev + b1 - b0).get(key)
                hist, info = _history(solver, x, b1, chi, vol, s, ref, method, max_iter, x0)
                for r in hist:
                    rows.append(dict(study="convergence", n=n, chi=chi, method=key, every="", step="", **r))
                hit = [r for r in hist if r["rmse"] <= RMSE_TARGET]
                status = "converged" if info["converged"] else ("diverged" if "diverg" in info["reason"] else "stopped")
                summary.append(dict(
                    n=n, chi=chi, method=key, iterations=hist[-1]["iteration"], seconds=hist[-1]["seconds"],
                    matvecs=int(info.get("matvecs", 0)),
                    rmse0=hist[0]["rmse"], rmse=info["rmse_returned"], best=min(r["rmse"] for r in hist),
                    it_target=hit[0]["iteration"] if hit else None, s_target=hit[0]["seconds"] if hit else None,
                    status=status, reason=info["reason"], matvec=matvec, ref_residual=ref_info["residual"],
                ))
                log(f"    {key:24s} it {hist[-1]['iteration']:3d}  {hist[-1]['seconds']:7.2f} s  rmse {hist[-1]['rmse']:.2e}  {status}")
    return rows, summary, dict(shift=shift, every=every, dt=dt, t1=t1)


def every_study(scene, ks, steps, warm_steps, log, tols=()):
    """Rows of the every-k study and a summary per k; then, at the preset's k, the same for each
    solver tolerance in ``tols``. One simulation: its state, and the stage's warm start, restored
    to the same snapshot for every run. Returns (rows, every_summary, tol_summary, meta)."""
    import numpy as np

    from ferro_art.engine.magnetization import MagnetizationSolver
    from ferro_art.engine.simulation import Simulation
    from ferro_art.scene.load import with_changes

    sim = Simulation(scene)
    stage = sim.magnetics
    p, n = sim.p, sim.n
    chi = stage.chi
    fresh = MagnetizationSolver(n)
    t1 = final_time(scene)
    # end at the last keyframe: the magnet is near and still moving; the warm-up steps (with the
    # preset's own k) let the lattice relax and the fluid respond to the field first
    sim.time = max(0.0, t1 - (warm_steps + steps) * float(scene.solver.max_dt))
    base_cfg = stage.cfg
    for _ in range(warm_steps):
        sim.step()
    snap = dict(x=p.x.to_numpy(), v=p.v.to_numpy(), k=p.k.to_numpy(), kv=p.kv.to_numpy(),
                time=sim.time, dt=sim.dt, steps=sim.steps, warm=stage.solver.warm_state(),
                warm_dt=getattr(sim.pressure, "warm_dt", lambda: None)())
    rec = {}
    orig = stage.update_field
    x_last = {}

    def patched(states):
        solving = stage.calls % stage.cfg.every == 0
        orig(states)
        t = time.perf_counter()
        info = fresh.solve(p.x, n, stage.h_ext, p.V0, chi, p.spacing, "krylov", RUN_TOL, 300, warm_start=True)
        h_fresh = fresh.field_numpy(n)
        h_used = stage.solver.field_numpy(n)
        h_ext = stage.h_ext.to_numpy()[:n].astype(float)
        if solving:
            rec["h_ext_solve"] = h_ext
        # the stage keeps the particles' own field H - H_ext of the last solve and adds the current
        # external field (FOLLOW rows); for comparison, keeping the whole H of the last solve (the
        # plain rows: what the stage did before), evaluated a posteriori on the same trajectory
        h_follow = h_used
        h_used = h_used if solving else h_used - h_ext + rec["h_ext_solve"]
        x_now = p.x.to_numpy()[:n].astype(float)
        moved = float(np.sqrt(np.mean(np.sum((x_now - x_last["x"]) ** 2, axis=1)))) if "x" in x_last else 0.0
        x_last["x"] = x_now
        rec.update(rmse=_rel_rms(h_used, h_fresh), rmse_follow=_rel_rms(h_follow, h_fresh), moved=moved / p.spacing,
                   iterations=int(stage.last_info.get("iterations", 0)) if solving else 0,
                   matvecs=int(stage.last_info.get("matvecs", 0)) if solving else 0, solving=solving,
                   residual=float(stage.last_info.get("residual", float("nan"))),
                   fresh_converged=bool(info["converged"]), extra=time.perf_counter() - t)

    def restore(cfg):
        p.x.from_numpy(snap["x"])
        p.v.from_numpy(snap["v"])
        p.k.from_numpy(snap["k"])
        p.kv.from_numpy(snap["kv"])
        sim.time, sim.dt, sim.steps = snap["time"], snap["dt"], snap["steps"]
        if snap["warm_dt"] is not None:
            sim.pressure.set_warm_dt(snap["warm_dt"])  # k and kv were solved at these steps
        stage.cfg = cfg
        # every run starts from the snapshot's warm start, not from the previous run's last solve
        stage.reset()
        if snap["warm"] is not None:
            stage.solver.set_warm_start(snap["warm"]["h"], snap["warm"]["h_ext"])
        fresh.reset()
        x_last.clear()
        sim.profile = True  # the stage's own wall times (stage.timings), synchronised

    stage.update_field = patched
    rows, every_sum, tol_sum = [], [], []
    runs = [("every", int(k), float(base_cfg.tol)) for k in ks]
    runs += [("tol", int(base_cfg.every), float(t)) for t in tols]
    try:
        for study, k, tol in runs:
            restore(with_changes(base_cfg, every=k, tol=tol))
            errs, errs_f, secs, its, mv, mvs, solve_errs = [], [], [], [], [], [], []
            for i in range(steps):
                t = time.perf_counter()
                sim.step()
                wall = time.perf_counter() - t - rec["extra"]
                errs.append(rec["rmse"])
                errs_f.append(rec["rmse_follow"])
                mv.append(rec["moved"])
                secs.append(wall)
                its.append(rec["iterations"])
                mvs.append(rec["matvecs"])
                if rec["solving"]:
                    solve_errs.append(rec["rmse_follow"])
                common = dict(study=study, n=n, chi=chi, every=k, tol=tol, step=i, iteration=rec["iterations"],
                              matvecs=rec["matvecs"], seconds=wall, residual=rec["residual"])
                if study == "every":
                    rows.append(dict(common, method=base_cfg.method, rmse=rec["rmse"]))
                rows.append(dict(common, method=FOLLOW, rmse=rec["rmse_follow"]))
            e = np.asarray(errs)
            ef = np.asarray(errs_f)
            solves = max(1, stage.solves)
            mag_ms = 1e3 * sum(stage.timings.get(key, 0.0) for key in ("h_ext", "solve", "refresh", "kelvin")) / steps
            row = dict(every=k, tol=tol, mean=float(e.mean()), max=float(e.max()), p95=float(np.percentile(e, 95)),
                       ms=1e3 * float(np.median(secs)), ms_mean=1e3 * float(np.mean(secs)),
                       iterations=float(np.sum(its)) / steps, mean_follow=float(ef.mean()),
                       max_follow=float(ef.max()), moved=float(np.mean(mv[1:])) if len(mv) > 1 else 0.0,
                       matvecs_step=float(np.sum(mvs)) / steps, matvecs_solve=float(np.sum(mvs)) / solves,
                       solve_err=float(np.mean(solve_errs)) if solve_errs else float("nan"),
                       mag_ms=mag_ms, sph_ms=1e3 * float(np.mean(secs)) - mag_ms)
            (every_sum if study == "every" else tol_sum).append(row)
            log(f"  {study} k={k:3d} tol={tol:.0e}: rmse (stage) mean {ef.mean():.2e} max {ef.max():.2e}, "
                f"{row['matvecs_solve']:.2f} products/solve, {row['ms_mean']:.0f} ms/step mean")
    finally:
        stage.update_field = orig
        sim.profile = False
    return rows, every_sum, tol_sum, dict(n=n, chi=chi, method=base_cfg.method, tol=base_cfg.tol,
                                          every=int(base_cfg.every), t_start=snap["time"],
                                          warm_steps=warm_steps, steps=steps)


# --------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------
def write_csv(path, rows):
    tables.write_csv(path, rows, CSV_COLUMNS)


def plot(path, conv_rows, every_rows, chis, plt):
    import numpy as np

    labels = dict(METHODS)
    colors = dict(fixed_point="tab:red", neighbours_fixed_point="tab:orange", krylov="tab:blue", krylov_warm="tab:green",
                  krylov_warm_shifted="tab:purple")
    sizes = sorted({r["n"] for r in conv_rows})
    styles = ["-", "--", ":", "-."]
    fig, axes = plt.subplots(len(chis) + 1, 2, figsize=(11, 3.2 * (len(chis) + 1)), dpi=72)
    for row, chi in enumerate(chis):
        for key, _ in METHODS:
            for si, n in enumerate(sizes):
                h = [r for r in conv_rows if r["chi"] == chi and r["method"] == key and r["n"] == n]
                if not h:
                    continue
                it = [r["iteration"] for r in h]
                sec = [max(r["seconds"], 1e-4) for r in h]
                e = [max(r["rmse"], 1e-9) for r in h]
                lab = f"{labels[key]}" if si == 0 else None
                axes[row, 0].semilogy(it, e, styles[si % 4], color=colors[key], label=lab, lw=1.4)
                axes[row, 1].loglog(sec[1:], e[1:], styles[si % 4], color=colors[key], lw=1.4,
                                    label=f"N = {n}" if key == "krylov" else None)
        for ax, xl in ((axes[row, 0], "iteration"), (axes[row, 1], "wall time [s] (2-core CPU)")):
            ax.set_xlabel(xl)
            ax.set_ylabel("RMSE of H / rms |H|")
            ax.set_ylim(1e-8, 1e1)
            ax.grid(True, which="major", alpha=0.3)
            ax.set_title(f"chi = {chi:g}")
        if row == 0:
            axes[row, 0].legend(fontsize=7, loc="lower left")
            axes[row, 1].legend(fontsize=7, loc="lower left", title="line style (Krylov shown)", title_fontsize=7)
    ks = sorted({r["every"] for r in every_rows})
    ax = axes[-1, 0]
    cmap = plt.get_cmap("viridis")
    for i, k in enumerate(ks):
        h = [r for r in every_rows if r["every"] == k and r["method"] != FOLLOW]
        ax.semilogy([r["step"] for r in h], [max(r["rmse"], 1e-8) for r in h], color=cmap(i / max(1, len(ks) - 1)),
                    label=f"k = {k}", lw=1.2)
        hf = [r for r in every_rows if r["every"] == k and r["method"] == FOLLOW]
        if k == 8 or (k == ks[-1] and 8 not in ks):
            ax.semilogy([r["step"] for r in hf], [max(r["rmse"], 1e-8) for r in hf], ":",
                        color=cmap(i / max(1, len(ks) - 1)), lw=1.0,
                        label=f"k = {k}, whole H kept")
    ax.axhline(EVERY_OK, color="gray", ls="--", lw=1)
    ax.set_xlabel("SPH step")
    ax.set_ylabel("RMSE of used H vs fresh H")
    ax.set_title("re-solve every k-th step")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(True, alpha=0.3)
    ax = axes[-1, 1]
    mean_e = [np.mean([r["rmse"] for r in every_rows if r["every"] == k and r["method"] != FOLLOW]) for k in ks]
    mean_f = [np.mean([r["rmse"] for r in every_rows if r["every"] == k and r["method"] == FOLLOW]) for k in ks]
    ms = [1e3 * np.mean([r["seconds"] for r in every_rows if r["every"] == k and r["method"] != FOLLOW]) for k in ks]
    ax.plot(ks, ms, "o-", color="tab:blue")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("k")
    ax.set_ylabel("wall time per step [ms]", color="tab:blue")
    ax2 = ax.twinx()
    ax2.semilogy(ks, mean_e, "s--", color="tab:red", label="whole H kept (no refresh)")
    ax2.semilogy(ks, mean_f, "^:", color="tab:red", label="the stage: H - H_ext kept, H_ext refreshed")
    ax2.legend(fontsize=7, loc="lower right")
    ax2.set_ylabel("mean RMSE of H", color="tab:red")
    ax.set_title("cost and error against k")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


def _load():
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


LOAD = [float("nan")]


def _fmt(v, f="{:.2e}"):
    return "never" if v is None else f.format(v)


def _tol_section(tol_sum, meta):
    """Markdown lines of study 3: the solver tolerance at the preset's k."""
    from ferro_art.engine.magnetization import TRUE_RESIDUAL_TOL

    k = meta["every"]
    rows = sorted(tol_sum, key=lambda r: r["tol"])
    tight = rows[0]
    L = ["", f"## 3. Solver tolerance at the preset's k = {k}", "",
         f"The same state and {meta['steps']} steps with `magnetization.every = {k}` and the solve's relative residual "
         "tolerance `magnetization.tol` varied (each run from the same warm start). Error: the H each step used (the "
         f"stage's) against the fresh solve (tol {RUN_TOL:g}), over all steps and on the solve steps alone (the "
         "solve's own error). Products: all-pairs products per solve, the initial residual plus one per Krylov "
         f"iteration (for tol >= {TRUE_RESIDUAL_TOL:g} a converged solve is not confirmed by one more product: "
         "GMRES's residual estimate differs from the true one by the float32 product's rounding only).", "",
         "| tol | products / solve | products / step | mean RMSE | max RMSE | mean RMSE on solve steps | wall ms / step (mean) | magnetics ms / step | SPH ms / step | magnetics / SPH |",
         "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['tol']:.0e} | {r['matvecs_solve']:.2f} | {r['matvecs_step']:.2f} | {r['mean_follow']:.1e} | "
                 f"{r['max_follow']:.1e} | {r['solve_err']:.1e} | {r['ms_mean']:.0f} | {r['mag_ms']:.1f} | "
                 f"{r['sph_ms']:.1f} | {r['mag_ms'] / max(r['sph_ms'], 1e-9):.2f} |")
    ok = [r for r in rows if r["max_follow"] <= TOL_SLACK * tight["max_follow"]
          and r["mean_follow"] <= TOL_SLACK * tight["mean_follow"]] or [tight]
    fewest = min(r["matvecs_solve"] for r in ok)
    best = min((r for r in ok if r["matvecs_solve"] <= fewest + 0.05), key=lambda r: r["tol"])
    L += ["", f"Between solves the error is the lag of the kept field (study 2), not the solve. Of the tolerances whose "
          f"mean and max error stay within {100 * (TOL_SLACK - 1):.0f} % of the tightest one's, the cheapest (fewest "
          "products per solve; of equally cheap ones the tightest) is **tol = "
          f"{best['tol']:.0e}** ({best['matvecs_solve']:.2f} products per solve against {tight['matvecs_solve']:.2f} at "
          f"{tight['tol']:.0e}; mean error {best['mean_follow']:.1e} against {tight['mean_follow']:.1e}, max "
          f"{best['max_follow']:.1e} against {tight['max_follow']:.1e}; on the solve steps {best['solve_err']:.1e}). "
          "The magnetics and SPH columns split the step's wall time: the magnetics stage's own synchronised times "
          "(H_ext, solve, refresh, Kelvin force), the SPH the rest of the step.", ""]
    return L


def write_markdown(path, cmd, preset, note, conv_sum, conv_meta, every_sum, every_meta, chis, elapsed, capped,
                   tol_sum=()):
    labels = dict(METHODS)
    L = [f"# Magnetization solvers: error against iterations and wall time ({preset})", "",
         "Regenerate with:", "", "```", cmd, "```", "",
         f"Machine: the CPU this ran on ({os.cpu_count()} cores), Taichi CPU backend, float32 product, "
         f"float64 GMRES. Whole report: {elapsed / 60:.1f} min. The CPU was shared with other jobs (load "
         f"average {LOAD[0]:.1f} at the start, {_load():.1f} at the end): wall times are noisy; the "
         "iteration and matvec counts are not.", ""]
    if note:
        L += [note, ""]
    L += ["## 1. Convergence (paper Fig. 4)", "",
          "The preset's pool on its initial lattice (nothing settled; the spacing is scaled for each N), the "
          f"magnet at its last keyframe (t = {conv_meta['t1']:g} s). Error: RMS over the particles of |H - H_ref|, "
          f"relative to the RMS of |H_ref|; H_ref: Krylov to a relative residual of 1e-7 (dense solve for N <= {DENSE_MAX_N}). "
          f"Every method stops at a relative residual of {RUN_TOL:g} of its own system or at the iteration cap. "
          "Warm start: from the converged solution with the magnet "
          f"{conv_meta['every']} steps x {conv_meta['dt']:g} s earlier on its path ({conv_meta['shift'] * 1e6:.0f} um lower), "
          "as the simulation's magnetics stage re-solves. Wall times exclude the error measurement.", ""]
    if capped:
        L += [capped, ""]
    L += [f"| N | chi | method | iterations | matvecs | wall [s] | RMSE start | RMSE of returned H | its to {RMSE_TARGET:g} | s to {RMSE_TARGET:g} | status |",
          "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in conv_sum:
        L.append(f"| {r['n']} | {r['chi']:g} | {labels[r['method']]} | {r['iterations']} | {r['matvecs']} | {r['seconds']:.2f} | "
                 f"{r['rmse0']:.1e} | {r['rmse']:.1e} | {_fmt(r['it_target'], '{}')} | {_fmt(r['s_target'], '{:.2f}')} | {r['status']} |")
    L += ["", "An RMSE of 0 means the iterates are bit-identical to the reference's (for N > "
          f"{DENSE_MAX_N} the reference is the same cold-started Krylov run further: at chi = 0.01 both stop "
          "after 2 iterations)."]
    mv = sorted({(r["n"], r["matvec"]) for r in conv_sum})
    L += ["", "All-pairs product (one matvec) on this machine: " + ", ".join(f"N = {n}: {t * 1e3:.0f} ms" for n, t in mv) + ".", ""]
    L += ["### What the numbers show", ""]

    def get(n, chi, m):
        for r in conv_sum:
            if r["n"] == n and r["chi"] == chi and r["method"] == m:
                return r
        return None

    for chi in chis:
        ns = sorted({r["n"] for r in conv_sum if r["chi"] == chi})
        if not ns:
            continue
        n = ns[-1]
        k, nb, fp, kw, ks_ = (get(n, chi, m) for m in
                              ("krylov", "neighbours_fixed_point", "fixed_point", "krylov_warm", "krylov_warm_shifted"))
        s = [f"- **chi = {chi:g}** (N = {n}): Krylov reaches RMSE {k['rmse']:.1e} in {k['iterations']} iterations "
             f"({k['seconds']:.2f} s)."]
        if nb and nb["status"] == "diverged":
            s.append(f"Neighbours only diverges as well (best RMSE {nb['best']:.1e}).")
        elif nb:
            ratio = nb["best"] / max(k["rmse"], 1e-12)
            s.append(f"Neighbours only stalls at RMSE {nb['best']:.1e} ({'> 1000' if ratio > 1e3 else f'{ratio:.0f}'}x Krylov's): "
                     "the truncated sum converges to the wrong field (the paper's 'error 2'), so all particles must be summed.")
        if fp:
            if fp["status"] == "converged":
                s.append(f"The all-particle fixed point converges ({fp['iterations']} iterations, {fp['seconds']:.2f} s, "
                         f"{fp['seconds'] / max(k['seconds'], 1e-9):.1f}x Krylov's time).")
            else:
                s.append(f"The all-particle fixed point does not converge ({fp['status']}; best RMSE {fp['best']:.1e}): "
                         "its iteration matrix has spectral radius > 1 here.")
        if kw:
            s.append(f"Warm-started Krylov starts at RMSE {kw['rmse0']:.1e} (cold: {k['rmse0']:.1e}) and needs "
                     f"{kw['iterations']} iterations instead of {k['iterations']} ({kw['seconds']:.2f} s instead of "
                     f"{k['seconds']:.2f} s).")
            if kw["rmse0"] > k["rmse0"]:
                s.append("Here the earlier solution is farther from the answer than the cold guess H_ext / (1 + chi/3): "
                         "the magnet's motion changes H_ext more than the particles' own field contributes.")
        if ks_:
            s.append(f"Adding the change of H_ext to the warm start (x0 = H_prev + H_ext - H_ext,prev) starts at RMSE "
                     f"{ks_['rmse0']:.1e} and needs {ks_['iterations']} iterations ({ks_['seconds']:.2f} s)"
                     + (" (a farther start than the bare warm start, yet no more iterations: at large chi the "
                        "fluid screens most of the external change, H_in ~ H_ext / (1 + chi) in a layer, so "
                        "adding all of it overshoots)." if kw and ks_["rmse0"] > kw["rmse0"] else "."))
        L.append(" ".join(s))
    L += ["", "![convergence and every-k](magnetization.png)", ""]
    L += ["## 2. Re-solving only every k-th step", "",
          f"The SPH simulation of the preset (N = {every_meta['n']}, chi = {every_meta['chi']:g}, method "
          f"{every_meta['method']}, tol {every_meta['tol']:g}) from its initial lattice, started at "
          f"t = {every_meta['t_start']:.3f} s (near the last keyframe: the magnet is near and moving), "
          f"{every_meta['warm_steps']} steps with the preset's k (the lattice relaxes, the fluid responds to the "
          "field), then for each k the same "
          f"state, {every_meta['steps']} steps with `magnetization.every = k`; every run starts from the same "
          "warm start (the stage's at that state: reset, then restored), not from the previous run's last solve. "
          "At every step the H the step "
          "used (solved this step or kept from the last solve) is compared with a fresh Krylov solve "
          f"(tol {RUN_TOL:g}) at the same positions and magnet. Wall time per step excludes that check.", "",
          "Two ways of using the kept solution between solves, on the same trajectory: the stage's (keep "
          "the particles' own field H - H_ext of the last solve and add the current H_ext: the columns "
          "'stage'), and keeping the whole H of the last solve (the first RMSE columns).", "",
          "| k | mean RMSE, whole H kept | 95th pct | max | solver iterations / step | products / step | wall ms / step (mean) | (median) | magnetics / SPH | mean RMSE, stage | max RMSE, stage | RMS motion / step [spacings] |",
          "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in every_sum:
        L.append(f"| {r['every']} | {r['mean']:.1e} | {r['p95']:.1e} | {r['max']:.1e} | {r['iterations']:.2f} | "
                 f"{r['matvecs_step']:.2f} | {r['ms_mean']:.0f} | {r['ms']:.0f} | {r['mag_ms'] / max(r['sph_ms'], 1e-9):.2f} | "
                 f"{r['mean_follow']:.1e} | {r['max_follow']:.1e} | {r['moved']:.3f} |")
    def largest(limit, key="max"):
        ok = [r for r in every_sum if r[key] <= limit]
        return max(ok, key=lambda r: r["every"]) if ok else min(every_sum, key=lambda r: r["every"])

    base = min(every_sum, key=lambda r: r["every"])
    strict, visual = largest(EVERY_OK, "max_follow"), largest(EVERY_VISUAL, "max_follow")
    L += ["", "### Recommendation", ""]
    L.append(f"Two criteria on the worst error over the run: **{EVERY_OK:g}** of rms |H| for accuracy (the Kelvin "
             "force goes as H^2, so about twice that in force), and **"
             f"{EVERY_VISUAL:g}** for the picture (the spike amplitude C0 = beta H, eq. 15, and the spike "
             "criterion M > Mc, eq. 16, move by the same fraction; a few per cent is not visible).")
    L.append("")
    for name, r in (("accuracy", strict), ("the picture", visual)):
        L.append(f"- for {name}: **k = {r['every']}** (max error {r['max_follow']:.1e}, mean {r['mean_follow']:.1e}, "
                 f"{r['ms_mean']:.0f} ms per step on average against {base['ms_mean']:.0f} ms at k = {base['every']}).")
    s8 = next((r for r in every_sum if r["every"] == 8), None)
    if s8 is not None:
        verdict = ("justifies it for accuracy" if s8["max_follow"] <= EVERY_OK else
                   "justifies it for the picture only" if s8["max_follow"] <= EVERY_VISUAL else "does not justify it")
        L.append("")
        L.append(f"`every = 8` (the first default): max error {s8['max_follow']:.1e} (mean {s8['mean_follow']:.1e}) at "
                 f"{s8['ms_mean']:.0f} ms per step: this run {verdict}; the recommended setting is "
                 f"`every = {visual['every']}` for live/picture use, `every = {strict['every']}` when the field itself is "
                 "the result.")
    okf = largest(EVERY_OK, "max"), largest(EVERY_VISUAL, "max")
    L.append("")
    L.append(f"Keeping the whole H instead (no H_ext refresh) would allow k = {okf[0]['every']} (accuracy) and "
             f"k = {okf[1]['every']} (picture).")
    if s8 is not None:
        L += ["", "Why: the error of a kept H grows with the steps since the last solve (the saw-tooth in the plot). "
              f"Refreshing H_ext removes only part of it (at k = 8: max {s8['max']:.1e} kept whole -> {s8['max_follow']:.1e} refreshed): most "
              "comes from the particles' rearrangement, not from the magnet's motion. The particles move "
              f"{s8['moved']:.3f} spacings per step (RMS) and the pair coupling at one spacing goes as 1/r^3, so "
              "the near-neighbour part of each particle's field changes by a few per cent in a few steps."]
    if tol_sum:
        L += _tol_section(tol_sum, every_meta)
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def run(args) -> int:
    import sys

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("ferro-art report magnetization: matplotlib is missing; install the 'report' extra "
              "(pip install 'ferro-art[report]')", file=sys.stderr)
        return 2
    from ferro_art.engine import backend
    from ferro_art.scene.load import PresetError, load_preset

    t_all = time.perf_counter()
    LOAD[0] = _load()
    try:
        scene0 = load_preset(args.preset)
    except PresetError as e:
        print(f"ferro-art report magnetization: {e}", file=sys.stderr)
        return 2
    backend.init(getattr(args, "arch", "auto"))
    scene, note = with_magnet(scene0)
    quick = bool(getattr(args, "quick", False))
    sizes = [1200] if quick else _ints(args.sizes)
    max_iter = 15 if quick else int(args.max_iter)
    ks = [1, 2, 4] if quick else _ints(args.every)
    steps = 8 if quick else int(args.steps)
    warm_steps = 2 if quick else int(args.warm_steps)
    chi_p = float(scene.material.susceptibility)
    if args.chis:
        chis = [float(c) for c in args.chis.split(",")]
    else:
        chis = [chi_p] + [c for c in (0.01, CHI_DIVERGE) if c != chi_p]
    os.makedirs(args.out, exist_ok=True)

    def log(msg):
        print(msg, flush=True)

    log(f"convergence study: sizes {sizes}, chi {chis}")
    conv_rows, conv_sum, conv_meta = convergence_study(scene, sizes, chis, max_iter, int(args.diverge_max_n), log)
    tols = [float(scene.magnetization.tol), 1e-3] if quick else [float(t) for t in str(args.tols).split(",") if t.strip()]
    tols = sorted(set(tols))
    log(f"every-k study: k {ks}, {steps} steps; tolerance study: tol {tols}")
    every_rows, every_sum, tol_sum, every_meta = every_study(scene, ks, steps, warm_steps, log, tols)
    write_csv(os.path.join(args.out, "magnetization.csv"), conv_rows + every_rows)
    plot(os.path.join(args.out, "magnetization.png"), conv_rows, [r for r in every_rows if r["study"] == "every"],
         chis, plt)
    cmd = "ferro-art report magnetization " + " ".join(
        [args.preset, "--out", args.out] + (["--quick"] if quick else [f"--sizes {args.sizes}"])
        + ([f"--chis {args.chis}"] if args.chis else []))
    capped = ""
    big = [n for n in sizes if n > int(args.diverge_max_n)]
    if big and any(c >= CHI_DIVERGE for c in chis):
        capped = (f"chi = {CHI_DIVERGE:g} runs only up to N = {args.diverge_max_n} (it is there to show the fixed "
                  "point's divergence, which does not depend on N; it saves CPU time at the largest N).")
    write_markdown(os.path.join(args.out, "magnetization.md"), cmd, args.preset, note, conv_sum, conv_meta,
                   every_sum, every_meta, chis, time.perf_counter() - t_all, capped, tol_sum)
    log(f"wrote {args.out}/magnetization.csv, .png, .md in {time.perf_counter() - t_all:.0f} s")
    return 0
