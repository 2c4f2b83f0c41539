"""OSC server over real loopback UDP: python-osc as the client, raw malformed datagrams, a flood."""
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import SimpleUDPClient

import ferro_art.io.osc as osc
from ferro_art.controls import Controls, resolve_overrides
from ferro_art.io.osc import MagnetRanges, OscServer, parse_packet, ranges_from_scene
from ferro_art.scene.animation import magnet_states

RANGES = [
    MagnetRanges(0.0, 10.0, (0.0, 0.0, -0.1), (0.2, 0.4, 0.1)),
    MagnetRanges(-4.0, 4.0, (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
]


def wait_for(pred, timeout=2.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


@pytest.fixture
def server():
    controls = Controls()
    srv = OscServer(controls, RANGES, port=0).start()
    yield srv, controls
    srv.stop()


def msg(address, *args):
    mb = OscMessageBuilder(address)
    for a in args:
        mb.add_arg(a)
    return mb.build().dgram


def osc_str(s: bytes) -> bytes:
    return s + b"\x00" * (4 - len(s) % 4)


def bundle(timetag: int, *elements: bytes) -> bytes:
    out = b"#bundle\x00" + struct.pack(">Q", timetag)
    for e in elements:
        out += struct.pack(">i", len(e)) + e
    return out


def test_binds_loopback_and_reports_ephemeral_port(server):
    srv, _ = server
    host, port = srv.address
    assert host == "127.0.0.1" and port > 0
    assert srv.rcvbuf >= 1 << 20  # the large buffer was granted (Linux caps at rmem_max, then doubles)


def test_client_sets_strength_position_on_and_flags(server):
    srv, controls = server
    client = SimpleUDPClient("127.0.0.1", srv.port)
    client.send_message("/ferro/magnet/0/strength", 0.25)
    client.send_message("/ferro/magnet/0/position", [0.5, 0.25, 1.0])
    client.send_message("/ferro/magnet/1/strength", 1)  # int where a float is expected
    client.send_message("/ferro/magnet/1/on", 0)
    client.send_message("/ferro/magnet/1/position_si", [0.5, -2.0, 0.25])  # y clamped to the box
    client.send_message("/ferro/pause", 1)
    client.send_message("/ferro/preset", "spiky")
    client.send_message("/ferro/reset", [])
    assert wait_for(lambda: srv.counters()["received"] == 8)
    c = srv.counters()
    assert c["accepted"] == 8 and c["rejected"] == 0, c
    snap = controls.snapshot()
    # normalised -> range: min + u (max - min)
    assert snap[0]["strength"] == pytest.approx(2.5)
    assert snap[0]["position"] == pytest.approx((0.1, 0.1, 0.1))
    assert snap[1]["strength"] == pytest.approx(4.0)
    assert snap[1]["on"] is False
    assert snap[1]["position"] == pytest.approx((0.5, -1.0, 0.25))
    assert controls.paused is True
    assert controls.consume_preset() == "spiky" and controls.consume_preset() is None
    assert controls.consume_reset() is True and controls.consume_reset() is False
    # the snapshot is usable as magnet_states overrides
    from ferro_art.scene.load import Frozen

    mag = Frozen(dict(type="bar", position=(0, 0, -0.05), direction=(0, 0, 1), strength=1.0, length=0.02,
                      radius=0.01, turns=1, on=True, keyframes=()))
    st = magnet_states([mag, mag], 0.0, snap)
    assert st[0].strength == pytest.approx(2.5) and st[1].on is False


def test_strength_si_clamped_and_out_of_range_normalised_clamped(server):
    srv, controls = server
    client = SimpleUDPClient("127.0.0.1", srv.port)
    client.send_message("/ferro/magnet/0/strength_si", 3.5)
    assert wait_for(lambda: srv.counters()["accepted"] == 1)
    assert controls.snapshot()[0]["strength"] == 3.5
    client.send_message("/ferro/magnet/0/strength_si", 1e6)
    client.send_message("/ferro/magnet/1/strength", -3.0)  # normalised below 0 -> strength_min
    assert wait_for(lambda: srv.counters()["accepted"] == 3)
    assert controls.snapshot()[0]["strength"] == 10.0
    assert controls.snapshot()[1]["strength"] == -4.0


def test_nested_bundle_with_future_timetag_applies_at_once(server):
    srv, controls = server
    # NTP timetag one hour ahead: python-osc's dispatcher would sleep until then.
    ntp_now = time.time() + 2208988800
    future = int((ntp_now + 3600) * 2**32)
    inner = bundle(future, msg("/ferro/magnet/0/strength", 0.5), msg("/ferro/magnet/1/on", 1))
    outer = bundle(future, inner, msg("/ferro/magnet/0/position", 0.0, 0.0, 0.0))
    seq0, _ = controls.last_change()
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(outer, srv.address)
    assert wait_for(lambda: srv.counters()["received"] == 1)
    dt = time.monotonic() - t0
    assert dt < 0.5, dt  # applied on arrival, not an hour later
    assert srv.counters()["accepted"] == 1 and srv.counters()["messages_applied"] == 3
    snap = controls.snapshot()
    assert snap[0]["strength"] == 5.0 and snap[1]["on"] is True and snap[0]["position"] == (0.0, 0.0, -0.1)
    seq, t_change = controls.last_change()
    assert seq == seq0 + 3 and t0 <= t_change <= time.monotonic()
    # the same bundle built by python-osc parses identically
    b = OscBundleBuilder(time.time() + 3600)  # python-osc takes Unix seconds
    b.add_content(OscMessageBuilder("/ferro/pause").build())
    assert parse_packet(b.build().dgram) == [("/ferro/pause", (), "")]


def malformed_batch():
    """(datagram, expected reject reason) pairs, each one wrong in one way."""
    addr = osc_str(b"/ferro/magnet/0/strength")
    good_pos = msg("/ferro/magnet/0/position", 0.1, 0.2, 0.3)
    deep = msg("/ferro/reset")
    for _ in range(10):
        deep = bundle(1, deep)
    return [
        (addr + osc_str(b",f") + b"\x3f\x80", "malformed"),  # truncated float, length not /4
        (addr + osc_str(b",ff") + struct.pack(">f", 0.5), "malformed"),  # second float missing
        (addr + osc_str(b",x") + b"\x00\x00\x00\x01", "bad_type_tag"),  # unknown tag
        (addr + osc_str(b"f") + struct.pack(">f", 0.5), "bad_type_tag"),  # no ','
        (addr + osc_str(b",[f]") + struct.pack(">f", 0.5), "bad_type_tag"),  # arrays unsupported
        (osc_str(b"/ferro/preset") + osc_str(b",s") + b"\xff\xfe\xfa\x00", "bad_string"),  # not UTF-8
        (osc_str(b"/ferro/\xffmagnet") + osc_str(b","), "bad_string"),  # address not ASCII
        (addr + osc_str(b",f") + struct.pack(">f", math.nan), "non_finite"),
        (addr + osc_str(b",d") + struct.pack(">d", math.inf), "non_finite"),
        (msg("/ferro/magnet/0/position", 0.1, 0.2), "arity"),
        (msg("/ferro/magnet/0/strength", 0.1, 0.2), "arity"),
        (addr, "arity"),  # argument-less, no type tag string at all
        (msg("/ferro/magnet/0/strength"), "arity"),  # argument-less with ','
        (msg("/ferro/pause"), "arity"),
        (msg("/ferro/magnet/0/strength", "loud"), "bad_type"),
        (addr + osc_str(b",t") + struct.pack(">Q", 1 << 32), "bad_type"),  # a timetag is no number
        (addr + osc_str(b",b") + struct.pack(">i", 3) + b"abc\x00", "bad_type"),  # nor is a blob
        (msg("/ferro/preset", 3), "bad_type"),
        (msg("/ferro/preset", ""), "bad_value"),
        (msg("/ferro/magnet/0/direction", 0.0, 0.0, 0.0), "bad_value"),
        (b"\x00" * 60000, "too_large"),
        (msg("/ferro/preset", "x" * 20000), "too_large"),
        (b"", "malformed"),
        (bytes(range(256)) * 4, "malformed"),
        (addr + osc_str(b",f") + struct.pack(">f", 0.5) + b"\x00\x00\x00\x00", "malformed"),  # trailing
        (b"/ferro/reset\x00\x01\x00\x00", "malformed"),  # padding not NUL
        (bundle(1, good_pos)[:-4], "malformed"),  # element size runs past the datagram
        (b"#bundle\x00\x00\x00", "malformed"),  # timetag truncated
        (b"#bundlx\x00" + b"\x00" * 8, "malformed"),
        (deep, "too_deep"),
        (msg("/foo/bar", 1.0), "unknown_address"),
        (msg("/ferro/magnet/0/colour", 1.0), "unknown_address"),
        (msg("/ferro/magnet/7/strength", 0.5), "bad_index"),
        (msg("/ferro/magnet/-1/strength", 0.5), "bad_index"),
        (msg("/ferro/magnet/x/strength", 0.5), "bad_index"),
        (bundle(1, good_pos, msg("/ferro/magnet/0/strength", math.nan)), "non_finite"),  # half-bad bundle
    ]


def test_malformed_packets_are_counted_and_never_stop_input(server):
    srv, controls = server
    batch = malformed_batch()
    # each expectation holds for the parser+handler directly, one by one
    expected = {}
    for dgram, reason in batch:
        expected[reason] = expected.get(reason, 0) + 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        for dgram, _ in batch:
            s.sendto(dgram, srv.address)
            time.sleep(0.001)
        assert wait_for(lambda: srv.counters()["received"] == len(batch))
        c = srv.counters()
        assert c["received"] == len(batch)
        assert c["accepted"] == 0 and c["rejected"] == len(batch)
        assert c["rejected_by_reason"] == expected, (c, srv.last_reject)
        assert c["unknown_address"] == expected["unknown_address"]
        # only the valid half of the half-bad bundle got through
        assert controls.snapshot() == {0: {"position": pytest.approx((0.02, 0.08, -0.04))}}
        # still alive: a good message afterwards is applied
        s.sendto(msg("/ferro/magnet/0/strength", 0.5), srv.address)
        assert wait_for(lambda: srv.counters()["accepted"] == 1)
    assert controls.snapshot()[0]["strength"] == 5.0
    c = srv.counters()
    assert c["accepted"] + c["rejected"] == c["received"] == len(batch) + 1


FLOOD = 20_000


def _flood_in_subprocess(port):
    # A separate process, as a real controller is: same-process senders fight the server for the GIL.
    code = (
        "import socket, struct, time\n"
        f"good = {msg('/ferro/magnet/1/strength', 0.75)!r}\n"
        f"bad = {msg('/ferro/magnet/1/strength', math.nan)!r}\n"
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "t = time.perf_counter()\n"
        f"for k in range({FLOOD}):\n"
        f"    s.sendto(bad if k % 10 == 0 else good, ('127.0.0.1', {port}))\n"
        "print(time.perf_counter() - t)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    return float(out.stdout)


def _wait_quiet(srv):
    last, t_last = -1, time.monotonic()
    while time.monotonic() - t_last < 0.3:
        n = srv.counters()["received"]
        if n != last:
            last, t_last = n, time.monotonic()
        time.sleep(0.02)
    return srv.counters()


def test_flood_in_bursts_that_fit_the_buffer_is_lossless(server):
    """20,000 packets in bursts of 2,000 (a burst fits the receive buffer: 10,082 small datagrams
    with the rmem_max cap of 4 MB, 80,000 with SO_RCVBUFFORCE, measured), the next burst once the
    server has counted the last: nothing may be lost, whatever the load on the machine."""
    srv, controls = server
    good, bad = msg("/ferro/magnet/1/strength", 0.75), msg("/ferro/magnet/1/strength", math.nan)
    t0 = time.perf_counter()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for burst in range(FLOOD // 2000):
            for k in range(2000):
                s.sendto(bad if k % 10 == 0 else good, srv.address)
            assert wait_for(lambda: srv.counters()["received"] == (burst + 1) * 2000, timeout=10), srv.counters()
    dt = time.perf_counter() - t0
    c = srv.counters()
    assert c["received"] == FLOOD and c["accepted"] == FLOOD - FLOOD // 10
    assert c["rejected"] == FLOOD // 10 and c["rejected_by_reason"] == {"non_finite": FLOOD // 10}
    assert controls.snapshot()[1]["strength"] == 2.0  # 0.75 of [-4, 4]
    print(f"burst flood: {FLOOD} packets received in {dt:.2f} s ({FLOOD / dt:.0f}/s, sender in-process)")


def test_unpaced_flood_from_another_process_survives(server):
    srv, controls = server
    send_s = _flood_in_subprocess(srv.port)
    c = _wait_quiet(srv)
    got = c["received"]
    print(f"unpaced flood: {FLOOD} sent in {send_s:.3f} s ({FLOOD / send_s:.0f}/s), {got} received")
    # the receiver process keeps the socket drained and the buffer holds 80,000 small datagrams
    # (SO_RCVBUFFORCE) or 10,082 (capped at rmem_max 4 MB): measured 20,000 of 20,000. The old
    # receive thread alone kept ~14,000; python-osc 1.10 kept 640 (3 %).
    floor = 0.95 if srv.rcvbuf >= FLOOD * osc.TRUESIZE else 0.25
    assert floor * FLOOD <= got <= FLOOD, c
    assert c["kernel_drops"] is None or got + c["kernel_drops"] + c["receiver_drops"] == FLOOD, c
    assert c["accepted"] + c["rejected"] == c["received"]
    assert set(c["rejected_by_reason"]) <= {"non_finite"}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(msg("/ferro/magnet/1/strength", 0.0), srv.address)
    assert wait_for(lambda: controls.snapshot()[1]["strength"] == -4.0)  # still listening


def test_handler_throughput():
    """Parse+apply cost per datagram, measured (no assertion on speed beyond a loose bound)."""
    srv = OscServer(Controls(), RANGES, port=0)  # not started: handle_datagram directly
    d = msg("/ferro/magnet/0/position", 0.1, 0.2, 0.3)
    n = 20_000
    t = time.perf_counter()
    for _ in range(n):
        srv.handle_datagram(d)
    dt = time.perf_counter() - t
    print(f"handle_datagram: {dt / n * 1e6:.1f} us per position message ({n / dt:.0f}/s)")
    assert srv.counters()["accepted"] == n
    assert dt / n < 1e-3  # a 1 ms per message parser would be a bug (measured ~5 us on 2 cores)


def test_status_messages_go_to_the_configured_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        srv = OscServer(Controls(), RANGES, port=0, status_host="127.0.0.1", status_port=rx.getsockname()[1]).start()
        try:
            assert srv.send_status({"fps": 29.5, "frame": 120, "drops": 3, "paused": True, "junk": [1]})
            data = rx.recv(65536)
        finally:
            srv.stop()
    got = {a: args for a, args, _ in parse_packet(data)}
    assert got["/ferro/status/fps"][0] == pytest.approx(29.5)
    assert got["/ferro/status/frame"] == (120,) and got["/ferro/status/drops"] == (3,)
    assert got["/ferro/status/paused"] == (1,) and "/ferro/status/junk" not in got
    assert OscServer(Controls(), RANGES).send_status({"fps": 1.0}) is False  # not configured


def test_port_in_use_is_a_clear_error(server):
    srv, _ = server
    with pytest.raises(OSError, match=f"127.0.0.1:{srv.port}"):
        OscServer(Controls(), RANGES, port=srv.port).start()


def test_ranges_from_scene_and_position_z_override():
    from ferro_art.scene.load import Frozen

    mag = Frozen(dict(type="bar", position=(0.05, 0.05, -0.02), direction=(0, 0, 1), strength=3.0, length=0.02,
                      radius=0.01, turns=1, on=True, keyframes=()))
    scene = Frozen(dict(container=Frozen(dict(size=(0.1, 0.1, 0.06))), magnets=(mag,)))
    (r,) = ranges_from_scene(scene)
    assert (r.strength_min, r.strength_max) == (0.0, 6.0)
    assert r.position_min == (0.0, 0.0, -0.06) and r.position_max == (0.1, 0.1, 0.06)
    ov = resolve_overrides([mag], 0.0, {0: {"strength": 1.0}}, {0: {"position_z": -0.04}})
    assert ov == {0: {"strength": 1.0, "position": (0.05, 0.05, -0.04)}}
    st = magnet_states([mag], 0.0, ov)[0]
    assert st.position == (0.05, 0.05, -0.04) and st.strength == 1.0


def test_controls_threadsafe_sequence_and_validation():
    import threading

    controls = Controls()
    n, writers = 2000, 4
    snaps = []

    def write(j):
        for k in range(n):
            controls.set_magnet(j, strength=float(k), position=(k, 0.0, 0.0))

    def read():
        for _ in range(200):
            snaps.append(controls.snapshot())

    threads = [threading.Thread(target=write, args=(j,)) for j in range(writers)] + [threading.Thread(target=read)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seq, _ = controls.last_change()
    assert seq == n * writers  # every change counted once: no lost update
    assert controls.snapshot() == {j: {"strength": n - 1.0, "position": (n - 1.0, 0.0, 0.0)} for j in range(writers)}
    # a snapshot is a copy: changing it does not change the store
    snaps[-1].setdefault(0, {})["strength"] = -1.0
    assert controls.snapshot()[0]["strength"] == n - 1.0
    for bad in ({"strength": math.nan}, {"position": (0.0, 1.0)}, {"colour": 1}):
        with pytest.raises(ValueError):
            controls.set_magnet(0, **bad)
    with pytest.raises(ValueError):
        controls.set_magnet(-1, on=True)
    assert controls.last_change()[0] == seq  # refused changes do not count
    controls.clear_magnet(0)
    assert 0 not in controls.snapshot() and controls.last_change()[0] == seq + 1


# ---------------------------------------------------------------------------------------
# Bursts while the main thread holds the GIL (as Taichi 1.7 does during every CPU kernel)
# ---------------------------------------------------------------------------------------
BURST = 20_000
TRUESIZE = osc.TRUESIZE  # bytes of receive buffer one small datagram takes on Linux (measured)
_BURST_CLIENT = r"""
import socket, struct, sys, time
port, count = int(sys.argv[1]), int(sys.argv[2])
head = b"/ferro/magnet/0/strength\x00\x00\x00\x00,f\x00\x00"
dgrams = [head + struct.pack(">f", (k + 1) / count) for k in range(count)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("ready", flush=True)
sys.stdin.readline()
t0 = time.monotonic()
for d in dgrams:
    s.sendto(d, ("127.0.0.1", port))
print(t0, time.monotonic(), flush=True)
"""
_gil_rate = []


def _hold_gil(seconds):
    """One C call that keeps the GIL for ``seconds`` (sum over a range: no eval-loop break), as a
    Taichi CPU kernel launch does (measured: a 1.5 s kernel stalled a 1 ms ticker thread 1.34 s)."""
    if not _gil_rate:
        t = time.perf_counter()
        sum(range(1_000_000))
        _gil_rate.append(1_000_000 / (time.perf_counter() - t))
    sum(range(int(seconds * _gil_rate[0])))


def _burst_while_stalled(port, count=BURST, kernel_ms=50, timeout=10.0):
    """A client process sends ``count`` increasing values (the last one is 1.0) as fast as it can
    while this thread runs a 'frame loop' of ``kernel_ms`` GIL-holding calls; the loop runs from
    before the first datagram until 0.3 s after the last. Returns the client's send seconds."""
    client = subprocess.Popen([sys.executable, "-c", _BURST_CLIENT, str(port), str(count)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert client.stdout.readline().strip() == "ready"
        t_stall = time.monotonic()  # before "go": the client may run before this thread does
        client.stdin.write("go\n")
        client.stdin.flush()
        while client.poll() is None and time.monotonic() - t_stall < timeout:
            _hold_gil(kernel_ms / 1e3)
        t_done = time.monotonic()
        while time.monotonic() - t_done < 0.3:
            _hold_gil(kernel_ms / 1e3)
        t_end = time.monotonic()
        t0, t1 = (float(x) for x in client.communicate(timeout=5)[0].split())
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    assert t_stall <= t0 and t1 <= t_end  # the whole burst arrived while the loop was stalling
    return t1 - t0


@pytest.mark.parametrize("receiver", ["process", "thread"])
def test_unpaced_burst_while_the_gil_is_held_ends_at_its_last_value(receiver):
    controls = Controls()
    srv = OscServer(controls, RANGES, port=0, receiver=receiver).start()
    try:
        assert srv.receiver == receiver
        if srv.rcvbuf < BURST * TRUESIZE:
            # the receive thread relies on the buffer; the process does not, but on a 2-core CPU it
            # gets only its share of the cores (measured: 84 % of a burst kept with 8 MB once)
            pytest.skip(f"receive buffer {srv.rcvbuf} B can not hold {BURST} datagrams: SO_RCVBUFFORCE "
                        f"not permitted; raise net.core.rmem_max to >= {BURST * TRUESIZE // 2}")
        send_s = _burst_while_stalled(srv.port)
        c = _wait_quiet(srv)
        rcvbuf = srv.rcvbuf
    finally:
        srv.stop()
    got = c["received"]
    print(f"{receiver}: burst of {BURST} in {send_s:.3f} s ({BURST / send_s:,.0f}/s) during 50 ms GIL holds: "
          f"{got} received, kernel drops {c['kernel_drops']}, receiver drops {c['receiver_drops']}, "
          f"rcvbuf {c['rcvbuf_bytes']}")
    assert got >= 0.95 * BURST and c["accepted"] == got, c
    assert controls.snapshot()[0]["strength"] == 10.0, (controls.snapshot(), c)  # u = 1.0 of [0, 10]
    assert {"kernel_drops", "rx_queue_bytes", "rcvbuf_bytes", "receiver", "receiver_drops"} <= set(c)
    assert c["rcvbuf_bytes"] == rcvbuf and c["receiver"] == receiver
    if os.path.exists("/proc/net/udp"):
        assert isinstance(c["kernel_drops"], int) and got + c["kernel_drops"] + c["receiver_drops"] == BURST, c


def test_overloaded_receiver_drops_the_oldest_and_keeps_the_last(monkeypatch):
    """A receiver process whose pipe and queue hold ~100 messages each, while this process holds
    the GIL: most of the burst is dropped, but the oldest, so the final value still arrives."""
    if os.name != "posix":
        pytest.skip("receiver process: POSIX only")
    monkeypatch.setattr(osc, "PIPE_BYTES", 4096)
    monkeypatch.setattr(osc, "QUEUE_BYTES", 4000)
    controls = Controls()
    srv = OscServer(controls, RANGES, port=0, receiver="process").start()
    try:
        _burst_while_stalled(srv.port, count=BURST)
        c = _wait_quiet(srv)
    finally:
        srv.stop()
    print(f"overloaded receiver: {c['received']} received, {c['receiver_drops']} oldest dropped, "
          f"kernel drops {c['kernel_drops']}")
    assert c["receiver_drops"] > 0 and c["received"] < BURST, c
    assert controls.snapshot()[0]["strength"] == 10.0, (controls.snapshot(), c)
    if c["kernel_drops"] is not None:
        assert c["received"] + c["receiver_drops"] + c["kernel_drops"] == BURST, c


def test_receiver_process_dies_then_the_thread_takes_over(server):
    srv, controls = server
    if srv.receiver != "process":
        pytest.skip("no receiver process on this OS")
    client = SimpleUDPClient("127.0.0.1", srv.port)
    client.send_message("/ferro/magnet/0/strength", 0.1)
    assert wait_for(lambda: srv.counters()["accepted"] == 1)
    os.kill(srv._proc.pid, signal.SIGKILL)
    assert wait_for(lambda: srv.receiver == "thread")
    client.send_message("/ferro/magnet/0/strength", 0.2)
    assert wait_for(lambda: srv.counters()["accepted"] == 2)
    assert controls.snapshot()[0]["strength"] == pytest.approx(2.0)


def test_receiver_process_ends_with_its_server_and_with_a_killed_parent():
    # stop(): the child exits
    srv = OscServer(Controls(), RANGES, port=0).start()
    proc = srv._proc
    srv.stop()
    if proc is not None:
        assert proc.poll() is not None
    if os.name != "posix":
        return
    # the parent killed (SIGKILL, no stop()): the child sees its control pipe close and exits
    code = ("import os, signal, time\n"
            "from ferro_art.controls import Controls\n"
            "from ferro_art.io.osc import MagnetRanges, OscServer\n"
            "s = OscServer(Controls(), [MagnetRanges(0, 1, (0, 0, 0), (1, 1, 1))], port=0).start()\n"
            "print(s._proc.pid, flush=True)\n"
            "time.sleep(0.2)\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    pid = int(out.stdout.split()[0])
    t0 = time.monotonic()
    while time.monotonic() - t0 < 5.0:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.02)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail(f"receiver process {pid} outlived its killed parent")


def test_rcvbuf_without_the_privilege_is_capped_by_rmem_max_and_says_how_to_raise_it(monkeypatch, caplog):
    """SO_RCVBUF (what a user without CAP_NET_ADMIN gets) is capped at net.core.rmem_max, then doubled."""
    try:
        rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
    except OSError:
        pytest.skip("no /proc/sys/net/core/rmem_max")
    monkeypatch.setattr(osc, "RCVBUF_FORCE", False)
    monkeypatch.setattr(osc, "_rcvbuf_warned", False)
    want = 4 * rmem_max
    with caplog.at_level("WARNING", logger="ferro_art.io.osc"):
        srv = OscServer(Controls(), RANGES, port=0, receiver="thread", rcvbuf=want).start()
        try:
            granted = srv.rcvbuf
            assert srv.counters()["rcvbuf_bytes"] == granted
        finally:
            srv.stop()
    assert granted == 2 * rmem_max
    assert "net.core.rmem_max" in caplog.text and f"sysctl -w net.core.rmem_max={want}" in caplog.text


def test_parameters_declared_once_feed_the_server_and_the_doc(server):
    # issue 12.5: one table (ferro_art/io/parameters.py) gives the server each address's arity and
    # the address table of docs/osc.md; both must follow it
    from pathlib import Path

    from ferro_art.io import parameters

    doc = (Path(__file__).parents[1] / "docs" / "osc.md").read_text()
    assert parameters.doc_block() in doc, "docs/osc.md: regenerate with python -m ferro_art.io.parameters"
    srv, controls = server
    sample = {"f": 0.5, "i": 1, "s": "b"}
    for p in parameters.PARAMETERS:
        address = p.address.replace(parameters.MAGNET, "1")
        args = [sample[t] for t in p.types]
        assert srv.handle_datagram(msg(address, *args)), (address, srv.last_reject)
        if p.types:  # one argument too many is an arity error, for every entry
            assert not srv.handle_datagram(msg(address, *args, *args[:1]))
        if p.per_magnet:  # a magnet the show does not have
            assert not srv.handle_datagram(msg(p.address.replace(parameters.MAGNET, "7"), *args))
    assert not srv.handle_datagram(msg("/ferro/magnet/0/colour", 0.5))
    c = srv.counters()
    assert c["unknown_address"] >= 1
    assert parameters.lookup("/ferro/magnet/12/position") == (parameters.PARAMETERS[1], "12")
    assert parameters.lookup("/ferro/magnets") == (None, None)


def test_magnet_ranges_declared_in_the_preset(tmp_path):
    # issue 12.5: the performer declares each magnet's control ranges; absent keys are derived
    from ferro_art.scene import PresetError, load_preset

    def scene(**mag):
        return {"version": 1, "container": {"size": [0.05, 0.05, 0.03]},
                "fluid": [{"min": [0, 0, 0], "max": [0.05, 0.05, 0.006]}], "particles": {"spacing": 0.002},
                "magnets": [{"type": "dipole", "position": [0.025, 0.025, -0.01], "strength": 1.0, **mag}]}

    (r,) = ranges_from_scene(load_preset(scene(strength_min=0.2, strength_max=1.7, response=2.0,
                                               position_min=[0.01, 0.01, -0.02], position_max=[0.04, 0.04, -0.005])))
    assert (r.strength_min, r.strength_max, r.response) == (0.2, 1.7, 2.0)
    assert r.position_min == (0.01, 0.01, -0.02) and r.position_max == (0.04, 0.04, -0.005)
    # the response curve: half the control gives a quarter of the span, and it inverts
    assert r.strength(0.5) == pytest.approx(0.2 + 0.25 * 1.5)
    assert r.strength_control(r.strength(0.3)) == pytest.approx(0.3)
    assert r.position((0.5, 0.0, 1.0)) == pytest.approx((0.025, 0.01, -0.005))
    (d,) = ranges_from_scene(load_preset(scene()))  # nothing declared: derived as before
    assert (d.strength_min, d.strength_max, d.response) == (0.0, 2.0, 1.0)
    assert d.position_min == (0.0, 0.0, -0.03) and d.position_max == (0.05, 0.05, 0.03)
    # a broken range names the key
    with pytest.raises(PresetError, match=r"magnets\[0\]\.position_max"):
        load_preset(scene(position_min=[0.01, 0.01, 0.0], position_max=[0.04, 0.005, 0.01]))
    with pytest.raises(PresetError, match=r"magnets\[0\]\.strength_max"):
        load_preset(scene(strength_min=1.0, strength_max=1.0))
    with pytest.raises(PresetError, match=r"magnets\[0\]\.response"):
        load_preset(scene(response=0.0))


def test_set_ranges_swaps_what_a_fader_maps_to_and_what_oscquery_lists(server):
    # issue 22.5: a preset switch swaps the magnets' ranges, their count included; a message for a
    # magnet the playing preset lacks is counted (absent_magnet) and ignored, the server goes on
    import json
    import urllib.request

    from ferro_art.io import control_page
    from ferro_art.io.oscquery import OscQueryServer

    srv, controls = server
    c = SimpleUDPClient(*srv.address)
    oq = OscQueryServer(srv.port, RANGES, port=0, advertise=False).start()
    try:
        def tree():
            with urllib.request.urlopen(oq.url, timeout=5) as r:
                return json.loads(r.read())["CONTENTS"]["ferro"]["CONTENTS"]["magnet"]["CONTENTS"]

        def host_info():
            with urllib.request.urlopen(oq.url + "?HOST_INFO", timeout=5) as r:
                return json.loads(r.read())

        assert sorted(tree()) == ["0", "1"] and host_info()["NAMESPACE_VERSION"] == 0
        c.send_message("/ferro/magnet/0/strength", 0.5)
        assert wait_for(lambda: controls.snapshot().get(0, {}).get("strength") == 5.0)  # 0.5 of [0, 10]
        one = [MagnetRanges(100.0, 200.0, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))]
        srv.set_ranges(one)
        assert oq.set_ranges(one, "one") == 1
        assert sorted(tree()) == ["0"] and host_info()["PRESET"] == "one" and host_info()["NAMESPACE_VERSION"] == 1
        assert tree()["0"]["CONTENTS"]["strength_si"]["RANGE"] == [{"MIN": 100.0, "MAX": 200.0}]
        c.send_message("/ferro/magnet/0/strength", 0.5)
        c.send_message("/ferro/magnet/1/strength", 0.5)
        c.send_message("/ferro/magnet/0/strength_si", 999.0)
        assert wait_for(lambda: srv.counters()["received"] == 4)
        cnt = srv.counters()
        assert cnt["absent_magnet"] == 1 and cnt["rejected_by_reason"] == {"bad_index": 1}
        assert controls.snapshot() == {0: {"strength": 200.0}}  # 0.5 -> 150, then 999 clamped to the new range
        assert srv.last_reject.startswith("/ferro/magnet/1/strength") and "has 1" in srv.last_reject
        srv.set_ranges(RANGES)
        oq.set_ranges(RANGES, "two")
        assert sorted(tree()) == ["0", "1"] and host_info()["NAMESPACE_VERSION"] == 2
        c.send_message("/ferro/magnet/1/strength", 0.5)
        assert wait_for(lambda: controls.snapshot().get(1, {}).get("strength") == 0.0)  # 0.5 of [-4, 4]
    finally:
        oq.stop()
    html = control_page.page(one, ["one", "two"], version=7, preset="one").decode()
    assert "const VERSION = 7;" in html and "/ferro/magnet/0/strength" in html and "/ferro/magnet/1/" not in html
