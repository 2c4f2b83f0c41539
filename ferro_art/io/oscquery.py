"""OSCQuery: the live show's OSC namespace over HTTP, for controllers to discover (issue 12.1).

The Vidvox/ossia OSCQuery proposal: ``GET /`` answers the JSON tree of every address the OSC
server accepts (``io/parameters.py``, one node per magnet of the playing preset) with its ``TYPE``,
``RANGE``, ``UNIT``, ``DESCRIPTION``, ``ACCESS`` and current ``VALUE``; ``GET /<address>`` one
node, ``GET /<address>?VALUE`` (or any single attribute) just that; ``GET /?HOST_INFO`` names the
OSC port and transport. Values come from the live loop's snapshot of the magnets, refreshed every
frame (:meth:`OscQueryServer.set_values`), so a value set over OSC shows at the next frame.

The tree follows the playing preset (issue 22.5): a preset switch or reload swaps its magnets
and their ranges (:meth:`OscQueryServer.set_ranges`, at the frame where the new preset starts),
so ``/ferro/magnet/1/...`` is there only while a preset with two magnets plays. The proposal's
way to say so is a ``PATH_ADDED`` / ``PATH_REMOVED`` / ``PATH_CHANGED`` push over its websocket
to ``LISTEN`` clients; this server has no websocket (``HOST_INFO`` lists neither ``LISTEN`` nor
``PATH_CHANGED`` and no ``WS_PORT``), so clients re-query over HTTP: every answer is built from
the tree of the moment (``Cache-Control: no-cache``), and ``GET /?HOST_INFO`` carries
``NAMESPACE_VERSION`` (non-standard: a counter bumped at each swap) and ``PRESET`` (the playing
preset's name), so a client can poll that small answer and re-read the tree when it changes.

Where the ``zeroconf`` package is installed (the ``oscquery`` extra) the server is advertised
as ``_oscjson._tcp`` and the OSC port as ``_osc._udp``, on the interface the server binds
(127.0.0.1 unless told otherwise, like every listener here); without it the HTTP side works alone.
"""
from __future__ import annotations

import json
import logging
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote, urlsplit

from . import parameters

log = logging.getLogger("ferro_art.oscquery")

EXTENSIONS = {"ACCESS": True, "VALUE": True, "RANGE": True, "DESCRIPTION": True, "UNIT": True,
              "TYPE": True, "FULL_PATH": True, "CONTENTS": True}
ATTRIBUTES = ("TYPE", "RANGE", "UNIT", "DESCRIPTION", "ACCESS", "VALUE", "FULL_PATH", "CONTENTS", "HOST_INFO")
UNITS = {"position_si": "distance.m"}  # OSCQuery unit names where one exists (strength's depends on the magnet)


def _unit(p):
    return UNITS.get(p.kind, "")


def _range(p, r):
    """RANGE: one {MIN, MAX} per argument (r: the magnet's MagnetRanges, or None)."""
    n = len(p.types)
    if p.kind in ("strength", "position"):
        return [{"MIN": 0.0, "MAX": 1.0}] * n
    if p.kind == "strength_si" and r is not None:
        lo, hi = sorted((r.strength_min, r.strength_max))
        return [{"MIN": lo, "MAX": hi}]
    if p.kind == "position_si" and r is not None:
        return [{"MIN": min(a, b), "MAX": max(a, b)} for a, b in zip(r.position_min, r.position_max)]
    if p.kind in ("on", "pause"):
        return [{"MIN": 0, "MAX": 1}]
    return [{}] * n


def _value(p, r, m, paused):
    """VALUE of one address, from the magnet snapshot m (dict) or the paused flag; None if unknown."""
    if p.kind == "pause":
        return [1 if paused else 0]
    if m is None:
        return None
    if p.kind == "strength" and r is not None:
        return [r.strength_control(float(m["strength"]))]
    if p.kind == "position" and r is not None:
        return [0.0 if hi == lo else (float(c) - lo) / (hi - lo)
                for c, lo, hi in zip(m["position"], r.position_min, r.position_max)]
    if p.kind == "strength_si":
        return [float(m["strength"])]
    if p.kind == "position_si":
        return [float(c) for c in m["position"]]
    if p.kind == "on":
        return [1 if m["on"] else 0]
    if p.kind == "direction" and "direction" in m:
        return [float(c) for c in m["direction"]]
    return None


class OscQueryServer:
    """HTTP namespace server (a thread of its own) for an OSC server listening on osc_port."""

    def __init__(self, osc_port: int, ranges, host: str = "127.0.0.1", port: int = 0, name: str = "ferro-art",
                 advertise: bool = True):
        self.osc_port = int(osc_port)
        self._tree = (list(ranges), 0, "")  # (ranges, version, preset): swapped whole (set_ranges)
        self.name = name
        self._values = ([], False)  # (magnet dicts, paused): swapped whole, read without a lock
        self._httpd = ThreadingHTTPServer((host, int(port)), self._handler())
        self._httpd.daemon_threads = True
        self._thread = None
        self._zc = None
        self._advertise = advertise
        self.requests = 0

    # ---- what it serves -------------------------------------------------------------------
    def set_values(self, magnets, paused: bool) -> None:
        """The current magnets (dicts with strength, position, on, direction) and the pause flag."""
        self._values = (list(magnets), bool(paused))

    def set_ranges(self, ranges, preset: str = "") -> int:
        """The playing preset's magnets (their MagnetRanges) and name: the tree's per-magnet
        nodes and RANGEs from now on. Bumps and returns :attr:`version`."""
        self._tree = (list(ranges), self._tree[1] + 1, str(preset))
        return self._tree[1]

    @property
    def ranges(self) -> list:
        return self._tree[0]

    @property
    def version(self) -> int:
        """Bumped at each :meth:`set_ranges` (HOST_INFO's NAMESPACE_VERSION)."""
        return self._tree[1]

    def host_info(self, tree=None) -> dict:
        _, version, preset = tree or self._tree
        return {"NAME": self.name, "OSC_PORT": self.osc_port, "OSC_TRANSPORT": "UDP", "EXTENSIONS": EXTENSIONS,
                "NAMESPACE_VERSION": version, "PRESET": preset}

    def namespace(self, tree=None) -> dict:
        ranges = (tree or self._tree)[0]
        mags, paused = self._values
        root = {"FULL_PATH": "/", "CONTENTS": {}}
        for p in parameters.PARAMETERS:
            idxs = range(len(ranges)) if p.per_magnet else [None]
            for i in idxs:
                address = p.address.replace(parameters.MAGNET, str(i)) if i is not None else p.address
                r = ranges[i] if i is not None else None
                m = mags[i] if i is not None and i < len(mags) else None
                node = {"FULL_PATH": address, "TYPE": p.types or "N",
                        "ACCESS": 2 if p.kind in ("reset", "preset") else 3,
                        "DESCRIPTION": p.description.replace("`", ""), "RANGE": _range(p, r)}
                if _unit(p):
                    node["UNIT"] = [_unit(p)] * len(p.types)
                v = _value(p, r, m, paused)
                if v is not None:
                    node["VALUE"] = v
                cur = root
                parts = address.strip("/").split("/")
                for k, part in enumerate(parts[:-1]):
                    cur = cur["CONTENTS"].setdefault(part, {"FULL_PATH": "/" + "/".join(parts[:k + 1]), "CONTENTS": {}})
                cur["CONTENTS"][parts[-1]] = node
        return root

    def node(self, path: str, tree=None):
        cur = self.namespace(tree)
        for part in [q for q in path.strip("/").split("/") if q]:
            cur = cur.get("CONTENTS", {}).get(part)
            if cur is None:
                return None
        return cur

    # ---- HTTP -----------------------------------------------------------------------------
    def _handler(self):
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                server.requests += 1
                tree = server._tree  # one version of the tree for the whole answer
                u = urlsplit(self.path)
                attr = unquote(u.query).split("=")[0].upper() if u.query else ""
                if attr == "HOST_INFO":
                    return self._json(server.host_info(tree))
                node = server.node(unquote(u.path), tree)
                if node is None:
                    return self._send(404, b"no such OSC address\n", "text/plain")
                if attr:
                    if attr not in ATTRIBUTES:
                        return self._send(400, b"unknown attribute\n", "text/plain")
                    if attr not in node:
                        return self._send(204, b"", "text/plain")  # the proposal's "no value"
                    return self._json({attr: node[attr]})
                return self._json(node)

            def _json(self, obj):
                self._send(200, json.dumps(obj).encode(), "application/json")

            def _send(self, code, body, ctype):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-cache")  # revalidate: the tree follows the preset
                self.end_headers()
                if body:
                    self.wfile.write(body)

            def log_message(self, *args):  # quiet: a controller polls
                pass

        return Handler

    @property
    def address(self) -> tuple:
        return self._httpd.server_address[:2]

    @property
    def url(self) -> str:
        h, p = self.address
        return f"http://{h}:{p}/"

    def start(self) -> "OscQueryServer":
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="oscquery", daemon=True)
        self._thread.start()
        if self._advertise:
            self._register()
        return self

    def _register(self):
        try:
            from zeroconf import ServiceInfo, Zeroconf
        except ImportError:
            log.warning("OSCQuery on %s (zeroconf not installed: not advertised; pip install ferro-art[oscquery])",
                        self.url)
            return
        host, port = self.address
        try:
            self._zc = Zeroconf(interfaces=[host] if host not in ("0.0.0.0", "") else None)
            addr = [socket.inet_aton(host if host not in ("0.0.0.0", "") else "127.0.0.1")]
            label = f"{self.name}-{port}"
            self._infos = [
                ServiceInfo("_oscjson._tcp.local.", f"{label}._oscjson._tcp.local.", addresses=addr, port=port,
                            server=f"{label}.local."),
                ServiceInfo("_osc._udp.local.", f"{label}._osc._udp.local.", addresses=addr, port=self.osc_port,
                            server=f"{label}.local."),
            ]
            for info in self._infos:
                self._zc.register_service(info)
            log.warning("OSCQuery on %s, advertised as %s._oscjson._tcp", self.url, label)
        except Exception as e:  # no multicast here: the HTTP side still works
            log.warning("OSCQuery on %s; zeroconf advertisement failed: %r", self.url, e)
            self._zc = None

    def stop(self) -> None:
        if self._zc is not None:
            try:
                for info in self._infos:
                    self._zc.unregister_service(info)
                self._zc.close()
            except Exception:
                pass
            self._zc = None
        self._httpd.shutdown()
        self._httpd.server_close()
