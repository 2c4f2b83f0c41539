"""All-pairs dipole product throughput: Taichi kernel vs vectorised numpy, and vs the fp32 FMA peak.

    python benchmarks/bench_allpairs.py [--arch cpu|cuda|auto] [--sizes 4096 16384 40960] [--tsv FILE]

For each N: the Taichi product ``sum_{i != j} T(x_j - x_i) m_i`` (the kernel launch alone, as
``MagnetizationSolver.product_seconds`` times it, best of ``--repeats``; and the whole public
``dipole_sum`` call, numpy in and out), next to the
numpy reference ``dipole_sum_numpy`` in float32 and float64 (chunks of 256 targets to bound
memory; for N > 4096 numpy runs a subset of targets and its full time is extrapolated
linearly in the number of targets -- printed as "est."). Pair interactions per second,
GFLOP/s at ``FLOPS_PER_PAIR`` (31; FMA = 2, rsqrt = 1), ms per product, ratio to numpy.

The fp32 FMA peak of this CPU is given two ways:
  theoretical = cores x MHz (/proc/cpuinfo) x lanes (16 with avx512f, 8 with avx2) x FMA
                units (2 assumed: Xeon server cores) x 2 flops;
  measured    = a Taichi kernel of pure multiply-adds whose inner loop LLVM vectorises
                (8 unmergeable chains of 16 dependent steps per element); Taichi's code
                stays latency bound there, so it is a lower bound on the peak.
and the product's GFLOP/s is printed as a percentage of the theoretical peak (the measured
loop is slower than the product kernel itself, so it is no peak; it is printed for reference).
"""
import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from ferro_art.engine import backend  # noqa: E402


def cpu_info():
    flags, mhz, model = set(), [], "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                k, _, v = line.partition(":")
                k = k.strip()
                if k == "flags":
                    flags = set(v.split())
                elif k == "cpu MHz":
                    mhz.append(float(v))
                elif k == "model name":
                    model = v.strip()
    except OSError:
        pass
    cores = os.cpu_count() or 1
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    fma_units = 2 if "fma" in flags else 1
    ghz = (max(mhz) if mhz else 2000.0) / 1000.0
    peak = cores * ghz * lanes * fma_units * 2
    how = f"{cores} cores x {ghz:.2f} GHz x {lanes} f32 lanes x {fma_units} FMA units x 2 flops"
    return model, peak, how


def measured_fma_peak(ti):
    """GFLOP/s of a Taichi loop of pure multiply-adds (LLVM vectorises it over i).

    8 chains with different multipliers (so LLVM cannot merge them, which it does for chains
    that differ only in their start value) of 16 dependent steps each. Taichi's code keeps each
    chain's latency in the way, so this is what Taichi-generated code reaches, a lower bound on
    the hardware peak, not the peak itself.
    """
    n_inner, chains, depth = 2048, 8, 16
    src = ti.field(ti.f32, shape=n_inner)
    out = ti.field(ti.f32, shape=4096)
    src.from_numpy((0.5 + 0.4 * np.random.default_rng(0).random(n_inner)).astype(np.float32))

    @ti.kernel
    def fma_loop(n_outer: ti.i32, n_in: ti.i32):
        for j in range(n_outer):
            acc = 0.0
            for i in range(n_in):
                x = src[i] + 1e-6 * j
                xs = ti.Vector([x + 0.01 * k for k in ti.static(range(chains))])
                y = xs
                for _ in ti.static(range(depth)):
                    y = y * xs + 0.001
                acc += y.sum()
            out[j] = acc

    fma_loop(16, n_inner)
    ti.sync()
    best = np.inf
    n_outer = 512
    for _ in range(3):
        t = time.perf_counter()
        fma_loop(n_outer, n_inner)
        ti.sync()
        best = min(best, time.perf_counter() - t)
    return 2.0 * chains * depth * n_inner * n_outer / best / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default="auto", choices=backend.ARCHES)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096, 16384, 40960])
    ap.add_argument("--repeats", type=int, default=3, help="minimum repeats (best of)")
    ap.add_argument("--numpy-targets", type=int, default=1024, help="numpy subset size for N > 4096")
    ap.add_argument("--tsv", default="", help="append bench/arch/N/stage/ms lines to this file "
                    "(the Taichi product alone, and dipole_sum with its copies)")
    args = ap.parse_args()

    arch = backend.init(args.arch)
    import taichi as ti

    from ferro_art.engine import magnetization as mz

    model, peak_theory, how = cpu_info()
    print(f"arch={arch}  cpu={model}  python={platform.python_version()}  taichi={ti.__version__}")
    print(f"load average (other jobs share this machine): {os.getloadavg()}")
    print(f"flops per pair counted: {mz.FLOPS_PER_PAIR} (FMA = 2, rsqrt = 1)")
    peak_meas = measured_fma_peak(ti) if arch == "cpu" else float("nan")
    if arch == "cpu":
        print(f"fp32 FMA peak, theoretical: {peak_theory:.1f} GFLOP/s  ({how})")
        print(f"fp32 FMA loop measured in Taichi (not tight: slower than the product kernel; a lower bound): {peak_meas:.1f} GFLOP/s")
    print()
    hdr = (f"{'N':>6} {'ti ms':>8} {'ti+copy ms':>10} {'Gpair/s':>8} {'GFLOP/s':>8} {'%peak th':>8} "
           f"{'np32 ms':>10} {'np64 ms':>10} {'x np32':>7} {'x np64':>7} {'max rel err':>11}")
    print(hdr)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.sizes:
        # particles at about one spacing apart in a cube (spacing 1 mm, chi 3)
        side = n ** (1.0 / 3.0)
        x = rng.random((n, 3)) * side * 1e-3
        h = rng.normal(size=(n, 3)) * 1e3
        solver = mz.MagnetizationSolver(n)
        xf = ti.Vector.field(3, ti.f32, shape=n)
        xf.from_numpy(x.astype(np.float32))
        chi, s = 3.0, 1e-3
        solver.configure(xf, n, s**3, chi, s)
        got = solver.dipole_sum(h)  # compiles
        best_k = np.inf
        solver.profile = True  # product_seconds: the synchronised kernel launch alone
        # the machine is shared: best of enough repeats to fill ~1.5 s per size
        for _ in range(max(args.repeats, min(60, int(5e9 / (float(n) * n))))):
            before = solver.product_seconds
            solver.dipole_sum(h)
            best_k = min(best_k, solver.product_seconds - before)
        solver.profile = False
        best_c = np.inf
        for _ in range(max(2, args.repeats // 2)):
            t = time.perf_counter()
            solver.dipole_sum(h)
            best_c = min(best_c, time.perf_counter() - t)
        pairs = float(n) * n
        gpair = pairs / best_k / 1e9
        gflops = gpair * mz.FLOPS_PER_PAIR
        # numpy reference on all targets (N <= 4096) or a subset, extrapolated linearly
        nt = n if n <= 4096 else min(n, args.numpy_targets)
        tg = rng.choice(n, nt, replace=False) if nt < n else None
        t = time.perf_counter()
        ref64 = chi * s**3 * mz.dipole_sum_numpy(x, h, s, targets=tg)
        np64 = (time.perf_counter() - t) * n / nt
        t = time.perf_counter()
        mz.dipole_sum_numpy(x, h, s, targets=tg, dtype=np.float32)
        np32 = (time.perf_counter() - t) * n / nt
        sub = got if tg is None else got[tg]
        err = np.abs(sub - ref64).max() / np.abs(ref64).max()
        est = " est." if nt < n else ""
        print(f"{n:>6} {best_k*1e3:>8.2f} {best_c*1e3:>10.2f} {gpair:>8.3f} {gflops:>8.1f} "
              f"{100*gflops/peak_theory:>7.1f}% "
              f"{np32*1e3:>10.0f}{est:5} {np64*1e3:>10.0f}{est:5} {np32/best_k:>7.1f} {np64/best_k:>7.1f} {err:>11.2e}")
        rows.append((n, best_k, np32, np64))
        if args.tsv:
            with open(args.tsv, "a") as f:
                f.write(f"allpairs\t{arch}\t{n}\tproduct kernel\t{best_k * 1e3:.4f}\n")
                f.write(f"allpairs\t{arch}\t{n}\tdipole_sum (numpy in and out)\t{best_c * 1e3:.4f}\n")
    if arch == "cpu":
        print(f"\ntargets: >= 40x numpy (float32 column is the stricter one) and >= 30 % of the "
              f"theoretical fp32 FMA peak ({peak_theory:.0f} GFLOP/s)")
    if any(n > 4096 for n in args.sizes):
        print(f"numpy for N > 4096: {args.numpy_targets} random targets timed, full time extrapolated (est.)")


if __name__ == "__main__":
    main()
