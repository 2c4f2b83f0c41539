"""The stream during a build, seen by independent receivers: a real `ferro-art live` process
streams to udp://127.0.0.1 (read by a separate ffmpeg that decodes to raw frames) and serves the
MJPEG preview (read over HTTP); the preset's file is rewritten past its capacity (a new shape:
a build); each receiver stamps its frames as they arrive.

    python benchmarks/bench_stream_gap.py [--fps 10] [--size 160x96] [--arch cpu]

Prints the longest gap between frames each receiver saw (before, during and after the build) and
what /stats.json said meanwhile.
"""
import argparse
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
import tempfile

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_preset(fps, w, h):
    base = (ROOT / "presets" / "live.toml").read_text()
    base = re.sub(r"^width = \d+", f"width = {w}", base, flags=re.M)
    base = re.sub(r"^height = \d+", f"height = {h}", base, flags=re.M)
    base = re.sub(r"^fps = \S+", f"fps = {fps:g}", base, flags=re.M)
    base = re.sub(r"^live_scale = \S+", "live_scale = 1.0", base, flags=re.M)
    return base


def past_capacity(base):
    out = re.sub(r"^max = \[0.04, 0.04, 0.008\]", "max = [0.04, 0.04, 0.024]", base, count=1, flags=re.M)
    assert out != base
    return out


class Receivers:
    """An independent ffmpeg reading udp:// (decoded frames stamped as they come out) and an
    HTTP reader of /stream.mjpg (JPEGs stamped)."""

    def __init__(self, udp_port, w, h, http_port=None):
        from imageio_ffmpeg import get_ffmpeg_exe

        self.udp, self.mjpeg, self.err = [], [], []
        self.w, self.h = w, h
        self.ff = subprocess.Popen(
            [get_ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-fflags", "nobuffer",
             "-flags", "low_delay", "-analyzeduration", "1000000", "-f", "mpegts", "-i", f"udp://127.0.0.1:{udp_port}?overrun_nonfatal=1&fifo_size=100000",
             "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
        threading.Thread(target=self._read_udp, daemon=True).start()
        threading.Thread(target=lambda: self.err.extend(self.ff.stderr), daemon=True).start()
        self.http_port = http_port

    def _read_udp(self):
        n = self.w * self.h * 3
        while True:
            got = 0
            while got < n:
                c = self.ff.stdout.read(n - got)
                if not c:
                    return
                got += len(c)
            self.udp.append(time.monotonic())

    def start_mjpeg(self):
        threading.Thread(target=self._read_mjpeg, daemon=True).start()

    def _read_mjpeg(self):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}/stream.mjpg", timeout=60) as r:
                buf = b""
                while True:
                    c = r.read1(65536)
                    if not c:
                        return
                    buf += c
                    while True:
                        a = buf.find(b"\xff\xd8")
                        b = buf.find(b"\xff\xd9", a + 2)
                        if a < 0 or b < 0:
                            break
                        self.mjpeg.append(time.monotonic())
                        buf = buf[b + 2:]
        except OSError:
            return

    def close(self):
        self.ff.kill()
        self.ff.wait()


def max_gap(stamps, t0, t1):
    s = [x for x in stamps if t0 <= x <= t1]
    g = [b - a for a, b in zip(s, s[1:])]
    return (max(g) if g else float("nan")), len(s)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--size", default="160x96")
    ap.add_argument("--arch", default="cpu")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="ferro-stream-gap-"))
    base = small_preset(a.fps, w, h)
    (tmp / "a.toml").write_text(base)
    udp_port, http_port = free_port(socket.SOCK_DGRAM), free_port()
    rx = Receivers(udp_port, w, h, http_port)
    t_launch = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "ferro_art.cli", "live", str(tmp / "a.toml"), "--arch", a.arch,
                             "--stream", f"udp://127.0.0.1:{udp_port}?pkt_size=1316", "--preview", f"127.0.0.1:{http_port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp)
    err = []
    threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True).start()
    states = []  # (t, state, building)

    def stats():
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/stats.json", timeout=5) as r:
            return json.loads(r.read())

    def poll_stats():
        while proc.poll() is None:
            t = time.monotonic()
            try:
                st = stats()
                states.append((t, time.monotonic() - t, st.get("state"), st.get("building"), st.get("events", {}).get("builds")))
            except (OSError, ValueError):
                pass
            time.sleep(0.2)

    try:
        while True:
            if proc.poll() is not None:
                raise SystemExit("live ended: " + b"".join(err).decode()[-3000:])
            try:
                st = stats()
                if st.get("state") == "running" and st.get("frame", 0) > 5:
                    break
            except OSError:
                pass
            time.sleep(0.2)
        rx.start_mjpeg()
        threading.Thread(target=poll_stats, daemon=True).start()
        builds0 = stats()["events"]["builds"]
        print(f"running after {time.monotonic() - t_launch:.1f} s; builds {builds0}")
        time.sleep(4.0)
        t_req = time.monotonic()
        (tmp / "a.toml").write_text(past_capacity(base))
        while True:
            try:  # (before issue 22 /stats.json did not answer while the loop built: that is measured too)
                if stats()["events"]["builds"] != builds0:
                    break
            except OSError:
                pass
            if time.monotonic() - t_req > 400:
                raise SystemExit("no build in 400 s")
            time.sleep(0.2)
        t_built = time.monotonic()
        time.sleep(4.0)
        t_end = time.monotonic()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        rx.close()
    period = 1.0 / a.fps
    print(f"reload past the capacity: the build seen done {t_built - t_req:.1f} s after the file changed")
    for name, st in (("udp via ffmpeg", rx.udp), ("mjpeg", rx.mjpeg)):
        before = max_gap(st, t_req - 4.0, t_req)
        during = max_gap(st, t_req, t_end)
        print(f"  {name}: max gap before {before[0] * 1e3:.0f} ms ({before[1]} frames), from the reload to 4 s after "
              f"the build {during[0] * 1e3:.0f} ms ({during[1]} frames, {during[1] / (t_end - t_req):.2f} fps); "
              f"period {period * 1e3:.0f} ms")
        s = [x for x in st if t_req <= x <= t_end]
        long_ = [(round((a_ - t_req), 2), round((b - a_) * 1e3)) for a_, b in zip(s, s[1:]) if b - a_ > 1.5 * period]
        print(f"    gaps > 1.5 periods: {len(long_)} (s after the reload, ms): {long_[:12]}")
    seen = sorted({(s, json.dumps(b)) for t, _, s, b, _ in states if t >= t_req})
    slow = max((d for t, d, *_ in states if t >= t_req), default=float("nan"))
    print(f"  /stats.json after the reload: {seen}; slowest answer {slow * 1e3:.0f} ms")
    print(f"  live exit {proc.returncode}; receiver ffmpeg errors: {b''.join(rx.err).decode()[-300:]!r}")
    log = b"".join(err).decode()
    if "Traceback" in log:
        print(log[-3000:])


if __name__ == "__main__":
    main()
