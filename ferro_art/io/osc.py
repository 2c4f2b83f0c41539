"""OSC control server: UDP datagrams -> :class:`ferro_art.controls.Controls`.

Address space (declared once in ``io/parameters.py``; docs/osc.md has it in full, with examples)::

    /ferro/magnet/<i>/strength      f     0..1, mapped to [strength_min, strength_max]
    /ferro/magnet/<i>/position      f f f 0..1 per axis, mapped to the box [position_min, position_max]
    /ferro/magnet/<i>/on            i     0 off, anything else on (T/F accepted)
    /ferro/magnet/<i>/direction     f f f axis, any non-zero vector (normalised by magnet_states)
    /ferro/magnet/<i>/strength_si   f     SI strength, clamped to the same range
    /ferro/magnet/<i>/position_si   f f f SI position (m), clamped to the same box
    /ferro/preset                   s     request a preset by name
    /ferro/reset                    [f]   no argument, or a non-zero number (0 = button release, ignored)
    /ferro/pause                    i     1 pause, 0 run

Why not python-osc's server (1.10, measured): its threaded UDP server lost most of a flood
(640 of 20,000 packets arrived), bundles with a future timetag make it sleep in the receive
path, non-UTF-8 strings raise outside its parse-error handling, a truncated float parses as
0.0, and NaN or argument-less messages reach handlers. So this module has its own receive
thread on a plain UDP socket with a large SO_RCVBUF and its own strict parser: every length
must be consistent with the datagram, strings must be NUL-padded to 4 bytes, no trailing
bytes. Every exception is caught per packet; a packet never stops input. Timetags are read
and ignored: everything is applied on arrival (a live instrument must not sleep).

Counting is per datagram: ``received == accepted + rejected``; a bundle is accepted only if
every message in it is; its valid messages are applied even when a sibling is rejected.

Bursts (measured on the 2-core CPU, `presets/default.toml` playing live at 3-5 fps, an unpaced
burst of 20,000 36-byte messages at 135,000-350,000 packets/s from another process, see
benchmarks/bench_osc_burst.py): the old server (a receive thread, SO_RCVBUF 8 MB = 2 x rmem_max
4 MB) took 50-67 % (10,082-13,328), and every lost packet was a kernel drop (`drops` of
/proc/net/udp: received + drops == 20,000 exactly), always the tail of the burst, so the final
fader value was lost (0 of 6 bursts ended at it). Why: Taichi 1.7 keeps the GIL while a CPU
kernel runs (during a 1.5 s kernel a 1 ms ticker thread stalled 1.34 s), the loop's kernels run
tens of ms each, so the receive thread hardly ran during the burst: the 8 MB buffer holds
10,082 small datagrams (832 bytes of buffer each, the skb's true size, not 36) and the kernel
drops the rest. What fixes it:

1. a receive buffer that holds a whole burst: SO_RCVBUFFORCE (root / CAP_NET_ADMIN; not capped
   by net.core.rmem_max) with :data:`RCVBUF` = 32 MB, which Linux doubles to 64 MB: 80,000 small
   datagrams. With it alone (receive thread): 20,000 of 20,000 in 3 of 3 bursts, last value
   applied; but a 100,000 burst lost its tail (85-92 % kept). Without the privilege SO_RCVBUF is
   capped at rmem_max (a warning says so); raise it with ``sysctl -w net.core.rmem_max=33554432``
   (persist it in /etc/sysctl.d/).
2. a receiver *process* (:data:`RECEIVER`, POSIX): a small stdlib-only child that shares the
   bound socket, keeps it drained whatever this process's GIL does, and forwards datagrams in
   order through a pipe (1 MB) to the thread here, which parses and applies them exactly as
   before. Alone (8 MB buffer, as without root) it kept 20,000, 20,000 and 16,792 (84 %: the
   child gets only its share of 2 cores); with the 64 MB buffer it kept 100,000 of 100,000 in
   2 of 2 bursts and every 20,000 burst. If this process can not keep up, the child queues (up
   to :data:`QUEUE_BYTES`) and then drops the *oldest* queued datagrams (``receiver_drops``), so
   the newest (a fader's final value) survive; the kernel would drop the newest. If the child
   can not start or dies, the thread receives from the socket itself (``receiver == "thread"``).

:meth:`OscServer.counters` reports ``kernel_drops`` (the socket's ``drops`` in /proc/net/udp or
udp6; None where there is no /proc), ``rcvbuf_bytes``, ``rx_queue_bytes``, ``receiver`` and
``receiver_drops``.
"""
from __future__ import annotations

import logging
import math
import os
import socket
import struct
import subprocess
import sys
import threading
from dataclasses import dataclass
from typing import Sequence

from ferro_art.controls import Controls
from ferro_art.io import parameters
from ferro_art.scene import section_defaults

log = logging.getLogger(__name__)

OSC_DEFAULTS = section_defaults("inputs.osc")  # the schema's [inputs.osc]: a server built without them

MAX_PACKET = 16384  # bytes; a control surface sends < 1500 (one MTU). Bigger ones are refused.
MAX_DEPTH = 8  # nesting of bundles
# Receive buffer requested. Linux doubles it for its bookkeeping and charges each datagram its
# true size (TRUESIZE: 832 bytes for a 36-byte message, measured), so 32 MB -> 64 MB -> 80,000 small
# datagrams: 4 x an unpaced 20,000 burst. SO_RCVBUFFORCE where permitted (root/CAP_NET_ADMIN),
# else SO_RCVBUF, which the kernel caps at net.core.rmem_max (4 MB here -> 10,082 datagrams).
RCVBUF = 32 * 1024 * 1024
RCVBUF_FORCE = True  # try SO_RCVBUFFORCE first
# "auto": a receiver process where the OS has one (POSIX), else the receive thread; "process",
# "thread" force one. Read at OscServer.start() (tests and benchmarks may change it).
RECEIVER = "auto"
QUEUE_BYTES = 64 * 1024 * 1024  # the receiver process's queue while this process is busy (~1.5 M small messages)
PIPE_BYTES = 1024 * 1024  # pipe from the receiver process (Linux default pipe-max-size; 25,000 small messages)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
_DROPS_FLAG = 0x80000000  # a pipe record "the receiver dropped N datagrams" (N in the low 31 bits)
TRUESIZE = 832  # bytes of receive buffer a small (36-byte) datagram takes on Linux, measured
_rcvbuf_warned = False
PRESET_NAME_MAX = 256

REASONS = (
    "too_large",  # datagram longer than MAX_PACKET
    "malformed",  # truncated, bad padding, trailing bytes, bad bundle element size, ...
    "bad_type_tag",  # missing ',' or a tag this server does not know (arrays '[' ']' included)
    "bad_string",  # non-UTF-8 string, non-ASCII address
    "too_deep",  # bundles nested deeper than MAX_DEPTH
    "unknown_address",
    "bad_index",  # magnet index not a number or no such magnet
    "arity",  # wrong number of arguments
    "bad_type",  # e.g. a string where a number is expected
    "non_finite",  # NaN or infinity
    "bad_value",  # e.g. a zero direction vector, an empty preset name
)


class OscReject(Exception):
    def __init__(self, reason: str, detail: str = ""):
        assert reason in REASONS, reason
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


# ---------------------------------------------------------------------------------------
# Strict OSC 1.0 parser
# ---------------------------------------------------------------------------------------
_BUNDLE = b"#bundle\x00"
_FIXED = {"i": (4, ">i"), "f": (4, ">f"), "d": (8, ">d"), "h": (8, ">q"), "t": (8, ">Q"),
          "c": (4, ">I"), "r": (4, ">I"), "m": (4, ">I")}
_NUMERIC = "ifdh"
_NO_DATA = {"T": True, "F": False, "N": None, "I": math.inf}


@dataclass(frozen=True)
class OscValue:
    """An argument that is not a plain number or string: timetag 't', char 'c', colour 'r',
    MIDI 'm' (kept apart so that no handler mistakes it for a number)."""

    tag: str
    value: int


def _read_string(data: bytes, i: int, what: str) -> tuple[bytes, int]:
    nul = data.find(b"\x00", i)
    if nul < 0:
        raise OscReject("malformed", f"{what} not NUL-terminated")
    end = i + ((nul - i) // 4 + 1) * 4  # NUL-terminated, padded to a multiple of 4
    if end > len(data):
        raise OscReject("malformed", f"{what} padding runs past the datagram")
    if data[nul:end].strip(b"\x00"):
        raise OscReject("malformed", f"{what} padding is not NUL")
    return data[i:nul], end


def parse_message(data: bytes) -> tuple[str, tuple, str]:
    """One OSC message -> (address, args, type tags). Raises :class:`OscReject`."""
    raw, i = _read_string(data, 0, "address")
    try:
        address = raw.decode("ascii")
    except UnicodeDecodeError:
        raise OscReject("bad_string", "address is not ASCII") from None
    if not address.startswith("/"):
        raise OscReject("malformed", "address must start with '/'")
    if i == len(data):
        return address, (), ""  # OSC 1.0 allows a message without a type tag string
    rawtags, i = _read_string(data, i, "type tags")
    if not rawtags.startswith(b","):
        raise OscReject("bad_type_tag", "type tag string must start with ','")
    try:
        tags = rawtags[1:].decode("ascii")
    except UnicodeDecodeError:
        raise OscReject("bad_type_tag", "type tags are not ASCII") from None
    args = []
    n = len(data)
    for tag in tags:
        if tag in _FIXED:
            size, fmt = _FIXED[tag]
            if i + size > n:
                raise OscReject("malformed", f"argument '{tag}' truncated")
            v = struct.unpack_from(fmt, data, i)[0]
            args.append(v if tag in _NUMERIC else OscValue(tag, v))
            i += size
        elif tag in ("s", "S"):
            raw, i = _read_string(data, i, "string argument")
            try:
                args.append(raw.decode("utf-8"))
            except UnicodeDecodeError:
                raise OscReject("bad_string", "string argument is not UTF-8") from None
        elif tag == "b":
            if i + 4 > n:
                raise OscReject("malformed", "blob size truncated")
            size = struct.unpack_from(">i", data, i)[0]
            end = i + 4 + ((size + 3) // 4) * 4
            if size < 0 or end > n:
                raise OscReject("malformed", "blob truncated")
            args.append(bytes(data[i + 4 : i + 4 + size]))
            i = end
        elif tag in _NO_DATA:
            args.append(_NO_DATA[tag])
        else:
            raise OscReject("bad_type_tag", f"unsupported type tag {tag!r}")
    if i != n:
        raise OscReject("malformed", f"{n - i} trailing bytes")
    return address, tuple(args), tags


def parse_packet(data: bytes, depth: int = 0) -> list[tuple[str, tuple, str]]:
    """A datagram (message or bundle, nested) -> flat list of messages; timetags are ignored."""
    if len(data) > MAX_PACKET:
        raise OscReject("too_large", f"{len(data)} bytes > {MAX_PACKET}")
    if len(data) % 4:
        raise OscReject("malformed", "length is not a multiple of 4")
    if not data.startswith(b"#"):
        return [parse_message(data)]
    if not data.startswith(_BUNDLE):
        raise OscReject("malformed", "address must start with '/'")
    if depth >= MAX_DEPTH:
        raise OscReject("too_deep", f"bundles nested deeper than {MAX_DEPTH}")
    if len(data) < 16:
        raise OscReject("malformed", "bundle timetag truncated")
    i, n, out = 16, len(data), []
    while i < n:
        if i + 4 > n:
            raise OscReject("malformed", "bundle element size truncated")
        size = struct.unpack_from(">i", data, i)[0]
        if size <= 0 or size % 4 or i + 4 + size > n:
            raise OscReject("malformed", f"bundle element size {size} inconsistent with the datagram")
        out.extend(parse_packet(data[i + 4 : i + 4 + size], depth + 1))
        i += 4 + size
    return out


# ---------------------------------------------------------------------------------------
# Ranges and argument checks
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MagnetRanges:
    """What normalised 0..1 OSC values map to, and what SI values are clamped to, for one magnet."""

    strength_min: float
    strength_max: float
    position_min: tuple
    position_max: tuple
    response: float = 1.0  # strength = min + u^response (max - min)

    def strength(self, u: float) -> float:
        return self.strength_min + _clamp(u, 0.0, 1.0) ** self.response * (self.strength_max - self.strength_min)

    def strength_control(self, s: float) -> float:
        """The control u in 0..1 that gives strength s (the inverse of :meth:`strength`, clamped)."""
        span = self.strength_max - self.strength_min
        if span == 0.0:
            return 0.0
        return _clamp((s - self.strength_min) / span, 0.0, 1.0) ** (1.0 / self.response)

    def position(self, u: Sequence[float]) -> tuple:
        return tuple(lo + _clamp(c, 0.0, 1.0) * (hi - lo) for c, lo, hi in zip(u, self.position_min, self.position_max))

    def clamp_strength(self, s: float) -> float:
        lo, hi = sorted((self.strength_min, self.strength_max))
        return _clamp(s, lo, hi)

    def clamp_position(self, p: Sequence[float]) -> tuple:
        return tuple(_clamp(c, min(lo, hi), max(lo, hi)) for c, lo, hi in zip(p, self.position_min, self.position_max))


def ranges_from_scene(scene, below: float | None = None) -> list[MagnetRanges]:
    """Each magnet's control ranges as the preset declares them (``strength_min``, ``strength_max``,
    ``response``, ``position_min``, ``position_max``); what it leaves out is derived: strength
    0..2x the preset's, position box = the container extended ``below`` its floor (default: by its
    own height), i.e. z in [-below, size_z]."""
    sx, sy, sz = scene.container.size
    below = sz if below is None else float(below)
    out = []
    for m in scene.magnets:
        s2 = 2.0 * float(m.strength)
        smin = min(0.0, s2) if getattr(m, "strength_min", None) is None else float(m.strength_min)
        smax = max(0.0, s2) if getattr(m, "strength_max", None) is None else float(m.strength_max)
        pmin = (0.0, 0.0, -below) if getattr(m, "position_min", None) is None else tuple(float(c) for c in m.position_min)
        pmax = (sx, sy, sz) if getattr(m, "position_max", None) is None else tuple(float(c) for c in m.position_max)
        out.append(MagnetRanges(smin, smax, pmin, pmax, float(getattr(m, "response", 1.0) or 1.0)))
    return out


def _clamp(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


def _numbers(args, n: int) -> list[float]:
    """Exactly n finite numbers (ints accepted where floats are expected)."""
    if len(args) != n:
        raise OscReject("arity", f"expected {n} numbers, got {len(args)} arguments")
    out = []
    for a in args:
        if isinstance(a, bool) or a is None or not isinstance(a, (int, float)):
            raise OscReject("bad_type", f"expected a number, got {a!r}")
        a = float(a)
        if not math.isfinite(a):
            raise OscReject("non_finite", repr(a))
        out.append(a)
    return out


def _switch(args) -> bool | None:
    """One boolean-ish argument: T/F or a number (non-zero = on). ``None`` for no argument."""
    if len(args) == 0:
        return None
    if len(args) != 1:
        raise OscReject("arity", f"expected 1 argument, got {len(args)}")
    a = args[0]
    if isinstance(a, bool):
        return a
    return _numbers(args, 1)[0] != 0.0


# ---------------------------------------------------------------------------------------
# Receiver process, socket buffer, kernel drop counter
# ---------------------------------------------------------------------------------------
# Run as `python -I -S -c _RECEIVER_CODE SOCK_FD PIPE_FD CTL_FD QUEUE_BYTES`: stdlib only, so it
# starts in ~20 ms and holds no GIL this process needs. It drains the shared socket (MSG_DONTWAIT:
# the socket's own blocking flag, shared with the parent, is left alone) and writes records
# `<u32 length><datagram>` to the pipe, non-blocking, so a full pipe never stops it receiving.
# Over QUEUE_BYTES it drops the oldest queued datagrams and reports how many in a record
# `<u32 _DROPS_FLAG | n>`. It exits when the control pipe closes (stop(), or the parent died) or
# the data pipe breaks. SIGINT is ignored: Ctrl-C goes to the parent, which stops it.
_RECEIVER_CODE = r"""# ferro-art OSC receiver (ferro_art/io/osc.py)
import collections, os, select, signal, socket, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
sfd, wfd, cfd, cap = (int(a) for a in sys.argv[1:5])
sock = socket.socket(fileno=sfd)
os.set_blocking(wfd, False)
pack, DONT = struct.Struct("<I").pack, socket.MSG_DONTWAIT
q, qbytes, head, dropped, reported = collections.deque(), 0, b"", 0, 0
poll, watching_w = select.poll(), False  # poll, not select: fds may be >= FD_SETSIZE
poll.register(sfd, select.POLLIN)
poll.register(cfd, select.POLLIN)
while True:
    pending = bool(head or q or dropped != reported)
    if pending and not watching_w:
        poll.register(wfd, select.POLLOUT)
    elif watching_w and not pending:
        poll.unregister(wfd)
    watching_w = pending
    ev = dict(poll.poll())
    if cfd in ev:
        break
    if sfd in ev:
        for _ in range(8192):
            try:
                d = sock.recv(65536, DONT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            f = pack(len(d)) + d
            q.append(f)
            qbytes += len(f)
            while qbytes > cap and len(q) > 1:
                qbytes -= len(q.popleft())
                dropped += 1
    if head or q or dropped != reported:
        if not head:
            if dropped != reported:
                n = min(dropped - reported, 0x7FFFFFFF)
                head, reported = pack(0x80000000 | n), reported + n
            parts, n = [head], 0
            while q and n < 262144:
                f = q.popleft()
                qbytes -= len(f)
                n += len(f)
                parts.append(f)
            head = b"".join(parts)
        try:
            k = os.write(wfd, head)
        except (BlockingIOError, InterruptedError):
            k = 0
        except OSError:
            break
        head = head[k:]
"""


def _set_rcvbuf(sock: socket.socket, want: int, force: bool) -> int:
    """Ask for a ``want``-byte receive buffer; returns what the kernel granted (getsockopt)."""
    want = max(4096, min(int(want), 1 << 30))  # a C int; the kernel doubles it
    if force and _SO_RCVBUFFORCE is not None:
        try:  # not capped by net.core.rmem_max; needs root or CAP_NET_ADMIN
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, want)
            return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except OSError:
            pass  # EPERM: fall back to SO_RCVBUF
    size = want
    while size >= 65536:  # Linux caps silently; macOS/BSD refuse above kern.ipc.maxsockbuf
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
            break
        except OSError:
            size //= 2
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    global _rcvbuf_warned
    if granted < want and not _rcvbuf_warned:  # once per process
        _rcvbuf_warned = True
        try:
            cap = f"net.core.rmem_max = {int(open('/proc/sys/net/core/rmem_max').read())} caps it"
        except (OSError, ValueError):
            cap = "the OS caps it"
        log.warning(
            "OSC receive buffer %d bytes (asked %d; %s, and SO_RCVBUFFORCE needs root or CAP_NET_ADMIN): a burst "
            "of more than ~%d messages may lose its tail while this process is busy. Raise it with "
            "`sudo sysctl -w net.core.rmem_max=%d` (persist it in /etc/sysctl.d/).",
            granted, want, cap, granted // TRUESIZE, want)
    return granted


def _udp_socket_stats(sock: socket.socket) -> tuple[int, int] | None:
    """(rx_queue bytes, drops) of this socket from /proc/net/udp (udp6 for IPv6), found by the
    socket's inode; None where there is no /proc or the socket is not listed."""
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
        table = "/proc/net/udp6" if sock.family == socket.AF_INET6 else "/proc/net/udp"
        with open(table) as f:
            next(f, None)  # header
            for line in f:
                cols = line.split()
                # sl local rem st tx_queue:rx_queue tr:tm retrnsmt uid timeout inode ref pointer drops
                if len(cols) >= 13 and cols[9] == inode:
                    return int(cols[4].partition(":")[2], 16), int(cols[12])
    except (OSError, ValueError):
        pass
    return None


# ---------------------------------------------------------------------------------------
# Server
# ---------------------------------------------------------------------------------------
class OscServer:
    """Receives OSC on ``host:port`` (port 0: an ephemeral port, see :attr:`address`)."""

    def __init__(self, controls: Controls, ranges: Sequence[MagnetRanges], host: str = OSC_DEFAULTS.host,
                 port: int = OSC_DEFAULTS.port, status_host: str = OSC_DEFAULTS.status_host,
                 status_port: int = OSC_DEFAULTS.status_port, receiver: str | None = None,
                 rcvbuf: int | None = None):
        self.controls = controls
        self.ranges = list(ranges)  # the playing preset's, one per magnet: swapped whole (set_ranges)
        self._host, self._port = host, int(port)
        self._status = (status_host, int(status_port)) if status_host else None
        self._want_receiver = receiver  # None: the module's RECEIVER at start()
        self._want_rcvbuf = rcvbuf  # None: the module's RCVBUF at start()
        self.receiver = ""  # "process" or "thread" once started
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen | None = None
        self._pipe_r: int | None = None  # data from the receiver process
        self._ctl_w: int | None = None  # closing it stops the receiver process
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._c = {"received": 0, "accepted": 0, "rejected": 0, "unknown_address": 0, "messages_applied": 0,
                   "bytes": 0, "status_sent": 0, "status_errors": 0, "receiver_drops": 0, "absent_magnet": 0}
        self._by_reason = {r: 0 for r in REASONS}
        self.last_reject: str = ""

    def set_ranges(self, ranges: Sequence[MagnetRanges]) -> None:
        """The playing preset's magnets (issue 22.5): a preset switch or reload swaps the whole
        list at the frame boundary where the new preset starts. The receive thread reads the list
        once per message, so every message maps with one preset's ranges, the old or the new;
        a magnet index the new list lacks is rejected (``bad_index``) and counted in
        ``absent_magnet``, never an error."""
        self.ranges = list(ranges)

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> "OscServer":
        if self._thread is not None:
            return self
        mode = self._want_receiver or RECEIVER
        if mode not in ("auto", "process", "thread"):
            raise ValueError(f"OSC receiver must be auto, process or thread, got {mode!r}")
        try:
            family, _, _, _, addr = socket.getaddrinfo(self._host, self._port, type=socket.SOCK_DGRAM)[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
        except OSError as e:
            raise OSError(f"OSC server can not bind {self._host}:{self._port}: {e.strerror or e}") from None
        try:
            _set_rcvbuf(sock, int(RCVBUF if self._want_rcvbuf is None else self._want_rcvbuf), RCVBUF_FORCE)
        except OSError:  # pragma: no cover - some kernels refuse; the default still works
            pass
        try:
            sock.bind(addr)
        except OSError as e:
            sock.close()
            raise OSError(f"OSC server can not bind {self._host}:{self._port}: {e.strerror or e}") from None
        # Blocking without a timeout: a timeout makes every recv a poll()+recv pair (measured
        # slower under a flood). stop() wakes the thread with an empty datagram instead.
        self._sock = sock
        self._stop.clear()
        self.receiver = "thread"
        if mode != "thread" and os.name == "posix" and sys.executable:
            try:
                self._spawn_receiver()
                self.receiver = "process"
            except Exception as e:  # noqa: BLE001 - the thread alone still works
                log.warning("OSC receiver process not started (%r); receiving in a thread", e)
        self._thread = threading.Thread(target=self._run, name="osc-server", daemon=True)
        self._thread.start()
        log.info("OSC server on %s:%d (%s receiver, %d-byte buffer)", *self.address, self.receiver, self.rcvbuf)
        return self

    def _spawn_receiver(self) -> None:
        r, w = os.pipe()
        cr, cw = os.pipe()
        try:
            import fcntl

            try:  # Linux; elsewhere (or above /proc/sys/fs/pipe-max-size) the default pipe works too
                fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            except (AttributeError, OSError):
                pass
            fd = self._sock.fileno()
            self._proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _RECEIVER_CODE, str(fd), str(w), str(cr), str(int(QUEUE_BYTES))],
                pass_fds=(fd, w, cr), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        except BaseException:
            for x in (r, w, cr, cw):
                os.close(x)
            raise
        os.close(w)  # the child's now: EOF here when it exits
        os.close(cr)
        self._pipe_r, self._ctl_w = r, cw

    def stop(self) -> None:
        self._stop.set()
        if self._ctl_w is not None:  # the receiver process exits, the pipe ends, the thread wakes
            os.close(self._ctl_w)
            self._ctl_w = None
        if self._thread is not None:
            try:  # wake the blocking recv with an empty datagram to our own port
                host, port = self.address
                wake = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
                with socket.socket(self._sock.family, socket.SOCK_DGRAM) as s:
                    s.sendto(b"", (wake, port))
            except OSError:
                pass
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - it exits on the closed pipe
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._pipe_r is not None:
            os.close(self._pipe_r)
            self._pipe_r = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port); the real port when 0 was asked for."""
        if self._sock is None:
            raise RuntimeError("OSC server not started")
        return self._sock.getsockname()[:2]

    @property
    def port(self) -> int:
        return self.address[1]

    @property
    def rcvbuf(self) -> int:
        """The receive buffer the kernel granted (bytes)."""
        return self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) if self._sock else 0

    def counters(self) -> dict:
        """received, accepted, rejected, rejected_by_reason, unknown_address, messages_applied, ...

        and, for bursts: ``kernel_drops`` (datagrams the kernel dropped because the socket buffer
        was full: the ``drops`` column of /proc/net/udp or udp6 for this socket; None without
        /proc), ``rx_queue_bytes`` (queued in the socket now; None likewise), ``rcvbuf_bytes``
        (the buffer granted), ``receiver`` ("process" or "thread") and ``receiver_drops`` (oldest
        datagrams the receiver process dropped while this process could not keep up)."""
        udp = _udp_socket_stats(self._sock) if self._sock is not None else None
        with self._lock:
            d = dict(self._c)
            d["rejected_by_reason"] = {r: n for r, n in self._by_reason.items() if n}
        d["kernel_drops"] = None if udp is None else udp[1]
        d["rx_queue_bytes"] = None if udp is None else udp[0]
        d["rcvbuf_bytes"] = self.rcvbuf
        d["receiver"] = self.receiver
        return d

    # -- receive path -------------------------------------------------------------------
    def _run(self):
        if self._pipe_r is not None:
            self._run_pipe(self._pipe_r)
            if self._stop.is_set():
                return
            code = self._proc.poll() if self._proc is not None else None
            log.warning("OSC receiver process ended (exit %s); receiving in a thread", code)
            self.receiver = "thread"
        self._run_socket()

    def _run_pipe(self, fd: int) -> None:
        """Records from the receiver process -> handle_datagram, in order, until the pipe ends."""
        unpack = struct.Struct("<I").unpack_from
        buf = bytearray()
        while not self._stop.is_set():
            try:
                chunk = os.read(fd, PIPE_BYTES)
            except InterruptedError:  # pragma: no cover - retried by Python itself (PEP 475)
                continue
            except OSError:
                return
            if not chunk:
                return  # the child exited
            buf += chunk
            i, n = 0, len(buf)
            while n - i >= 4:
                m = unpack(buf, i)[0]
                if m & _DROPS_FLAG:
                    with self._lock:
                        self._c["receiver_drops"] += m & ~_DROPS_FLAG
                    i += 4
                    continue
                if n - i - 4 < m:
                    break
                if self._stop.is_set():
                    return
                self.handle_datagram(bytes(buf[i + 4 : i + 4 + m]))
                i += 4 + m
            del buf[:i]

    def _run_socket(self) -> None:
        sock = self._sock
        sock.setblocking(True)
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except OSError:
                if self._stop.is_set():
                    break
                continue
            if self._stop.is_set():
                break  # the wake-up datagram of stop(), or a packet after it: not counted
            self.handle_datagram(data)

    def handle_datagram(self, data: bytes) -> bool:
        """Parse and apply one datagram; never raises. True if accepted."""
        reason = None
        try:
            msgs = parse_packet(data)
        except OscReject as e:
            reason, self.last_reject, msgs = e.reason, str(e), []
        except Exception as e:  # a parser bug must not stop input
            reason, self.last_reject, msgs = "malformed", f"parser error {e!r}", []
        applied = 0
        for address, args, _tags in msgs:
            try:
                self._apply(address, args)
                applied += 1
            except OscReject as e:
                if reason is None:
                    reason, self.last_reject = e.reason, f"{address}: {e}"
            except Exception as e:  # e.g. a Controls check; counted, never raised
                if reason is None:
                    reason, self.last_reject = "bad_value", f"{address}: {e!r}"
        with self._lock:
            c = self._c
            c["received"] += 1
            c["bytes"] += len(data)
            c["messages_applied"] += applied
            if reason is None:
                c["accepted"] += 1
            else:
                c["rejected"] += 1
                self._by_reason[reason] += 1
                if reason == "unknown_address":
                    c["unknown_address"] += 1
        return reason is None

    def _apply(self, address: str, args: tuple) -> None:
        # the address, its arity and what it does come from the one table (io/parameters.py)
        p, idx = parameters.lookup(address)
        if p is None:
            raise OscReject("unknown_address", address)
        ctl = self.controls
        kind = p.kind
        if not p.per_magnet:
            if kind == "reset":
                if _switch(args) is not False:  # no argument, or a press (non-zero)
                    ctl.request_reset()
            elif kind == "pause":
                on = _switch(args)
                if on is None:
                    raise OscReject("arity", "pause needs 1 argument")
                ctl.set_paused(on)
            elif kind == "preset":
                if len(args) != 1:
                    raise OscReject("arity", f"preset needs 1 string, got {len(args)} arguments")
                if not isinstance(args[0], str):
                    raise OscReject("bad_type", "preset needs a string")
                name = args[0].strip()
                if not name or len(name) > PRESET_NAME_MAX or not name.isprintable():
                    raise OscReject("bad_value", "preset name empty, too long or not printable")
                ctl.request_preset(name)
            else:  # a table entry without a handler is a bug here, not a bad packet
                raise OscReject("unknown_address", address)
            return
        if not idx.isdigit() or not idx.isascii():
            raise OscReject("bad_index", f"magnet index {idx!r}")
        i = int(idx)
        ranges = self.ranges  # once: a preset switch may swap the list meanwhile (set_ranges)
        if i >= len(ranges):
            with self._lock:
                self._c["absent_magnet"] += 1
            raise OscReject("bad_index", f"no magnet {i} (the playing preset has {len(ranges)})")
        r = ranges[i]
        if kind == "on":
            on = _switch(args)
            if on is None:
                raise OscReject("arity", "on needs 1 argument")
            ctl.set_magnet(i, on=on)
            return
        v = _numbers(args, len(p.types))
        if kind == "strength":
            ctl.set_magnet(i, strength=r.strength(v[0]))
        elif kind == "strength_si":
            ctl.set_magnet(i, strength=r.clamp_strength(v[0]))
        elif kind == "position":
            ctl.set_magnet(i, position=r.position(v))
        elif kind == "position_si":
            ctl.set_magnet(i, position=r.clamp_position(v))
        elif kind == "direction":
            if not any(v):
                raise OscReject("bad_value", "direction must not be the zero vector")
            ctl.set_magnet(i, direction=tuple(v))
        else:
            raise OscReject("unknown_address", address)

    # -- status out ---------------------------------------------------------------------
    def send_status(self, status: dict) -> bool:
        """Send ``/ferro/status/<key> value`` for each int/float/bool/str entry, as one bundle,
        to the configured status host:port. Never raises; False when not configured or failed."""
        if self._status is None:
            return False
        try:
            from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
            from pythonosc.osc_message_builder import OscMessageBuilder

            bundle = OscBundleBuilder(IMMEDIATELY)
            for k, v in status.items():
                if isinstance(v, bool):
                    v = int(v)
                if not isinstance(v, (int, float, str)) or (isinstance(v, float) and not math.isfinite(v)):
                    continue
                mb = OscMessageBuilder(f"/ferro/status/{k}")
                mb.add_arg(float(v) if isinstance(v, float) else v)
                bundle.add_content(mb.build())
            dgram = bundle.build().dgram
            sock = self._sock
            if sock is None:  # not started: a throw-away socket
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.sendto(dgram, self._status)
            else:
                sock.sendto(dgram, self._status)
            with self._lock:
                self._c["status_sent"] += 1
            return True
        except Exception as e:
            log.debug("OSC status not sent: %r", e)
            with self._lock:
                self._c["status_errors"] += 1
            return False
