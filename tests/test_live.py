"""The live process with real parts: OSC over loopback, malformed packets, MJPEG preview, stats."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from pythonosc.udp_client import SimpleUDPClient

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get_stats(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/stats.json", timeout=5) as r:
        return json.loads(r.read())


def wait_for(pred, timeout, what, proc=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"live process exited ({proc.returncode}) while waiting for {what}: "
                                 + proc.stderr.read().decode()[-3000:])
        try:
            v = pred()
            if v:
                return v
        except OSError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def live():
    osc_port, http_port, oq_port = free_port(socket.SOCK_DGRAM), free_port(), free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ferro_art.cli", "live", str(ROOT / "presets" / "live.toml"),
         "--osc", f"127.0.0.1:{osc_port}", "--preview", f"127.0.0.1:{http_port}", "--oscquery", f"127.0.0.1:{oq_port}",
         "--render-scale", "0.5", "--arch", "cpu", "--show", str(ROOT / "presets" / "live.toml")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )
    try:
        wait_for(lambda: get_stats(http_port).get("frame", 0) > 0, 180, "the first stats", proc)
        yield proc, osc_port, http_port, oq_port
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]


def test_osc_client_moves_the_magnet(live):
    proc, osc_port, http_port, _ = live
    c = SimpleUDPClient("127.0.0.1", osc_port)
    c.send_message("/ferro/magnet/0/position_si", [0.01, 0.03, -0.02])
    c.send_message("/ferro/magnet/0/strength_si", 0.25)

    def moved():
        m = get_stats(http_port)["magnets"][0]
        return abs(m["position"][0] - 0.01) < 1e-6 and abs(m["position"][2] + 0.02) < 1e-6 and abs(m["strength"] - 0.25) < 1e-6

    wait_for(moved, 30, "the magnet to move in /stats.json")
    st = get_stats(http_port)
    assert st["latency_ms"] is not None and st["latency_ms"] >= 0


def test_malformed_packets_and_flood_leave_it_running(live):
    proc, osc_port, http_port, _ = live
    before = get_stats(http_port)["osc"]
    junk = [b"", b"\x00", b"/ferro/magnet/0/strength\x00\x00\x00\x00,f\x00\x00\x00\x00",  # truncated float
            b"/ferro/magnet/0/strength\x00\x00\x00\x00,s\x00\x00\xff\xfe\x00\x00",  # non-UTF-8 string
            b"#bundle\x00" + b"\x00" * 3, b"garbage" * 50, b"/ferro/nope\x00,\x00\x00\x00"]
    nan = b"/ferro/magnet/0/strength\x00\x00\x00\x00,f\x00\x00\x7f\xc0\x00\x00"
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for pkt in junk + [nan]:
            s.sendto(pkt, ("127.0.0.1", osc_port))
            sent += 1
        for k in range(5000):  # flood of valid messages
            s.sendto(b"/ferro/magnet/0/on\x00\x00,i\x00\x00\x00\x00\x00\x01", ("127.0.0.1", osc_port))
            sent += 1
    def counted():
        o = get_stats(http_port)["osc"]
        return o if o["received"] - before["received"] >= 0.25 * sent and o["rejected"] - before["rejected"] >= len(junk) else None
    after = wait_for(counted, 30, "the OSC counters")
    assert after["rejected"] - before["rejected"] >= len(junk) + 1  # every malformed one, NaN included
    assert after["accepted"] + after["rejected"] == after["received"]
    f0 = get_stats(http_port)["frame"]
    wait_for(lambda: get_stats(http_port)["frame"] > f0, 30, "frames to keep coming")
    assert proc.poll() is None


def test_mjpeg_preview_serves_jpeg_frames(live):
    proc, osc_port, http_port, _ = live
    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/stream.mjpg", timeout=30) as r:
        assert "multipart/x-mixed-replace" in r.headers["Content-Type"]
        buf, jpegs, t0 = b"", 0, time.monotonic()
        while jpegs < 3 and time.monotonic() - t0 < 60:
            buf += r.read1(65536)
            while True:
                a = buf.find(b"\xff\xd8")
                b = buf.find(b"\xff\xd9", a + 2)
                if a < 0 or b < 0:
                    break
                jpegs += 1
                buf = buf[b + 2:]
    assert jpegs >= 3
    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/", timeout=10) as r:
        assert b"stream.mjpg" in r.read()


def test_no_osc_section_starts_no_server(tmp_path):
    code = (
        "import sys\n"
        "from ferro_art.run.live import LiveLoop\n"
        f"loop = LiveLoop(r'{ROOT / 'presets' / 'test_small.toml'}', arch='cpu', frames=1, show=[])\n"
        "loop.run(); loop.close()\n"
        "print('OSC', loop.osc, 'AUDIO', loop.audio, 'MODS', sorted(m for m in sys.modules if m.startswith('ferro_art.io.')))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OSC None AUDIO None MODS []" in r.stdout, r.stdout


def get_json(url):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def test_oscquery_namespace_discovery_and_values(live):
    # issue 12.1: the namespace over HTTP from a real client, the OSC port in HOST_INFO, a value
    # set over OSC in VALUE, and the _oscjson._tcp service found by a zeroconf browse on loopback
    proc, osc_port, http_port, oq_port = live
    base = f"http://127.0.0.1:{oq_port}"
    info = get_json(base + "/?HOST_INFO")
    assert info["OSC_PORT"] == osc_port and info["OSC_TRANSPORT"] == "UDP"
    ns = get_json(base + "/")
    m0 = ns["CONTENTS"]["ferro"]["CONTENTS"]["magnet"]["CONTENTS"]["0"]["CONTENTS"]
    from ferro_art.io import parameters

    per_magnet = {p.address.rsplit("/", 1)[1] for p in parameters.PARAMETERS if p.per_magnet}
    assert set(m0) == per_magnet  # every address of the table, nothing else
    assert m0["strength"]["TYPE"] == "f" and m0["strength"]["RANGE"] == [{"MIN": 0.0, "MAX": 1.0}]
    assert m0["position_si"]["UNIT"] == ["distance.m"] * 3 and len(m0["position_si"]["RANGE"]) == 3
    assert m0["strength"]["DESCRIPTION"]
    assert "pause" in ns["CONTENTS"]["ferro"]["CONTENTS"]
    SimpleUDPClient("127.0.0.1", osc_port).send_message("/ferro/magnet/0/strength_si", 0.3)
    wait_for(lambda: abs(get_json(base + "/ferro/magnet/0/strength_si?VALUE")["VALUE"][0] - 0.3) < 1e-6,
             30, "the OSC value in OSCQuery's VALUE", proc)
    with pytest.raises(urllib.error.HTTPError):
        get_json(base + "/ferro/magnet/0/colour")

    from zeroconf import ServiceBrowser, Zeroconf

    zc = Zeroconf(interfaces=["127.0.0.1"])
    found = []

    class Listener:
        def add_service(self, zc_, type_, name):
            si = zc_.get_service_info(type_, name, timeout=2000)
            if si is not None:
                found.append(si.port)

        def update_service(self, *a):
            pass

        def remove_service(self, *a):
            pass

    try:
        ServiceBrowser(zc, "_oscjson._tcp.local.", Listener())
        wait_for(lambda: oq_port in found, 15, "the _oscjson._tcp service over zeroconf")
    finally:
        zc.close()


def test_browser_control_page_moves_the_magnet(live):
    # issue 12.2: /control in a real headless Chromium; every control is an <input> named by the
    # OSC address it drives, and a slider moves the magnet in /stats.json through OSC's own parser
    import shutil

    from playwright.sync_api import sync_playwright

    from ferro_art.io import parameters
    from ferro_art.io.osc import ranges_from_scene
    from ferro_art.scene import load_preset

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no Chromium on this machine")
    proc, osc_port, http_port, _ = live
    (r,) = ranges_from_scene(load_preset(ROOT / "presets" / "live.toml"))[:1]
    table = {p.address.replace(parameters.MAGNET, "0") for p in parameters.PARAMETERS}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{http_port}/control")
            names = set(page.eval_on_selector_all("input[name]", "els => els.map(e => e.name)"))
            assert names <= table and {"/ferro/magnet/0/strength", "/ferro/magnet/0/position",
                                       "/ferro/magnet/0/on", "/ferro/reset", "/ferro/pause", "/ferro/preset"} <= names
            before = get_stats(http_port)["latency_ms"]
            page.fill('input[name="/ferro/magnet/0/strength"]', "0.9")
            want = r.strength(0.9)
            wait_for(lambda: abs(get_stats(http_port)["magnets"][0]["strength"] - want) < 1e-6 * max(1.0, abs(want)),
                     30, "the slider's strength in /stats.json", proc)
            page.wait_for_function("document.getElementById('status').textContent.startsWith('sent')")
            # the x slider sends all three axes through /ferro/magnet/0/position
            page.fill('input[name="/ferro/magnet/0/position"][data-axis="0"]', "0.25")
            want_x = r.position((0.25, 0.0, 0.0))[0]
            wait_for(lambda: abs(get_stats(http_port)["magnets"][0]["position"][0] - want_x) < 1e-6,
                     30, "the x slider's position in /stats.json", proc)
            # a post the OSC parser rejects is answered with its reason, and counted like OSC
            res = page.evaluate("""() => fetch('/osc', {method: 'POST', body: JSON.stringify(
                {address: '/ferro/magnet/9/strength', args: [0.5]})}).then(r => r.json())""")
            assert res["accepted"] is False and "magnet 9" in res["reason"]
            st = get_stats(http_port)
            assert st["latency_ms"] is not None and st["latency_ms"] >= 0 and st["latency_ms"] != before
        finally:
            browser.close()
