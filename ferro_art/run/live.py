"""The real-time loop: `ferro-art live PRESET`.

Each frame, on a monotonic clock at the target rate:
    input (OSC, audio envelope) -> controls -> magnets -> SPH + magnetics -> spikes -> render -> sinks
The simulation advances 1/fps of simulated time per frame, but spends at most its share of the
frame budget: when the CPU can not keep up, fewer substeps run (slow motion) rather than fewer
frames. Sinks are non-blocking (latest frame wins, drops counted). Only what the scene and the
flags ask for is started: no [inputs.osc] and no --osc -> no OSC server; no audio -> no decoder.
"""
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..controls import Controls, resolve_overrides
from ..scene import PresetError, load_preset
from .pipeline import Pipeline

log = logging.getLogger("ferro_art.live")

# share of the frame period the simulation may use; the rest is for spikes, render and sinks
SIM_SHARE = 0.4


def parse_hostport(text: str, default_host="127.0.0.1"):
    """'HOST:PORT' or 'PORT' -> (host, port); IPv6 as [::1]:PORT."""
    text = text.strip()
    if text.startswith("["):
        host, _, port = text[1:].partition("]:")
    elif text.count(":") == 1:
        host, port = text.split(":")
    else:
        host, port = default_host, text
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"expected HOST:PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"port out of range 0..65535: {p}")
    return host or default_host, p


class PresetWatcher:
    """Hot reload: polls the preset file's mtime (and size); a new version is validated first and
    the last good scene is kept when it fails."""

    def __init__(self, path):
        self.path = Path(path)
        self.sig = self._sig()

    def _sig(self):
        try:
            st = self.path.stat()
            return (st.st_mtime_ns, st.st_size)
        except OSError:
            return None

    def poll(self):
        """A newly valid scene, or None (unchanged, or changed but invalid: logged)."""
        sig = self._sig()
        if sig == self.sig or sig is None:
            return None
        self.sig = sig
        try:
            scene = load_preset(self.path)
        except PresetError as e:
            log.error("preset reload failed, keeping the last good one: %s", e)
            return None
        log.warning("preset reloaded: %s", self.path)
        return scene


class LiveLoop:
    def __init__(self, preset_path, arch="auto", fps=None, osc=None, preview=None, stream=None, size=None,
                 frames=None, seconds=None, stats_file=None, render_scale=None):
        self.preset_path = Path(preset_path)
        self.scene = load_preset(self.preset_path)
        self.arch = arch
        self.size = size
        if render_scale is None:
            render_scale = self.scene.render.live_scale if self.scene.render else 1.0
        self.render_scale = float(render_scale)
        self.fps = float(fps or (self.scene.render.fps if self.scene.render else 30.0))
        self.max_frames = frames if frames is not None else (int(seconds * self.fps) if seconds else None)
        self.controls = Controls()
        self.stop_event = threading.Event()
        self.stats_file = stats_file
        self.stats: dict = {}
        self.frame = 0
        self.osc = None
        self._osc_arg = osc
        self.watcher = PresetWatcher(self.preset_path)
        self._build(self.scene)
        self._start_osc()
        self.sinks = []
        self.preview = None
        if preview:
            from ..io.sinks import MjpegPreview

            host, port = parse_hostport(preview)
            self.preview = MjpegPreview(host, port)
            log.warning("preview on %s", self.preview.url)
        if stream:
            self._open_stream(stream)

    # ---- assembly --------------------------------------------------------------------
    def _build(self, scene):
        w, h = self.size if self.size else (None, None)
        cfg_w = w or (scene.render.width if scene.render else 640)
        cfg_h = h or (scene.render.height if scene.render else 360)
        self.out_size = (cfg_w, cfg_h)
        # internal render size may be lower and upscaled (render_scale < 1), even sizes for H.264
        iw = max(16, int(cfg_w * self.render_scale) // 2 * 2)
        ih = max(16, int(cfg_h * self.render_scale) // 2 * 2)
        self.pipe = Pipeline(scene, arch=self.arch, render=True, width=iw, height=ih, fps=self.fps)
        self.pipe.sim.profile = True
        self.pipe.renderer.profile = True
        self.scene = scene
        self.audio = None
        if scene.inputs is not None and scene.inputs.audio is not None:
            from ..io.audio import AudioDriver

            self.audio = AudioDriver(scene.inputs.audio, self.fps)
            self.audio.start_clock()

    def _start_osc(self):
        spec = self._osc_arg
        cfg = self.scene.inputs.osc if self.scene.inputs is not None else None
        if spec is None and cfg is None:
            return  # the scene asks for no OSC: no server, no thread, no socket
        from ..io.osc import OscServer, ranges_from_scene

        host, port = parse_hostport(spec) if spec else (cfg.host, cfg.port)
        status_host = cfg.status_host if cfg is not None else ""
        status_port = cfg.status_port if cfg is not None else 9001
        self.osc = OscServer(self.controls, ranges_from_scene(self.scene), host=host, port=port,
                             status_host=status_host, status_port=status_port).start()
        log.warning("OSC on %s:%d", *self.osc.address)

    def _open_stream(self, target):
        from ..io.sinks import FfmpegSink, LiveSink, RawStdoutSink

        w, h = self.out_size
        if target == "-":
            out = sys.stdout.buffer
            self.sinks.append(LiveSink(lambda: RawStdoutSink(w, h, stream=out), name="stdout"))
        else:
            self.sinks.append(LiveSink(lambda: FfmpegSink(target, w, h, self.fps), name=target))

    # ---- the loop ----------------------------------------------------------------------
    def _apply_inputs(self, t_wall):
        name = self.controls.consume_preset()
        if name:
            self._switch_preset(name)
        if self.controls.consume_reset():
            self._build(self.scene)
        overrides = [self.controls.snapshot()]
        if self.audio is not None:
            i, ov = self.audio.override_at_time(t_wall)
            overrides.append({i: ov})
        self.pipe.sim.set_overrides(resolve_overrides(self.scene.magnets, self.pipe.sim.time, *overrides))

    def _switch_preset(self, name):
        """/ferro/preset NAME: a preset from the same folder, by name only (never an arbitrary path)."""
        safe = Path(name).name
        cand = self.preset_path.parent / (safe if safe.endswith(".toml") else safe + ".toml")
        if safe != name or not cand.is_file():  # a path component, or no such preset beside this one
            log.error("preset %r not found in %s", name, self.preset_path.parent)
            return
        try:
            scene = load_preset(cand)
        except PresetError as e:
            log.error("preset %r rejected: %s", name, e)
            return
        self.preset_path = cand
        self.watcher = PresetWatcher(cand)
        self._build(scene)

    def _advance(self, budget_s):
        """1/fps of simulated time, or as much of it as fits in budget_s of wall time."""
        sim = self.pipe.sim
        target = sim.time + 1.0 / self.fps
        t0 = time.perf_counter()
        steps = 0
        while sim.time < target - 1e-12:
            sim.step(max_dt=target - sim.time)
            steps += 1
            if time.perf_counter() - t0 > budget_s:
                break
        return steps, sim.time >= target - 1e-12

    def _upscale(self, img):
        w, h = self.out_size
        if img.shape[1] == w and img.shape[0] == h:
            return img
        import cv2

        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)

    def run(self) -> int:
        period = 1.0 / self.fps
        t_start = time.monotonic()
        next_t = t_start
        window = {"frames": 0, "t0": time.monotonic(), "late": 0, "slow": 0, "steps": 0}
        lat = {"seq": self.controls.last_change()[0], "last_ms": None}
        stage_ms: dict = {}
        dropped = 0
        while not self.stop_event.is_set():
            if self.max_frames is not None and self.frame >= self.max_frames:
                break
            now = time.monotonic()
            if now < next_t:
                self.stop_event.wait(next_t - now)
                continue
            if now - next_t > 2 * period:  # too late: skip the missed slots (counted as drops)
                missed = int((now - next_t) / period)
                dropped += missed
                next_t += missed * period
            next_t += period
            frame_t0 = time.perf_counter()
            seq_before, t_change = self.controls.last_change()
            scene = self.watcher.poll()
            if scene is not None:
                try:
                    self._build(scene)
                except Exception as e:  # noqa: BLE001 - keep playing the last good scene
                    log.error("preset reload failed at build: %s", e)
            self._apply_inputs(now - t_start)
            self.pipe.sim.timings, self.pipe.renderer.timings = {}, {}
            steps, complete = (0, True) if self.controls.paused else self._advance(SIM_SHARE * period)
            window["steps"] += steps
            window["slow"] += 0 if complete else 1
            if self.controls.last_change()[0] != seq_before and self.pipe.sim.magnetics is not None:
                # input arrived during the steps: refresh the field the spikes see before rendering,
                # so the picture answers within this frame (input-to-frame latency)
                seq_before, t_change = self.controls.last_change()
                self._apply_inputs(time.monotonic() - t_start)
                self.pipe.sim.magnetics.update_field(self.pipe.sim.magnet_states())
            img = self._upscale(self.pipe.render(period))
            for s in self.sinks:
                s.write(img)
            if self.preview is not None:
                self.preview.write(img)
            if seq_before != lat["seq"]:  # the first frame that reflects a control change
                lat["seq"] = seq_before
                lat["last_ms"] = (time.monotonic() - t_change) * 1e3
            for k, v in self.pipe.timings_ms().items():
                stage_ms[k] = stage_ms.get(k, 0.0) + v
            stage_ms["frame"] = stage_ms.get("frame", 0.0) + (time.perf_counter() - frame_t0) * 1e3
            self.frame += 1
            window["frames"] += 1
            el = time.monotonic() - window["t0"]
            if el >= 1.0 or (self.max_frames is not None and self.frame >= self.max_frames):
                nfr = max(window["frames"], 1)
                self.stats = self._stats(window["frames"] / el, {k: v / nfr for k, v in stage_ms.items()},
                                         dropped, lat["last_ms"], window)
                self._publish()
                window = {"frames": 0, "t0": time.monotonic(), "late": 0, "slow": 0, "steps": 0}
                stage_ms = {}
        return 0

    def _stats(self, fps, stage_ms, dropped, latency_ms, window):
        sink_drops = sum(s.stats()["drops"] for s in self.sinks)
        mags = [
            {"position": [float(c) for c in m.position], "strength": float(m.strength), "on": bool(m.on),
             "type": m.type}
            for m in self.pipe.sim.magnet_states()
        ]
        osc = self.osc.counters() if self.osc else {"received": 0, "rejected": 0, "accepted": 0}
        return {
            "frame": self.frame,
            "fps": round(fps, 2),
            "target_fps": self.fps,
            "dropped": int(dropped + sink_drops),
            "sim_time": round(self.pipe.sim.time, 4),
            "sim_steps_per_frame": round(window["steps"] / max(window["frames"], 1), 2),
            "slow_motion_frames": window["slow"],
            "paused": self.controls.paused,
            "latency_ms": None if latency_ms is None else round(latency_ms, 1),
            "ms": {k: round(v, 2) for k, v in stage_ms.items()},
            "osc": {k: osc[k] for k in ("received", "accepted", "rejected") if k in osc}
            | ({"rejected_by_reason": osc["rejected_by_reason"]} if "rejected_by_reason" in osc else {}),
            "magnets": mags,
            "magnetization": None if self.pipe.sim.magnetics is None else {
                "iterations": self.pipe.sim.stats.magnetization_iterations,
                "converged": self.pipe.sim.stats.magnetization_converged,
                "unconverged_solves": self.pipe.sim.magnetics.unconverged,
                "reason": self.pipe.sim.magnetics.last_info.get("reason", ""),
            },
            "preset": str(self.preset_path),
            "sinks": [s.stats() for s in self.sinks],
        }

    def _publish(self):
        st = self.stats
        ms = st["ms"]
        print(
            f"live: frame {st['frame']} {st['fps']:.1f} fps (target {st['target_fps']:g}) dropped {st['dropped']} "
            f"frame {ms.get('frame', 0):.0f} ms (sim {sum(v for k, v in ms.items() if k.startswith('sim.')):.0f}, "
            f"render {sum(v for k, v in ms.items() if k.startswith('render.')):.0f}) "
            f"osc {st['osc'].get('received', 0)}/{st['osc'].get('rejected', 0)} rejected "
            f"latency {st['latency_ms']} ms",
            file=sys.stderr,
            flush=True,
        )
        if self.preview is not None:
            self.preview.set_stats(st)
        if self.osc is not None:
            self.osc.send_status({"fps": st["fps"], "frame": st["frame"], "dropped": st["dropped"]})
        if self.stats_file:
            tmp = f"{self.stats_file}.tmp"
            with open(tmp, "w") as f:
                json.dump(st, f)
            os.replace(tmp, self.stats_file)

    def close(self):
        if self.osc is not None:
            self.osc.stop()
        for s in self.sinks:
            s.close()
        if self.preview is not None:
            self.preview.close()


def run_live(args) -> int:
    loop = LiveLoop(args.preset, arch=args.arch, fps=args.fps, osc=args.osc, preview=args.preview,
                    stream=args.stream, size=args.size, frames=args.frames, seconds=args.seconds,
                    stats_file=args.stats_file, render_scale=args.render_scale)

    def stop(signum, frame):
        loop.stop_event.set()

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return loop.run()
    finally:
        loop.close()
        for s, h in old.items():
            signal.signal(s, h)
