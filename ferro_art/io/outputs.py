"""The live outputs in a process of their own: the stream never stops.

``ferro-art live`` hands every frame, and its stats, to this process (:class:`OutputProcess`),
which owns what a receiver sees: the ffmpeg stream (file, udp://, srt://, rtmp://), raw RGB on
stdout and the MJPEG preview (``/``, ``/stream.mjpg``, ``/stats.json``, ``/control``). Each of
them keeps its own clock at the show's frame rate: while no new frame comes, the last one is sent
again (:class:`~ferro_art.io.sinks.LiveSink` ``repeat_s``, :class:`~ferro_art.io.sinks.MjpegPreview`
``repeat_s``): the encoder sees a constant rate, a receiver (OBS, TouchDesigner, a browser)
never sees the source fall silent. The "building" card is that last frame, unchanged;
``/stats.json`` says ``"state": "building"`` with what is built.

Why a process and not a thread: while Taichi compiles a new shape's kernels (LLVM, inside one
call into its C++ library) the simulation's process holds the GIL, and no Python thread of it
runs: measured on this project's 2-core box with presets/live.toml, a thread that stamps the
time every 66 ms saw a 22 s gap while ``warm_up`` compiled (0.8-2.6 s gaps while the fields were
built). This process has no Taichi and compiles nothing; its threads only wait on pipes and
sockets.

The pipes: the show writes messages (a kind byte, a 4-byte length, the payload) on this
process's stdin: ``F`` a frame (height, width, RGB bytes), ``S`` the stats (JSON), ``C`` the
control page, ``R`` an answer to a control post; EOF ends it (the sinks closed in order). This
process answers on a second pipe: ``A`` ready (the preview's address, or an error), ``P`` a post
of the control page (handed to the show, answered by ``R``), ``K`` the sinks' counters.
"""
from __future__ import annotations

import json
import logging
import os
import struct
import subprocess
import sys
import threading

log = logging.getLogger(__name__)

_HEAD = struct.Struct("<cI")
_FRAME = struct.Struct("<II")
POST_TIMEOUT = 5.0  # a control post waits this long for the show (a build holds it): then "busy"


def _read_exact(f, n):
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            return None
        got += k
    return buf


def read_message(f):
    """(kind, payload) from a binary stream, or None at EOF."""
    head = _read_exact(f, _HEAD.size)
    if head is None:
        return None
    kind, n = _HEAD.unpack(head)
    body = _read_exact(f, n) if n else bytearray()
    if body is None:
        return None
    return kind, body


def write_message(fd, kind: bytes, *parts) -> None:
    """One message on a raw file descriptor (every byte written: os.write may be partial)."""
    views = [memoryview(p).cast("B") for p in parts]
    n = sum(v.nbytes for v in views)
    for mv in [memoryview(_HEAD.pack(kind, n))] + views:
        while mv:
            mv = mv[os.write(fd, mv):]


class OutputProcess:
    """The show's side: starts ``python -m ferro_art.io.outputs`` and feeds it.

    ``streams``: ffmpeg targets, ``"-"`` for raw RGB on this process's stdout (the child inherits
    it); ``preview``: (host, port) of the MJPEG preview or None. ``write``/``set_stats`` send at
    once (a pipe write; the child drains it all the time); if the child is gone they log once
    and do nothing.
    """

    def __init__(self, fps: float, width: int, height: int, streams=(), preview=None, timeout: float = 60.0):
        from .sinks import SinkError

        self.fps, self.width, self.height = float(fps), int(width), int(height)
        cfg = {"fps": self.fps, "width": self.width, "height": self.height, "streams": list(streams),
               "preview": list(preview) if preview is not None else None}
        back_r, back_w = os.pipe()
        cfg["back_fd"] = back_w
        env = dict(os.environ)
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "ferro_art.io.outputs", json.dumps(cfg)],
                                          stdin=subprocess.PIPE, pass_fds=(back_w,), bufsize=0, env=env,
                                          start_new_session=True)
        finally:
            os.close(back_w)
        self._in = self._proc.stdin.fileno()
        self._back = os.fdopen(back_r, "rb", buffering=0)
        self._lock = threading.Lock()
        self._dead = False
        self._handler = None
        self._sinks: list = [{"frames_in": 0, "frames_written": 0, "repeats": 0, "drops": 0, "failures": 0,
                              "opens": 0, "connected": False, "last_error": "", "name": s} for s in streams]
        self.address = None
        ready = threading.Event()
        self._ready = {}

        def reader():
            while True:
                m = read_message(self._back)
                if m is None:
                    break
                kind, body = m
                try:
                    if kind == b"A":
                        self._ready = json.loads(body)
                        ready.set()
                    elif kind == b"K":
                        self._sinks = json.loads(body)
                    elif kind == b"P":
                        self._answer(json.loads(body))
                except Exception as e:  # noqa: BLE001 - a bad message must not end the reader
                    log.warning("outputs: bad message %r: %r", kind, e)
            ready.set()

        self._reader = threading.Thread(target=reader, daemon=True, name="outputs-back")
        self._reader.start()
        if not ready.wait(timeout) or not self._ready:
            self.close()
            raise SinkError("the output process did not start")
        if self._ready.get("error"):
            self.close()
            raise SinkError(self._ready["error"])
        if self._ready.get("preview"):
            self.address = tuple(self._ready["preview"])

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def url(self) -> str | None:
        return None if self.address is None else f"http://{self.address[0]}:{self.address[1]}/"

    def _send(self, kind, *parts) -> bool:
        if self._dead:
            return False
        try:
            with self._lock:
                write_message(self._in, kind, *parts)
            return True
        except OSError as e:
            self._dead = True
            log.error("outputs: the output process is gone (%s): no stream, no preview from now on", e)
            return False

    def write(self, frame) -> None:
        import numpy as np

        from .sinks import as_rgb8

        a = as_rgb8(frame)
        if not a.flags.c_contiguous:
            a = np.ascontiguousarray(a)
        self._send(b"F", _FRAME.pack(a.shape[0], a.shape[1]), a)

    def set_stats(self, stats: dict) -> None:
        self._send(b"S", json.dumps(stats, default=str).encode())

    def set_control(self, page: bytes, handler) -> None:
        self._handler = handler
        self._send(b"C", bytes(page))

    def _answer(self, post):
        ok, reason = False, "no control"
        if self._handler is not None:
            try:
                ok, reason = self._handler(post.get("address"), post.get("args", []))
            except Exception as e:  # noqa: BLE001 - a bad post is an answer
                ok, reason = False, f"bad request: {e}"
        self._send(b"R", json.dumps({"id": post.get("id"), "ok": bool(ok), "reason": reason}).encode())

    def sink_stats(self) -> list:
        return list(self._sinks)

    def close(self, timeout: float = 30.0) -> None:
        """EOF to the child: it closes its sinks (ffmpeg finishes the file) and exits."""
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout=2)
        try:
            self._back.close()
        except OSError:
            pass


# ---------------------------------------------------------------------------------------
# the child
# ---------------------------------------------------------------------------------------
def _child(cfg) -> int:
    import numpy as np

    from .sinks import FfmpegSink, LiveSink, MjpegPreview, RawStdoutSink, SinkError

    back = int(cfg["back_fd"])
    period = 1.0 / float(cfg["fps"])
    w, h, fps = int(cfg["width"]), int(cfg["height"]), float(cfg["fps"])
    back_lock = threading.Lock()

    def answer(kind, obj):
        try:
            with back_lock:
                write_message(back, kind, json.dumps(obj).encode())
        except OSError:
            pass

    preview = None
    if cfg.get("preview"):
        try:
            preview = MjpegPreview(cfg["preview"][0], int(cfg["preview"][1]), repeat_s=period)
        except SinkError as e:
            answer(b"A", {"error": str(e)})
            return 1
    sinks = []
    for target in cfg.get("streams", []):
        if target == "-":
            out = sys.stdout.buffer
            sinks.append(LiveSink(lambda out=out: RawStdoutSink(w, h, stream=out), name="stdout", repeat_s=period))
        else:
            sinks.append(LiveSink(lambda t=target: FfmpegSink(t, w, h, fps), name=target, repeat_s=period))
    answer(b"A", {"preview": list(preview.address) if preview is not None else None})

    # control posts: handed to the show, answered when it answers (or "busy" after POST_TIMEOUT)
    pending: dict = {}
    pending_lock = threading.Lock()
    seq = [0]

    def handle(address, args):
        ev = threading.Event()
        with pending_lock:
            seq[0] += 1
            k = seq[0]
            pending[k] = [ev, (False, "the show is busy (building a new shape): try again")]
        answer(b"P", {"id": k, "address": address, "args": args})
        ev.wait(POST_TIMEOUT)
        with pending_lock:
            return tuple(pending.pop(k)[1])

    stop = threading.Event()

    def report():  # the sinks' counters for the show's stats, once a second
        while not stop.wait(1.0):
            answer(b"K", [dict(s.stats(), name=s.name) for s in sinks])

    if sinks:
        threading.Thread(target=report, daemon=True, name="outputs-report").start()
    stdin = sys.stdin.buffer
    try:
        while True:
            m = read_message(stdin)
            if m is None:
                break
            kind, body = m
            if kind == b"F":
                fh, fw = _FRAME.unpack_from(body)
                frame = np.frombuffer(body, np.uint8, offset=_FRAME.size).reshape(fh, fw, 3)
                for s in sinks:
                    s.write(frame)  # a new array per message: no copy needed (LiveSink copies only a reused one)
                if preview is not None:
                    preview.write(frame)
            elif kind == b"S":
                if preview is not None:
                    preview.set_stats_json(bytes(body))
            elif kind == b"C":
                if preview is not None:
                    preview.set_control(bytes(body), handle)
            elif kind == b"R":
                r = json.loads(body)
                with pending_lock:
                    if r.get("id") in pending:
                        pending[r["id"]][1] = (bool(r.get("ok")), r.get("reason", ""))
                        pending[r["id"]][0].set()
    finally:
        stop.set()
        for s in sinks:
            s.close()
        if sinks:
            answer(b"K", [dict(s.stats(), name=s.name) for s in sinks])
        if preview is not None:
            preview.close()
        try:
            os.close(back)
        except OSError:
            pass
    return 0


if __name__ == "__main__":
    import signal

    # the show stops this process by closing its stdin (EOF): a Ctrl-C in the terminal reaches the
    # show only (own session), which closes the sinks in order
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(_child(json.loads(sys.argv[1])))
