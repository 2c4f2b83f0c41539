"""A show, measured like a performer runs it: a real `ferro-art live` process, a real OSC client,
and an independent reader of the frames it streams.

    python benchmarks/bench_live.py [PRESET] [--steady 15] [--resets 100] [--switches 20] [--reloads 10]
                                    [--burst 20000] [--quick] [--profile]

The preset (default presets/live.toml) is copied with two variants into a temporary folder, the
show: b (1.25x the fluid, within the preset's particles.capacity, and another magnet strength:
it shares a's fields) and c (a lower container: its own fields).
The live process streams raw RGB to its stdout (`--stream -`); this script reads it frame by frame
and stamps each frame as it arrives, so fps and stalls are what a receiver sees. Phases:

1. steady: OSC moves magnet 0 every 0.37 s -> delivered fps, input-to-frame latency, realtime
   (simulated seconds per wall second, from /stats.json), and which limit set the steps' dt
   (/stats.json's dt_limits, summed over the stats windows of the phase: max_dt, cfl,
   acceleration, frame (the step shortened to land on the frame's end), ...).
   --profile runs live with --profile: ms per stage of the simulation and of the renderer in the
   printed ms (each stage then waits for its kernels, which costs time at every step).
2. resets (/ferro/reset every 0.25 s), switches (/ferro/preset b, c, a in turn every 1 s), reloads (the
   playing preset's file rewritten with a new magnet strength every 1.5 s).
   -> the worst 3-second window against the steady rate, the longest frame gap after each kind
   of event, resident memory before/after (VmRSS of the live process), builds (must stay at the
   number prepared at start).
3. burst: an unpaced burst of --burst messages from a separate client process; received, kernel
   drops, and whether the last value was applied.
"""
import argparse
import json
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from pythonosc.udp_client import SimpleUDPClient

ROOT = Path(__file__).resolve().parents[1]


def rss_mb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None


def free_port():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def set_strength(text, factor=None, value=None):
    """The first magnet's strength times ``factor`` (or set to ``value``)."""
    def sub(m):
        v = value if value is not None else float(m.group(1)) * factor
        return f"strength = {v:g}"
    return re.sub(r"^strength = ([0-9.e+-]+)", sub, text, count=1, flags=re.M)


def make_show(preset: Path, folder: Path):
    text = preset.read_text()
    a = folder / "a.toml"
    a.write_text(text)
    # B: more fluid (1.25x: within live.toml's particles.capacity, so it shares A's fields) and another
    # magnet strength
    b_text = re.sub(r"^max = \[([^,]+), ([^,]+), ([^\]]+)\]", lambda m: f"max = [{m.group(1)}, {m.group(2)}, "
                    f"{float(m.group(3)) * 1.25:g}]", text, count=1, flags=re.M)
    b_text = set_strength(b_text, 1.5)
    assert b_text != text, "could not derive the second preset"
    (folder / "b.toml").write_text(b_text)
    # C: another container (a lower lid): another shape, its own fields
    c_text = re.sub(r"^size = \[([^,]+), ([^,]+), ([^\]]+)\]", lambda m: f"size = [{m.group(1)}, {m.group(2)}, "
                    f"{float(m.group(3)) * 0.75:g}]", text, count=1, flags=re.M)
    assert c_text != text, "could not derive the third preset"
    (folder / "c.toml").write_text(c_text)
    return a


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("preset", nargs="?", default=str(ROOT / "presets" / "live.toml"))
    ap.add_argument("--steady", type=float, default=15.0)
    ap.add_argument("--resets", type=int, default=100)
    ap.add_argument("--switches", type=int, default=20)
    ap.add_argument("--reloads", type=int, default=10)
    ap.add_argument("--burst", type=int, default=20000)
    ap.add_argument("--quick", action="store_true", help="short phases (a smoke run)")
    ap.add_argument("--arch", default="auto")
    ap.add_argument("--profile", action="store_true", help="run live with --profile (ms per stage, synchronised)")
    a = ap.parse_args()
    if a.quick:
        a.steady, a.resets, a.switches, a.reloads, a.burst = 5.0, 10, 4, 2, 2000
    tmp = Path(tempfile.mkdtemp(prefix="ferro-bench-live-"))
    show_a = make_show(Path(a.preset), tmp)
    stats_file = tmp / "stats.json"
    port = free_port()
    cmd = [sys.executable, "-m", "ferro_art.cli", "live", str(show_a), "--osc", f"127.0.0.1:{port}",
           "--stream", "-", "--stats-file", str(stats_file), "--arch", a.arch] + (["--profile"] if a.profile else [])
    t_launch = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp, bufsize=0)
    err_lines = []
    threading.Thread(target=lambda: [err_lines.append(l.decode(errors="replace").rstrip()) for l in proc.stderr],
                     daemon=True).start()

    def stats():
        try:
            return json.loads(stats_file.read_text())
        except (OSError, ValueError):
            return {}

    # the frame size comes from the preset (render.width x height); the reader needs it
    from ferro_art.scene import load_preset

    sc = load_preset(show_a)
    w, h = sc.render.width, sc.render.height
    fsize = w * h * 3
    stamps = []

    def reader():
        buf = proc.stdout
        while True:
            got = 0
            while got < fsize:
                chunk = buf.read(fsize - got)
                if not chunk:
                    return
                got += len(chunk)
            stamps.append(time.monotonic())

    threading.Thread(target=reader, daemon=True).start()
    while not stamps or not stats().get("show"):
        if proc.poll() is not None:
            print("\n".join(err_lines[-20:]))
            raise SystemExit("live process ended before its first frame")
        time.sleep(0.1)
    t_first = stamps[0]
    st0 = stats()
    print(f"show prepared and first frame after {t_first - t_launch:.1f} s; show {st0.get('show')}; "
          f"builds {st0.get('events', {}).get('builds')}")
    c = SimpleUDPClient("127.0.0.1", port)
    events = []  # (kind, t)

    # 1. steady
    time.sleep(1.0)
    rss_before = rss_mb(proc.pid)
    t0 = time.monotonic()
    lat, rt = [], []
    windows = {}  # stats window (its last frame) -> its dt_limits: each window counted once
    k = 0
    while time.monotonic() - t0 < a.steady:
        c.send_message("/ferro/magnet/0/position", [0.3 + 0.4 * (k % 2), 0.5, 0.3])
        k += 1
        time.sleep(0.37)
        st = stats()
        if st.get("latency_ms") is not None:
            lat.append(st["latency_ms"])
        if st.get("realtime"):
            rt.append(st["realtime"])
        if st.get("frame") and st.get("dt_limits") is not None:
            windows[st["frame"]] = st["dt_limits"]
    t1 = time.monotonic()
    steady = [s for s in stamps if t0 <= s < t1]
    steady_fps = len(steady) / (t1 - t0)
    st = stats()
    print(f"steady: {steady_fps:.2f} fps delivered (target {st.get('target_fps')}), realtime median "
          f"{statistics.median(rt) if rt else float('nan'):.3f}, latency median "
          f"{statistics.median(lat) if lat else float('nan'):.0f} ms p90 "
          f"{sorted(lat)[int(0.9 * (len(lat) - 1))] if lat else float('nan'):.0f} ms; "
          f"dt {st.get('dt_ms')} ms ({st.get('dt_limit')}), steps/frame {st.get('sim_steps_per_frame')}; "
          f"ms {st.get('ms')}")
    limits = {}
    for w_limits in windows.values():
        for name, n in w_limits.items():
            limits[name] = limits.get(name, 0) + n
    total = sum(limits.values())
    print(f"realtime: median {statistics.median(rt) if rt else float('nan'):.3f}, min "
          f"{min(rt, default=float('nan')):.3f}, max {max(rt, default=float('nan')):.3f} simulated s per wall s "
          f"(clock {st.get('clock')})")
    print(f"dt limits over {len(windows)} stats windows ({total} steps): " + (", ".join(
        f"{name} {n} ({n / total * 100:.0f} %)" for name, n in sorted(limits.items(), key=lambda kv: -kv[1]))
        if total else "none (no dt_limits in /stats.json)"))

    # 2. resets, switches, reloads
    t_stress0 = time.monotonic()
    phases = {"resets": [time.monotonic(), None]}
    for _ in range(a.resets):
        c.send_message("/ferro/reset", [])
        events.append(("reset", time.monotonic()))
        time.sleep(0.25)
    phases["resets"][1] = phases.setdefault("switches", [time.monotonic(), None])[0]
    names = ["b", "c", "a"]  # b shares a's fields (reset with b's values), c has its own
    for i in range(a.switches):
        c.send_message("/ferro/preset", names[i % 3])
        events.append(("switch", time.monotonic()))
        time.sleep(1.0)
    if a.switches % 3:  # back on a.toml for the reloads
        c.send_message("/ferro/preset", "a")
        time.sleep(1.0)
    phases["switches"][1] = phases.setdefault("reloads", [time.monotonic(), None])[0]
    base = show_a.read_text()
    for i in range(a.reloads):
        s = 0.3 + 0.045 * i  # never the preset's own 0.5: each write is a change
        new_text = set_strength(base, value=s)
        assert new_text != base
        show_a.write_text(new_text)
        events.append(("reload", time.monotonic()))
        time.sleep(1.5)
    t_stress1 = time.monotonic()
    phases["reloads"][1] = t_stress1
    time.sleep(1.0)
    rss_after = rss_mb(proc.pid)
    st = stats()
    ev = st.get("events", {})
    # worst 3-s window of delivered frames during the stress phases
    win = 3.0
    during = [s for s in stamps if t_stress0 <= s <= t_stress1]
    worst = min((sum(1 for s in during if t <= s < t + win) for t in
                 [t_stress0 + 0.25 * i for i in range(int((t_stress1 - t_stress0 - win) / 0.25) + 1)]), default=0)
    print(f"stress: {ev.get('resets')} resets, {ev.get('switches')} switches, {ev.get('reloads')} reloads applied "
          f"(sent {a.resets}/{a.switches}/{a.reloads}); builds {ev.get('builds')} (at start {st0.get('events', {}).get('builds')})")
    for name, (pa, pb) in phases.items():
        fr = [s for s in stamps if pa <= s <= pb]
        if pb - pa < win:  # no whole window fits: say so instead of a 0 % "worst window"
            print(f"  {name}: {pb - pa:.1f} s, shorter than a {win:.0f}-s window; "
                  f"{len(fr) / max(pb - pa, 1e-9):.2f} fps over the phase")
            continue
        w = min(sum(1 for s in fr if t <= s < t + win) for t in
                [pa + 0.25 * i for i in range(int((pb - pa - win) / 0.25) + 1)])
        print(f"  {name}: worst {win:.0f}-s window {w} frames = {w / (win * steady_fps) * 100:.0f} % of steady; "
              f"{len(fr) / (pb - pa):.2f} fps over the phase")
    print(f"time to apply at the frame boundary (max): {ev.get('max_ms')} ms; a request waits at most one "
          f"frame period for the boundary, and shows in the frame after it")
    print(f"worst {win:.0f}-s window: {worst} frames = {worst / (win * steady_fps) * 100:.0f} % of steady "
          f"({win * steady_fps:.1f}); overall {len(during) / (t_stress1 - t_stress0):.2f} fps")

    def gap_after(kind):
        gaps = []
        for kd, te in events:
            if kd != kind:
                continue
            fr = [s for s in stamps if te - 0.2 <= s <= te + 1.0]
            gaps.append(max((b - a_ for a_, b in zip(fr, fr[1:])), default=float("nan")))
        return gaps

    for kind in ("reset", "switch", "reload"):
        g = gap_after(kind)
        if g:
            print(f"longest frame gap within 1 s after a {kind}: max {max(g) * 1e3:.0f} ms, median "
                  f"{statistics.median(g) * 1e3:.0f} ms (steady period {1e3 / steady_fps:.0f} ms)")
    print(f"resident memory: {rss_before:.0f} MB before, {rss_after:.0f} MB after "
          f"({(rss_after / rss_before - 1) * 100:+.1f} %)")

    def deeper(factor):
        return re.sub(r"^max = \[([^,]+), ([^,]+), ([^\]]+)\]", lambda m: f"max = [{m.group(1)}, {m.group(2)}, "
                      f"{float(m.group(3)) * factor:g}]", base, count=1, flags=re.M)

    # 2b. a reload with 1.5x the fluid (within particles.capacity): the same fields, no build
    builds0 = stats().get("events", {}).get("builds")
    time.sleep(1.1)
    t_req = time.monotonic()
    show_a.write_text(deeper(1.5))
    time.sleep(2.5)
    fr = [s for s in stamps if s >= t_req]
    gaps = [b - a_ for a_, b in zip(fr, fr[1:])]
    st = stats()
    print(f"reload with 1.5x the fluid (within the capacity): builds {st.get('events', {}).get('builds')} "
          f"(before {builds0}), longest frame gap {max(gaps, default=float('nan')) * 1e3:.0f} ms")

    # 2c. a reload past the capacity (4x the fluid): a new shape, the one case that builds, on the loop's thread
    builds0 = stats().get("events", {}).get("builds")
    time.sleep(1.1)
    t_req = time.monotonic()
    show_a.write_text(deeper(4.0))
    while stats().get("events", {}).get("builds") == builds0 and time.monotonic() - t_req < 300:
        time.sleep(0.2)
    time.sleep(2.0)
    ev = stats().get("events", {})
    fr = [s for s in stamps if s >= t_req]
    gaps = [b - a_ for a_, b in zip(fr, fr[1:])]
    print(f"reload past the capacity (a new shape): built in {ev.get('build_seconds', [None])[-1]} s on the loop's thread; "
          f"longest frame gap {max(gaps, default=float('nan')) * 1e3:.0f} ms")

    # 3. burst
    if a.burst:
        before = stats().get("osc", {})
        code = (
            "import sys\nfrom pythonosc.udp_client import SimpleUDPClient\n"
            f"c = SimpleUDPClient('127.0.0.1', {port})\n"
            f"n = {a.burst}\n"
            "for i in range(n):\n    c.send_message('/ferro/magnet/0/strength', (i + 1) / n)\n"
        )
        tb = time.monotonic()
        subprocess.run([sys.executable, "-c", code], check=True)
        sent_s = time.monotonic() - tb
        time.sleep(3.0)
        after = stats().get("osc", {})
        got = after.get("received", 0) - before.get("received", 0)
        drops = (after.get("kernel_drops") or 0) - (before.get("kernel_drops") or 0)
        mag = stats().get("magnets", [{}])[0]
        # normalized 1.0 = the top of the range: twice the preset's strength (docs/osc.md)
        top = 2 * sc.magnets[0].strength
        print(f"burst: {a.burst} messages in {sent_s:.2f} s; received {got} ({got / a.burst * 100:.1f} %), kernel drops "
              f"{drops}; last value applied: {abs(mag.get('strength', 0) - top) < 1e-6 * max(1, abs(top))} "
              f"(strength {mag.get('strength')} SI, expected {top})")
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    print(f"live process exit code {proc.returncode}")
    tb = [l for l in err_lines if "Traceback" in l]
    if tb:
        print("stderr had a traceback:\n" + "\n".join(err_lines[-30:]))


if __name__ == "__main__":
    main()
