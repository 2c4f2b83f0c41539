"""The browser control surface at ``/control`` of the live preview (issue 12, item 2).

One page, generated from the parameter table (``io/parameters.py``) for the show's magnets: per
magnet a strength slider, x/y/z sliders and an on switch; a button per preset of the show; reset
and pause. Every control is an ``<input>`` whose ``name`` is the OSC address it drives; the page
posts ``{"address": ..., "args": [...]}`` to ``/osc`` and the live loop hands that to the OSC
server's own parser as an OSC datagram (:func:`datagram`), so the page goes through the same
:class:`~ferro_art.controls.Controls`, ranges, validation and counters as OSC from a controller.

The page follows the playing preset (issue 22.5): the live loop renders it again at each preset
switch or reload (the new preset's magnets, their count included), and an open page polls
``/stats.json`` once a second and reloads itself when ``controls.version`` differs from the one
it was rendered with, so after a switch a browser shows the new preset's faders.
"""
from __future__ import annotations

import html
import json
import math

from . import parameters


def datagram(address: str, args) -> bytes:
    """The OSC message a control page post stands for (floats as f, ints as i, strings as s)."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    if not isinstance(address, str) or not isinstance(args, (list, tuple)) or len(args) > 8:
        raise ValueError("expected an address and a list of at most 8 arguments")
    mb = OscMessageBuilder(address)
    for a in args:
        if isinstance(a, bool) or not isinstance(a, (int, float, str)):
            raise ValueError(f"argument {a!r}: a number or a string")
        if isinstance(a, float) and not math.isfinite(a):
            raise ValueError(f"argument {a!r} is not finite")
        mb.add_arg(a)
    return mb.build().dgram


def _param(kind):
    for p in parameters.PARAMETERS:
        if p.kind == kind:
            return p
    raise KeyError(kind)


def page(ranges, presets=(), magnets=(), version=0, preset="") -> bytes:
    """The page for len(ranges) magnets, preset buttons for ``presets`` (names), initial values
    from ``magnets`` (the loop's snapshot: dicts with strength, position, on); ``version``: the
    live loop's controls version it was rendered for (it reloads when /stats.json has another),
    ``preset``: the playing preset's name (the heading)."""
    esc = html.escape
    rows = []
    strength, position, on = _param("strength"), _param("position"), _param("on")
    for i, r in enumerate(ranges):
        m = magnets[i] if i < len(magnets) else None
        u = r.strength_control(float(m["strength"])) if m else 0.5
        pos = [0.5, 0.5, 0.5]
        if m:
            pos = [0.0 if hi == lo else min(max((float(c) - lo) / (hi - lo), 0.0), 1.0)
                   for c, lo, hi in zip(m["position"], r.position_min, r.position_max)]
        a_s = esc(strength.address.replace(parameters.MAGNET, str(i)))
        a_p = esc(position.address.replace(parameters.MAGNET, str(i)))
        a_o = esc(on.address.replace(parameters.MAGNET, str(i)))
        axes = "".join(
            f'<label>{"xyz"[k]} <input type="range" name="{a_p}" data-axis="{k}" min="0" max="1" step="0.001" '
            f'value="{pos[k]:.3f}"></label>' for k in range(3))
        checked = " checked" if (m is None or m["on"]) else ""
        rows.append(
            f'<fieldset><legend>magnet {i}</legend>'
            f'<label>strength <input type="range" name="{a_s}" min="0" max="1" step="0.001" value="{u:.3f}"></label>'
            f'{axes}<label>on <input type="checkbox" name="{a_o}"{checked}></label></fieldset>')
    preset_addr = esc(_param("preset").address)
    buttons = "".join(f'<input type="button" name="{preset_addr}" value="{esc(p)}">' for p in presets)
    body = f"""<!doctype html><html><head><meta charset="utf-8"><title>ferro-art control</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>body{{font:15px sans-serif;background:#111;color:#ddd;margin:1em}}fieldset{{border:1px solid #444;margin:.6em 0}}
label{{display:block;margin:.3em 0}}input[type=range]{{width:70%;vertical-align:middle}}
input[type=button]{{margin:.2em;padding:.5em 1em}}#status{{color:#8a8}}</style></head><body>
<h1>ferro-art<span id="preset">{": " + esc(preset) if preset else ""}</span></h1>{"".join(rows)}
<fieldset><legend>show</legend>{buttons}
<input type="button" name="{esc(_param("reset").address)}" value="reset">
<label>pause <input type="checkbox" name="{esc(_param("pause").address)}"></label></fieldset>
<p id="status">ready</p>
<script>
const status = document.getElementById("status");
const VERSION = {int(version)};
// a preset switch brings its own controls: reload when the loop's controls version moves on
setInterval(() => fetch("/stats.json").then(r => r.json()).then(st => {{
  if (st.controls && st.controls.version !== VERSION) location.reload();
}}).catch(() => {{}}), 1000);
function send(address, args) {{
  fetch("/osc", {{method: "POST", headers: {{"Content-Type": "application/json"}},
                 body: JSON.stringify({{address: address, args: args}})}})
    .then(r => r.json()).then(j => {{ status.textContent = j.accepted ? "sent " + address : "rejected: " + j.reason; }})
    .catch(e => {{ status.textContent = "no connection: " + e; }});
}}
for (const el of document.querySelectorAll("input[name]")) {{
  const a = el.name;
  if (el.type === "range" && el.dataset.axis !== undefined) {{
    el.addEventListener("input", () => send(a, Array.from(document.querySelectorAll(
      'input[name="' + a + '"]')).sort((p, q) => p.dataset.axis - q.dataset.axis).map(x => parseFloat(x.value))));
  }} else if (el.type === "range") {{
    el.addEventListener("input", () => send(a, [parseFloat(el.value)]));
  }} else if (el.type === "checkbox") {{
    el.addEventListener("change", () => send(a, [el.checked ? 1 : 0]));
  }} else if (a === {json.dumps(_param("preset").address)}) {{
    el.addEventListener("click", () => send(a, [el.value]));
  }} else {{
    el.addEventListener("click", () => send(a, []));
  }}
}}
</script></body></html>
"""
    return body.encode()
