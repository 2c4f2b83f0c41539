"""OSC under an unpaced burst while a real `ferro-art live` process plays a preset.

    python benchmarks/bench_osc_burst.py [PRESET] [--count 20000] [--bursts 3] [--client raw|pythonosc]

Starts `ferro-art live PRESET --osc 127.0.0.1:PORT --stats-file FILE` in its own process, waits
until it plays (the stats file shows frame > 0), then, from a separate client process, sends
``--count`` messages ``/ferro/magnet/0/strength f`` as fast as the client can (no pacing) with
increasing values that end at a value of their own per burst (burst j ends at u = 1 - 0.1 j,
normalised). After each burst it waits until the server has drained its socket and a stats
write shows the result, then prints:

* received / accepted: the delta of the live process's OSC counters (stats file);
* kernel drops: the delta of the `drops` column of /proc/net/udp for the server's port (what
  the kernel threw away because the socket buffer was full), also ``osc.kernel_drops`` of the
  stats when the loop publishes it;
* ratio = accepted / sent;
* whether the last value was applied: ``magnets[0].strength`` in the stats file (SI) against
  the preset's range (strength_min + u (strength_max - strength_min), docs/osc.md), and which
  message of the burst that strength came from.

Finally the live process is stopped with SIGTERM. ``--receiver thread|process``, ``--rcvbuf BYTES``
and ``--no-force`` set ``ferro_art.io.osc.RECEIVER / RCVBUF / RCVBUF_FORCE`` in the live process
before `ferro-art live` starts (to compare the receive paths; ``--receiver thread --rcvbuf 8388608
--no-force`` is the old server). ``--client raw`` sends pre-encoded datagrams
(~200,000-400,000 packets/s on a 2-core CPU: the hardest case); ``--client pythonosc`` uses
python-osc's SimpleUDPClient.send_message in a loop (it builds each message, so it is slower).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLIENT = r"""
import socket, struct, sys, time
port, count, final, kind = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
vals = [final * (k + 1) / count for k in range(count)]
if kind == "pythonosc":
    from pythonosc.udp_client import SimpleUDPClient
    c = SimpleUDPClient("127.0.0.1", port)
    t = time.perf_counter()
    for v in vals:
        c.send_message("/ferro/magnet/0/strength", v)
else:
    head = b"/ferro/magnet/0/strength\x00\x00\x00\x00,f\x00\x00"
    dgrams = [head + struct.pack(">f", v) for v in vals]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dst = ("127.0.0.1", port)
    t = time.perf_counter()
    for d in dgrams:
        s.sendto(d, dst)
print(time.perf_counter() - t)
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_udp(port: int):
    """(rx_queue bytes, drops) of the UDP socket bound to 127.0.0.1:port, or None."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    want = f"0100007F:{port:04X}"
    for ln in lines:
        f = ln.split()
        if f[1] == want:
            return int(f[4].split(":")[1], 16), int(f[-1])
    return None


def read_stats(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("preset", nargs="?", default=str(ROOT / "presets" / "default.toml"))
    ap.add_argument("--count", type=int, default=20_000)
    ap.add_argument("--bursts", type=int, default=3)
    ap.add_argument("--client", choices=("raw", "pythonosc"), default="raw")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--startup-timeout", type=float, default=600.0)
    ap.add_argument("--receiver", choices=("auto", "process", "thread"), default=None)
    ap.add_argument("--rcvbuf", type=int, default=None, help="bytes to ask for (default: osc.RCVBUF)")
    ap.add_argument("--no-force", action="store_true", help="no SO_RCVBUFFORCE (as without root)")
    a = ap.parse_args()

    from ferro_art.io.osc import ranges_from_scene
    from ferro_art.scene import load_preset

    rng = ranges_from_scene(load_preset(a.preset))[0]
    port = free_port()
    tmp = tempfile.mkdtemp(prefix="bench_osc_")
    stats_path = os.path.join(tmp, "stats.json")
    # --seconds: a bound, so that the live process stops by itself if this script dies
    patch = "import sys, ferro_art.io.osc as o\n"
    if a.receiver:
        patch += f"o.RECEIVER = {a.receiver!r}\n"
    if a.rcvbuf:
        patch += f"o.RCVBUF = {a.rcvbuf}\n"
    if a.no_force:
        patch += "o.RCVBUF_FORCE = False\n"
    patch += "from ferro_art.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    cmd = [sys.executable, "-c", patch, "live", a.preset, "--osc", f"127.0.0.1:{port}",
           "--stats-file", stats_path, "--arch", a.arch, "--seconds", "1800"]
    log = open(os.path.join(tmp, "live.log"), "w")
    live = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    results = []
    try:
        t0 = time.monotonic()
        while True:
            st = read_stats(stats_path)
            if st and st.get("frame", 0) > 0:
                break
            if live.poll() is not None:
                raise SystemExit(f"live process exited ({live.returncode}); log: {log.name}")
            if time.monotonic() - t0 > a.startup_timeout:
                raise SystemExit("live process did not start playing in time")
            time.sleep(0.2)
        time.sleep(3.0)  # a few frames more: every kernel compiled, steady frame rate
        st = read_stats(stats_path)
        print(f"live playing {a.preset} at {st['fps']} fps (frame {st['frame']}, "
              f"frame {st['ms'].get('frame', 0):.0f} ms), OSC 127.0.0.1:{port}, client={a.client}, "
              f"receiver={a.receiver or 'default'} rcvbuf={a.rcvbuf or 'default'} force={not a.no_force}")
        for j in range(a.bursts):
            final = round(1.0 - 0.1 * j, 6)
            st0 = read_stats(stats_path)
            u0 = proc_udp(port)
            out = subprocess.run([sys.executable, "-c", CLIENT, str(port), str(a.count), str(final), a.client],
                                 capture_output=True, text=True, timeout=120)
            send_s = float(out.stdout)
            # drained: socket queue empty, the received counter still for 2 s, then one more stats write
            last, t_last, t_end = None, time.monotonic(), time.monotonic() + 60
            while time.monotonic() < t_end:
                st = read_stats(stats_path)
                q = proc_udp(port)
                cur = (st or {}).get("osc", {}).get("received"), q and q[0]
                if cur != last:
                    last, t_last = cur, time.monotonic()
                elif time.monotonic() - t_last > 2.0 and (q is None or q[0] == 0):
                    break
                time.sleep(0.1)
            mtime = os.stat(stats_path).st_mtime
            while os.stat(stats_path).st_mtime == mtime and time.monotonic() < t_end:
                time.sleep(0.05)
            st, u1 = read_stats(stats_path), proc_udp(port)
            rec = st["osc"]["received"] - st0["osc"]["received"]
            acc = st["osc"]["accepted"] - st0["osc"]["accepted"]
            kd = (u1[1] - u0[1]) if u0 and u1 else None
            kd_stats = st["osc"].get("kernel_drops")
            strength = st["magnets"][0]["strength"]
            expected = rng.strength(final)
            span = rng.strength_max - rng.strength_min
            idx = round((strength - rng.strength_min) / span / final * a.count) - 1 if span and final else None
            ok = abs(strength - expected) <= 1e-6 * max(1.0, abs(expected))
            results.append((acc / a.count, ok))
            print(f"burst {j}: sent {a.count} in {send_s:.3f} s ({a.count / send_s:,.0f}/s); received {rec}, "
                  f"accepted {acc}, kernel drops {kd} (stats: {kd_stats}), ratio {acc / a.count:.1%}; "
                  f"last value {'APPLIED' if ok else 'NOT applied'}: strength {strength:.6g} "
                  f"(final {expected:.6g}, from message #{idx} of {a.count}); "
                  f"rcvbuf {st['osc'].get('rcvbuf_bytes')} receiver {st['osc'].get('receiver')} "
                  f"(drops {st['osc'].get('receiver_drops')}); fps {st['fps']}")
    finally:
        live.send_signal(signal.SIGTERM)
        try:
            live.wait(timeout=30)
        except subprocess.TimeoutExpired:
            live.kill()
            live.wait()
        log.close()
    if results:
        print(f"summary: min ratio {min(r for r, _ in results):.1%}, last value applied in "
              f"{sum(ok for _, ok in results)}/{len(results)} bursts; live exit {live.returncode}")


if __name__ == "__main__":
    main()
