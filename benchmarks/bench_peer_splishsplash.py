"""ferro-art against a peer code, SPlisHSPlasH (``pysplishsplash`` wheel, C++/OpenMP, DFSPH), same scene.

    python benchmarks/bench_peer_splishsplash.py --peer-site /tmp/peer/site \
        [--seconds 0.35] [--spacing 0.02] [--threads 2] [--fixed-dt 0.004] [--repeats 3] [--tsv FILE]

Scene: one cube of fluid (``--cube`` m on a side, bottom at ``--drop`` m) falling in a closed box
(``--box`` m), particle spacing ``--spacing``, support radius h = 2 spacings in both codes, rest
density 1000, gravity -z, standard SPH viscosity ``--viscosity`` (same formula in both, walls
no-slip with the same coefficient), no surface tension, no XSPH/vorticity. Both run DFSPH with
the same tolerances: mean density error 0.05 % (``--density-tol``, as a fraction) and mean
divergence error 0.1 % (dt * mean positive D(rho/rho0)/Dt, ``--divergence-tol``), 2..100 iterations.

Modes (``--modes``): ``fixed``: a fixed ``--fixed-dt`` step (peer: cflMethod 0; ferro-art: cfl = 1,
the schema's largest, max_dt = fixed-dt; a step the CFL/acceleration limit shortens is counted
in the output). ``cfl``: each code's own adaptive step with its own default CFL rule, capped at
``--fixed-dt`` (peer: 0.5 * 0.4 * 2r / v = 0.2 dx / v; ferro-art: 0.4 * h / v = 0.8 dx / v).

Each run is a child process (peer: PYTHONPATH=--peer-site, LD_LIBRARY_PATH with the GL names the
wheel's extension needs, OMP_NUM_THREADS; ferro-art: TI_CPU_MAX_NUM_THREADS, which Taichi's ti.init
reads, as ferro_art.engine.backend.init passes no thread count). Runs are interleaved
(peer, ours, peer, ours, ...) and the median of ``--repeats`` is printed. Only steps 2..n are timed,
in both (set-up, the peer's boundary sampling/maps and its deferred init inside runSimulation, and
ferro-art's kernel compilation are not: ferro-art is warmed up with a few steps and reset()); both
run until t > --seconds. The peer is driven by runSimulation with a time-step callback, which
records dt and the iteration counts (TimeStepDFSPH.getNumIterations, SOLVER_ITERATIONS_V).
On a machine that other work keeps busy, libgomp's default spin-waiting makes the 2-thread peer
several times slower (cpu/wall ~1 of 2): ``--omp-wait-policy passive`` avoids that; cpu/wall and
`uptime` are printed to judge each run.

Density error check (the same estimator for both, from each code's final positions, in this
process): rho_i / rho0 = V_f W(0) + sum_j V_f W(|x_i - x_j|, h) [+ boundary], cubic spline
``ferro_art.engine.kernels.cubic_np``, h = 2 spacings, V_f each code's own fluid particle volume
as it reports it (ferro-art dx^3; the 2.19 wheel's FluidModel.getVolume(0) = (2r)^3 = dx^3 too, so the
same mass per particle; older SPlisHSPlasH sources use 0.8 (2r)^3). Two numbers, each the mean over all fluid particles of
max(rho/rho0 - 1, 0) (the solvers' own measure): ``err_int`` counts only particles farther than h
from every wall (no boundary term needed: the same for both whatever their wall models), ``err_all``
adds the estimator's own wall, the same for both codes: solid of rest density beyond each face of the
box [0, box]^3, Phi(d) = the kernel integrated over the half space beyond a plane at distance d
(numerical quadrature of cubic_np, summed over the six faces), times one gamma chosen so that a flat
lattice resting on the floor (first layer half a spacing up, as both codes sample it) reads rho0.
(Not either code's wall: each code has its own model, and the estimator must favour neither.)

Walls of the peer (``--peer-boundary``): ``volmap`` Bender et al. 2019 volume maps (its default) or
``densmap`` Koschier & Bender 2017 density maps, the mesh being the box [0, box] itself; ``akinci``:
one layer of boundary particles that the peer samples on a box mesh half a spacing outside, where
ferro-art's old particle wall was.
"""
from __future__ import annotations

import argparse
import contextlib
import glob
import itertools
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
GL_NAMES = {"libGLdispatch.so.0": "libGLdispatch-*.so*", "libGLX.so.0": "libGLX-*.so*", "libOpenGL.so.0": "libOpenGL-*.so*"}
SETUP = """pysplishsplash is not installed in {site}. Set it up outside the project venv:
    mkdir -p /tmp/peer/wheels
    pip download pysplishsplash --no-deps -d /tmp/peer/wheels
    pip install --no-deps --target /tmp/peer/site /tmp/peer/wheels/pysplishsplash-*.whl
then run this script with --peer-site /tmp/peer/site. (It links libGLdispatch.so.0, libGLX.so.0 and
libOpenGL.so.0 to the wheel's bundled pysplishsplash.libs/*.so in --scratch/gl itself and puts that
on the peer's LD_LIBRARY_PATH: without them the import segfaults.)"""


# ---------------------------------------------------------------------------------------------
# scene, in one place for both codes
# ---------------------------------------------------------------------------------------------
def scene_geometry(a):
    """Container size, fluid block [lo, hi] (ferro-art's lattice: lo + (i + 0.5) dx), count per axis."""
    dx, B, C = a.spacing, a.box, a.cube
    lo = np.array([(B - C) / 2, (B - C) / 2, a.drop])
    n = int(np.floor(C / dx + 1e-6))
    hi = lo + n * dx
    return B, lo, hi, n


def ferro_preset(a, mode):
    B, lo, hi, n = scene_geometry(a)
    return {
        "version": 1,
        "name": "peer-bench falling cube",
        "container": {"size": [B, B, B]},
        "fluid": [{"min": lo.tolist(), "max": hi.tolist()}],
        "particles": {"spacing": a.spacing, "max_count": max(200000, n**3)},
        "material": {"rest_density": 1000.0, "viscosity": a.viscosity, "surface_tension": 0.0,
                     "surface_tension_model": "none"},
        "solver": {
            "pressure": "dfsph",
            "gravity": [0.0, 0.0, -9.81],
            "max_dt": a.fixed_dt,
            "min_dt": 1e-6,
            "cfl": 1.0 if mode == "fixed" else 0.4,  # fixed: the largest the schema allows, so dt stays fixed-dt
            "max_density_error": a.density_tol,
            "max_divergence_error": a.divergence_tol,
            "min_iterations": a.min_iterations,
            "max_iterations": a.max_iterations,
        },
    }


BOX_FACES = [(0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4),
             (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5)]


def write_box_obj(path, lo, hi):
    """A closed box mesh [lo, hi]^3, 12 triangles, outward normals (the peer inverts it: a container)."""
    v = [[(lo, hi)[(k >> 0) & 1], (lo, hi)[(k >> 1) & 1], (lo, hi)[(k >> 2) & 1]] for k in range(8)]
    with open(path, "w") as f:
        f.write("# peer-bench container\n")
        for p in v:
            f.write("v %.9g %.9g %.9g\n" % tuple(p))
        for t in BOX_FACES:
            f.write("f %d %d %d\n" % tuple(i + 1 for i in t))


PEER_BOUNDARY = {"akinci": 0, "densmap": 1, "volmap": 2}  # SPlisHSPlasH boundaryHandlingMethod


def peer_scene(a, mode, workdir):
    """SPlisHSPlasH JSON scene of the same cube: particle radius dx/2 (support 4r = 2 dx), the same lattice.

    Written once per mode in ``workdir``, so that the peer's boundary cache (workdir/Cache: surface
    samples or the volume/density map) is built by the first repeat only."""
    B, lo, hi, n = scene_geometry(a)
    dx = a.spacing
    method = PEER_BOUNDARY[a.peer_boundary]
    # particles: sampled on the mesh, put them where ferro-art's old layer was; maps: the mesh is the wall
    box = (-0.5 * dx, B + 0.5 * dx) if a.peer_boundary == "akinci" else (0.0, B)
    obj = os.path.join(workdir, "box.obj")
    write_box_obj(obj, *box)
    res = int(min(64, max(20, round(B / dx / 2))))
    scene = {
        "Configuration": {
            "particleRadius": 0.5 * dx,
            "simulationMethod": 4,
            "gravitation": [0.0, 0.0, -9.81],
            "timeStepSize": a.fixed_dt,  # cfl mode: the CFL rule sets it before the first step uses it
            "cflMethod": 0 if mode == "fixed" else 1,
            "cflMaxTimeStepSize": a.fixed_dt,
            "cflMinTimeStepSize": 1e-6,
            "boundaryHandlingMethod": method,
            "stopAt": -1.0,
            "enablePartioExport": False,
            "enableVTKExport": False,
            "DFSPH": {
                "minIterations": a.min_iterations,
                "maxIterations": a.max_iterations,
                "maxError": 100.0 * a.density_tol,  # percent
                "maxIterationsV": a.max_iterations,
                "maxErrorV": 100.0 * a.divergence_tol,  # percent
                "enableDivergenceSolver": True,
            },
        },
        "Materials": [{
            "id": "Fluid",
            "density0": 1000.0,
            "viscosityMethod": 1,
            "Standard viscosity": {"viscosity": a.viscosity, "viscosityBoundary": a.viscosity},
            "surfaceTensionMethod": 0,
            "vorticityMethod": 0,
            "dragMethod": 0,
            "elasticityMethod": 0,
        }],
        "RigidBodies": [{
            "geometryFile": obj,
            "translation": [0.0, 0.0, 0.0],
            "rotationAxis": [1.0, 0.0, 0.0],
            "rotationAngle": 0.0,
            "scale": [1.0, 1.0, 1.0],
            "isDynamic": False,
            "isWall": True,
            "mapInvert": True,
            "mapThickness": 0.0,
            "mapResolution": [res, res, res],
            "samplingMode": 1,  # regular triangle sampling (0: Poisson disk)
        }],
        # the peer's regular block puts its first particle 2r inside `start` and fills
        # round((end - start) / 2r) - 1 per axis: start/end half a spacing outside ours -> the same lattice
        "FluidBlocks": [{"denseMode": 0, "start": (lo - 0.5 * dx).tolist(), "end": (hi + 0.5 * dx).tolist()}],
    }
    path = os.path.join(workdir, "scene.json")
    with open(path, "w") as f:
        json.dump(scene, f, indent=1)
    return path


# ---------------------------------------------------------------------------------------------
# children
# ---------------------------------------------------------------------------------------------
def _cpu_seconds():
    t = os.times()
    return t.user + t.system


def _summary(rec, n, x, extra):
    """Step 1 is not timed in either code (the peer's runSimulation does its deferred set-up before it):
    wall and CPU time run from the end of step 1 to the end of the last step."""
    t, cpu = np.array(rec["t"]), np.array(rec["cpu"])
    dts = np.array(rec["dt"][1:]) if len(rec["dt"]) > 1 else np.zeros(1)
    steps = len(rec["dt"]) - 1
    max_it = extra.pop("max_iterations")
    wall = float(t[-1] - t[0]) if steps > 0 else 0.0
    return {
        "N": int(n),
        "steps": len(rec["dt"]),
        "timed_steps": steps,
        "sim_seconds": float(np.sum(rec["dt"])),
        "wall_s": wall,
        "cpu_per_wall": float(cpu[-1] - cpu[0]) / wall if wall > 0 else 0.0,
        "ms_per_particle_step": 1e3 * wall / max(1, n * steps),
        "sim_per_wall": float(dts.sum()) / wall if wall > 0 else 0.0,
        "density_its": float(np.mean(rec["dens"])),
        "divergence_its": float(np.mean(rec["div"])),
        "max_its_hit": int(sum(1 for d in rec["dens"] if d >= max_it)),
        "dt_min": float(np.min(rec["dt"])),
        "dt_max": float(np.max(rec["dt"])),
        "finite": bool(np.isfinite(x).all()),
        **extra,
    }


def _record(rec, dt, dens, div):
    rec["t"].append(time.perf_counter())
    rec["cpu"].append(_cpu_seconds())
    rec["dt"].append(dt)
    rec["dens"].append(dens)
    rec["div"].append(div)


def child_peer(job):
    import pysplishsplash as sph

    a = argparse.Namespace(**job["args"])
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=job["scene"], useGui=False, outputDir=job["workdir"], initialPause=False, useCache=True)
    base.initSimulation()  # the boundary and the neighbour search are set up later, in runSimulation (deferredInit)
    base.setValueFloat(base.STOP_AT, float(a.seconds))  # runs while t <= seconds (one step past it)
    sim = sph.Simulation.getCurrent()
    tm = sph.TimeManager.getCurrent()
    fm = sim.getFluidModel(0)
    n = fm.numActiveParticles()
    np.save(job["x0_npy"], np.array(fm.getFieldBuffer("position"), dtype=np.float64)[:n])
    rec = {"t": [], "cpu": [], "dt": [], "dens": [], "div": []}
    last = [0.0]

    def after_step():
        ts = sim.getTimeStep()
        now = tm.getTime()
        _record(rec, now - last[0], ts.getNumIterations(), ts.getValueUInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS_V))
        last[0] = now

    base.setTimeStepCB(after_step)
    base.runSimulation()
    ts = sim.getTimeStep()
    x = np.array(fm.getFieldBuffer("position"), dtype=np.float64)[:n]
    np.save(job["npy"], x)
    visc = fm.getViscosityBase()
    info = {
        "method": ts.getMethodName(),
        "viscosity": visc.getValueFloat(sph.Viscosity_Standard.VISCOSITY_COEFFICIENT),
        "viscosity_boundary": visc.getValueFloat(sph.Viscosity_Standard.VISCOSITY_COEFFICIENT_BOUNDARY),
        "max_error_pct": ts.getValueFloat(sph.TimeStepDFSPH.MAX_ERROR),
        "max_error_v_pct": ts.getValueFloat(sph.TimeStepDFSPH.MAX_ERROR_V),
        "cfl_method": sim.getValueInt(sph.Simulation.CFL_METHOD),
        "cfl_factor": sim.getValueFloat(sph.Simulation.CFL_FACTOR),
        "support": sim.getSupportRadius(),
        "fluid_volume": fm.getVolume(0),
        "boundary_particles": sum(sim.getBoundaryModel(i).numberOfParticles() for i in range(sim.numberOfBoundaryModels())
                                  if hasattr(sim.getBoundaryModel(i), "numberOfParticles")),
        "real_bytes": int(np.asarray(fm.getFieldBuffer("position")).dtype.itemsize),
    }
    base.cleanup()
    return _summary(rec, n, x, {"max_iterations": a.max_iterations, **info})


def child_ours(job):
    with contextlib.redirect_stdout(sys.stderr):
        import taichi as ti

        from ferro_art.engine.simulation import Simulation
        from ferro_art.scene import load_preset
    a = argparse.Namespace(**job["args"])
    sim = Simulation(load_preset(job["preset"]), arch="cpu")
    cap = a.fixed_dt
    for _ in range(3):  # compile every kernel of a step (not timed), then back to t = 0
        sim.step(max_dt=cap)
    sim.reset()
    n = sim.n
    np.save(job["x0_npy"], sim.positions().astype(np.float64))
    rec = {"t": [], "cpu": [], "dt": [], "dens": [], "div": []}
    clamped, limits = 0, {}
    while sim.time <= a.seconds:  # as the peer's stopAt: one step past it
        dt = sim.step(max_dt=cap)
        st = sim.stats
        _record(rec, dt, st.density_iterations, st.divergence_iterations)
        clamped += st.clamped
        limits[st.dt_limit] = limits.get(st.dt_limit, 0) + 1
    x = sim.positions().astype(np.float64)
    np.save(job["npy"], x)
    info = {  # public attributes only (the engine's wall model changes under this benchmark)
        "threads_cfg": ti.lang.impl.current_cfg().cpu_max_num_threads,
        "boundary_gamma": float(getattr(sim, "boundary_gamma", float("nan"))),
        "boundary_particles": int(getattr(sim.p, "n_boundary", 0)),
        "fluid_volume": sim.particle_mass / sim.scene.material.rest_density,
        "support": sim.h,
        "clamped_per_step": clamped / max(1, len(rec["dt"])),
        "dt_limits": limits,
    }
    return _summary(rec, n, x, {"max_iterations": a.max_iterations, **info})


# ---------------------------------------------------------------------------------------------
# the shared density estimator (numpy, cell list)
# ---------------------------------------------------------------------------------------------
def kernel_sum(xt, xs, vs, h):
    """sum_j vs_j W(|xt_i - xs_j|, h) for every target i (a source at the target itself counts W(0))."""
    from ferro_art.engine.kernels import cubic_np

    lo = np.minimum(xt.min(0), xs.min(0)) - 2 * h
    ct = np.floor((xt - lo) / h).astype(np.int64)
    cs = np.floor((xs - lo) / h).astype(np.int64)
    dims = np.maximum(ct.max(0), cs.max(0)) + 3

    def key(c):
        return (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]

    ks = key(cs)
    order = np.argsort(ks, kind="stable")
    ks = ks[order]
    out = np.zeros(len(xt))
    idx = np.arange(len(xt))
    for off in itertools.product((-1, 0, 1), repeat=3):
        kt = key(ct + np.array(off))
        a = np.searchsorted(ks, kt, "left")
        cnt = np.searchsorted(ks, kt, "right") - a
        tot = int(cnt.sum())
        if tot == 0:
            continue
        ti = np.repeat(idx, cnt)
        sj = order[np.repeat(a - (np.cumsum(cnt) - cnt), cnt) + np.arange(tot)]
        r = np.linalg.norm(xt[ti] - xs[sj], axis=1)
        out += np.bincount(ti, weights=vs[sj] * cubic_np(r, h), minlength=len(xt))
    return out


def plane_wall_table(h, n=2001):
    """Phi(d) = integral of W over the half space beyond a plane at distance d (0 <= d <= h), as a table.

    A(s) = 2 pi int_s^h W(r) r dr is W integrated over a plane at distance s; Phi(d) = int_d^h A(s) ds.
    The estimator's own wall: solid of rest density beyond each of the six faces, independent of how
    either code models its walls (numerical quadrature here, nothing taken from ferro-art's walls)."""
    from ferro_art.engine.kernels import cubic_np

    r = np.linspace(0.0, h, n)
    f = cubic_np(r, h) * r
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(r))])  # int_0^r W r dr
    A = 2 * np.pi * (cum[-1] - cum)
    cumA = np.concatenate([[0.0], np.cumsum(0.5 * (A[1:] + A[:-1]) * np.diff(r))])
    return r, cumA[-1] - cumA


class DensityCheck:
    """rho/rho0 of final positions, the same for both codes (see the module docstring)."""

    def __init__(self, a):
        self.dx, self.h = a.spacing, 2.0 * a.spacing
        self.size = np.full(3, a.box)
        self.d_tab, self.phi_tab = plane_wall_table(self.h)
        # gamma: a flat lattice (4 layers, ferro-art's: first layer half a spacing above the floor) reads rest
        # density at its first layer, away from the side walls (the rule of ferro-art's calibrate_boundary)
        m = int(round(a.box / self.dx))
        g = (np.arange(m) + 0.5) * self.dx
        X, Y, Z = np.meshgrid(g, g, g[:4], indexing="ij")
        pool = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
        rf = kernel_sum(pool, pool, np.full(len(pool), self.dx**3), self.h)
        floor = (pool[:, 2] < self.dx) & np.all((pool[:, :2] > self.h) & (pool[:, :2] < self.size[:2] - self.h), axis=1)
        self.gamma = 1.0
        self.gamma = float(np.median((1.0 - rf[floor]) / self.wall(pool[floor])))

    def wall(self, x):
        """gamma * sum over the six faces of Phi(distance to the face) (0 beyond h)."""
        d = np.concatenate([x, self.size - x], axis=1)  # distances to the six faces
        return self.gamma * np.interp(np.clip(d, 0.0, self.h), self.d_tab, self.phi_tab).sum(axis=1)

    def __call__(self, x, vol):
        inside = np.all((x >= 0) & (x <= self.size), axis=1)
        rf = kernel_sum(x, x, np.full(len(x), vol), self.h)
        rho = rf + self.wall(x)
        interior = np.minimum(x, self.size - x).min(axis=1) > self.h
        return {
            "err_all": float(np.maximum(rho - 1.0, 0.0).mean()),
            "err_int": float(np.where(interior, np.maximum(rf - 1.0, 0.0), 0.0).mean()),
            "rho_max": float(rho.max()),
            "interior_frac": float(interior.mean()),
            "outside_box": int((~inside).sum()),
            "z_mean": float(x[:, 2].mean()),
        }


# ---------------------------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------------------------
def gl_dir(site, scratch):
    libs = os.path.join(site, "pysplishsplash.libs")
    d = os.path.join(scratch, "gl")
    os.makedirs(d, exist_ok=True)
    for name, pattern in GL_NAMES.items():
        found = sorted(glob.glob(os.path.join(libs, pattern)))
        if not found:
            continue  # a wheel without it: the system's own library is used
        link = os.path.join(d, name)
        if os.path.islink(link) or os.path.exists(link):
            os.remove(link)
        os.symlink(found[0], link)
    return d


def run_child(kind, job, a, workdir):
    jpath = os.path.join(workdir, "job.json")
    out = os.path.join(workdir, "result.json")
    job = dict(job, out=out)
    with open(jpath, "w") as f:
        json.dump(job, f)
    env = dict(os.environ)
    threads = str(a.threads)
    env.update(OMP_NUM_THREADS=threads, TI_CPU_MAX_NUM_THREADS=threads, OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if kind == "peer":
        env["PYTHONPATH"] = os.pathsep.join([a.peer_site] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env["LD_LIBRARY_PATH"] = os.pathsep.join([a.gl_dir] + ([env["LD_LIBRARY_PATH"]] if env.get("LD_LIBRARY_PATH") else []))
        if a.omp_wait_policy:
            env["OMP_WAIT_POLICY"] = a.omp_wait_policy
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, "--job", jpath]
    with open(os.path.join(workdir, "child.log"), "w") as log:
        t0 = time.perf_counter()
        p = subprocess.run(cmd, env=env, cwd=workdir, stdout=log, stderr=subprocess.STDOUT, timeout=a.child_timeout)
        elapsed = time.perf_counter() - t0
    if p.returncode != 0 or not os.path.exists(out):
        tail = open(os.path.join(workdir, "child.log"), errors="replace").read()[-1500:]
        raise RuntimeError(f"{kind} child failed (rc {p.returncode}); log {workdir}/child.log:\n{tail}")
    with open(out) as f:
        res = json.load(f)
    res["process_s"] = elapsed
    return res


def loadavg():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        one, five, fifteen = os.getloadavg()
        return f"load average: {one:.2f}, {five:.2f}, {fifteen:.2f}"


COLS = [("ms/part-step", "ms_per_particle_step", "{:.5f}"), ("sim-s/wall-s", "sim_per_wall", "{:.4f}"),
        ("steps", "steps", "{:.0f}"), ("dens it", "density_its", "{:.2f}"), ("div it", "divergence_its", "{:.2f}"),
        ("err_all %", "err_all_pct", "{:.4f}"), ("err_int %", "err_int_pct", "{:.4f}"),
        ("cpu/wall", "cpu_per_wall", "{:.2f}"), ("wall s", "wall_s", "{:.1f}")]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--peer-site", default=None, help="directory pysplishsplash was pip-installed into (--target)")
    ap.add_argument("--seconds", type=float, default=0.35, help="simulated seconds per run (lands at 0.2 s)")
    ap.add_argument("--spacing", type=float, default=0.02)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fixed-dt", type=float, default=0.004, help="fixed step, and the cap of the adaptive runs")
    ap.add_argument("--tsv", default=None, help="append one tab-separated line per code and mode")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", default="fixed,cfl", help="comma list of fixed, cfl")
    ap.add_argument("--box", type=float, default=2.0, help="container edge (m)")
    ap.add_argument("--cube", type=float, default=0.4, help="fluid cube edge (m): 0.4 / 0.02 -> 20^3 = 8,000 particles")
    ap.add_argument("--drop", type=float, default=0.2, help="height of the cube's bottom (m): lands at 0.2 s, 2 m/s")
    ap.add_argument("--viscosity", type=float, default=1e-3, help="kinematic viscosity (m^2/s), both codes")
    ap.add_argument("--density-tol", type=float, default=5e-4, help="fraction (0.05 %%)")
    ap.add_argument("--divergence-tol", type=float, default=1e-3, help="fraction (0.1 %%)")
    ap.add_argument("--min-iterations", type=int, default=2)
    ap.add_argument("--max-iterations", type=int, default=100)
    ap.add_argument("--peer-boundary", choices=sorted(PEER_BOUNDARY), default="volmap",
                    help="volmap: Bender 2019 volume maps (the peer's default); densmap: Koschier 2017 density maps "
                         "(like ferro-art's new walls.py); akinci: one layer of particles (like ferro-art's old walls)")
    ap.add_argument("--omp-wait-policy", choices=["active", "passive"], default=None,
                    help="OMP_WAIT_POLICY for the peer (default: libgomp's own; on a machine that other work "
                         "keeps busy, its threads' spinning at barriers can cost more than their work)")
    ap.add_argument("--scratch", default="/tmp/peer/run")
    ap.add_argument("--child-timeout", type=float, default=1800)
    ap.add_argument("--child", choices=["peer", "ours"], help=argparse.SUPPRESS)
    ap.add_argument("--job", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)

    if a.child:
        with open(a.job) as f:
            job = json.load(f)
        res = (child_peer if a.child == "peer" else child_ours)(job)
        with open(job["out"], "w") as f:
            json.dump(res, f)
        return 0

    site = a.peer_site
    if not site or not glob.glob(os.path.join(site, "pysplishsplash*.so")):
        print(SETUP.format(site=site or "(no --peer-site given)"))
        return 2
    a.peer_site = os.path.abspath(site)
    os.makedirs(a.scratch, exist_ok=True)
    a.gl_dir = gl_dir(a.peer_site, a.scratch)
    B, lo, hi, n = scene_geometry(a)
    modes = [m for m in a.modes.split(",") if m]
    args_json = {k: v for k, v in vars(a).items()}
    print(f"# peer-bench: falling cube {n}^3 = {n**3} particles, spacing {a.spacing} m, box {B} m, "
          f"cube [{', '.join(f'{v:.3g}' for v in lo)}]..[{', '.join(f'{v:.3g}' for v in hi)}], "
          f"{a.seconds} s simulated, {a.threads} threads, tol density {100 * a.density_tol:g} % "
          f"divergence {100 * a.divergence_tol:g} %, nu {a.viscosity:g}, peer boundary {a.peer_boundary}, "
          f"peer OMP_WAIT_POLICY {a.omp_wait_policy or '(default)'}")
    print(f"# before: {loadavg()}  (cores: {os.cpu_count()})")
    check = DensityCheck(a)

    runs = {}  # (mode, code) -> [result]
    for mode in modes:
        for r in range(a.repeats):
            for code in ("peer", "ours"):  # interleaved
                wd = os.path.join(a.scratch, f"{mode}-{code}-{r}")
                shutil.rmtree(wd, ignore_errors=True)
                os.makedirs(wd)
                job = {"args": args_json, "workdir": wd, "npy": os.path.join(wd, "x.npy"),
                       "x0_npy": os.path.join(wd, "x0.npy")}
                if code == "peer":
                    sd = os.path.join(a.scratch, f"peer-scene-{mode}")
                    if r == 0:
                        shutil.rmtree(sd, ignore_errors=True)
                        os.makedirs(sd)
                        peer_scene(a, mode, sd)
                    job["scene"] = os.path.join(sd, "scene.json")
                else:
                    job["preset"] = ferro_preset(a, mode)
                res = run_child(code, job, a, wd)
                x, x0 = np.load(job["npy"]), np.load(job["x0_npy"])
                res.update(check(x, res["fluid_volume"]))
                res["initial_err_all"] = check(x0, res["fluid_volume"])["err_all"]
                res["err_all_pct"], res["err_int_pct"] = 100 * res["err_all"], 100 * res["err_int"]
                runs.setdefault((mode, code), []).append((res, x0))
                print(f"#   {mode:5s} {code:4s} #{r}: {res['wall_s']:.1f} s wall, {res['steps']} steps, "
                      f"{res['ms_per_particle_step']:.5f} ms/part-step", flush=True)

    # same start? (lattice of both codes)
    (_, x0p), (_, x0o) = runs[(modes[0], "peer")][0], runs[(modes[0], "ours")][0]
    def rows_sorted(x):
        return x[np.lexsort(np.round(x / a.spacing * 4).T[::-1])]

    same = len(x0p) == len(x0o) and bool(np.abs(rows_sorted(x0p) - rows_sorted(x0o)).max() < 1e-5)
    print(f"# N: peer {len(x0p)}, ours {len(x0o)}; identical initial lattice: {same}")
    print(f"# after: {loadavg()}")
    print(f"# median of {a.repeats} (interleaved peer/ours); err = mean max(rho/rho0-1, 0) by our estimator "
          f"(estimator wall gamma {check.gamma:.3f}); tolerance {100 * a.density_tol:g} %")
    head = "mode   code  " + "  ".join(f"{c:>12s}" for c, _, _ in COLS)
    print(head)
    rows = []
    for mode in modes:
        for code in ("peer", "ours"):
            rs = [r for r, _ in runs[(mode, code)]]
            med = {k: statistics.median(r[k] for r in rs) for _, k, _ in COLS}
            rows.append((mode, code, med, rs))
            print(f"{mode:6s} {code:5s}" + "  ".join(f"{fmt.format(med[k]):>12s}" for _, k, fmt in COLS))
    for mode in modes:
        p = next(m for md, c, m, _ in rows if md == mode and c == "peer")
        o = next(m for md, c, m, _ in rows if md == mode and c == "ours")
        print(f"# {mode}: ours/peer time per particle-step = {o['ms_per_particle_step'] / p['ms_per_particle_step']:.2f}x, "
              f"sim-s per wall-s ours/peer = {o['sim_per_wall'] / p['sim_per_wall']:.2f}x")
    for mode, code, _, rs in rows:
        r = rs[0]
        extra = (f"dt {r['dt_min'] * 1e3:.3g}..{r['dt_max'] * 1e3:.3g} ms, hit max_iterations {r['max_its_hit']}x, "
                 f"rho_max {r['rho_max']:.3f}, outside box {r['outside_box']}, z_mean {r['z_mean']:.3f}, "
                 f"initial err_all {100 * r['initial_err_all']:.3f} %, V_f {r['fluid_volume']:.3g}, "
                 f"support {r['support']:.3g}, boundary particles {r['boundary_particles']}")
        if code == "ours":
            extra += f", clamped/step {r['clamped_per_step']:.1f}, gamma {r['boundary_gamma']:.3f}, dt limits {r['dt_limits']}, Taichi threads {r['threads_cfg']}"
        else:
            extra += f", peer params: maxError {r['max_error_pct']:g} %, maxErrorV {r['max_error_v_pct']:g} %, cflMethod {r['cfl_method']}, nu {r['viscosity']:g}/{r['viscosity_boundary']:g}"
        print(f"# {mode} {code}: {extra}")
    print("# differs: pressure solve -- peer (source of the 2.19 era): Jacobi on the full sum_j a_ij p_j residual, "
          "warm starts at half the last pressure (clamped); ours: Jacobi on the diagonal a_i with the predicted-density "
          "residual, full warm start (both relax 0.5, clamp p >= 0, stop on the mean positive error); the peer "
          "updates in every iteration it counts, ours counts updates (+1 residual pass); ours clamps particles into "
          "the box (enforce_container), no density pressure below 8 neighbours, no divergence pressure below 20 "
          "neighbours or rho < 0.999 rho0 (peer: below 20 neighbours); "
          "walls: peer per --peer-boundary (maps: precomputed on a grid over the box, particles: its own "
          "triangle sampling of the mesh), ours engine/walls.py's density map of the box (the fluid's image, steepened), times a gamma "
          "that calibrates on fluid resting on the floor (1.0 in this scene, which starts in the air); "
          "CFL -- peer 0.5*0.4*2r/|v + a dt| = 0.2 dx/v, ours 0.4*h/v = 0.8 dx/v plus an acceleration limit; "
          "kernels: peer tabulated cubic spline, ours analytic cubic, h = 2 dx in both; viscosity: same formula, "
          "peer boundary term rho0 V_b/rho_i, ours V_b; peer float32 (real_bytes 4), ours float32")
    if a.tsv:
        with open(a.tsv, "a") as f:
            for mode, code, med, _ in rows:
                f.write("\t".join(["peer_splishsplash", code, mode, str(n**3), str(a.threads), f"{a.spacing:g}"]
                                  + [fmt.format(med[k]) for _, k, fmt in COLS]) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
