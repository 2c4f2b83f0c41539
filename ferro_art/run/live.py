"""The real-time loop: `ferro-art live PRESET`.

Each frame, on a monotonic clock at the target rate:
    input (OSC, audio envelope) -> controls -> magnets -> SPH + magnetics -> spikes -> render -> sinks
The simulation advances 1/fps of simulated time per frame, but spends at most its share of the
frame budget: when the CPU can not keep up, fewer substeps run (slow motion) rather than fewer
frames. Sinks are non-blocking (latest frame wins, drops counted) and live, with the preview, in
a process of their own (io/outputs.py) that repeats the last frame on the preset's clock while no
new one comes (a build: the stream never stops). Only what the scene and the
flags ask for is started: no [inputs.osc] and no --osc -> no OSC server; no audio -> no decoder.

What is driven by time besides the fluid (the spikes' growth and decay, the track's envelope of
[inputs.audio]) follows the playing preset's ``live.clock``: "wall" (seconds since the preset
started playing or was reset; the default) or "simulation" (the simulation's own time, so that in
slow motion the spikes and the track slow down with the fluid). Keyframes always follow the
simulation's time (the simulation evaluates them at every step), and live input (OSC, --audio-in)
is always now.

Timing: the stats' ``ms`` has the frame's, the simulation's and the render's wall time (no
synchronisation needed: the render ends with a read-back). ``--profile`` adds each stage of the
simulation and of the renderer (``sim.*``, ``render.*``); that makes every stage wait for its
kernels (``ti.sync``), which costs time at every step, so it is off unless asked for.
"""
import collections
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
from ..scene import PresetError, load_preset, section_defaults
from ..scene.animation import magnet_states
from .pipeline import Pipeline

log = logging.getLogger("ferro_art.live")

# The simulation may use what the rest of the frame (spikes, render, upscale, sinks: measured, a
# running mean) leaves of the frame period, less a margin for jitter, and never less than SIM_SHARE.
# (A fixed 40 % left ~10 ms of every 67 ms frame unused on the live preset; a 15 % margin left too
# little room for the frame after a reset, whose solves start cold: 71-82 % in the worst 3 s of resets.)
SIM_SHARE = 0.15  # the least share (one step always runs): a slow render must not push frames late
FRAME_MARGIN = 0.2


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


def _plain(v):
    """A copy of ``v`` with numpy scalars and tuples turned into JSON's own types."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, collections.deque)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def show_presets(main: Path, show=None) -> list[Path]:
    """The presets of a show: the main one first, then ``show`` (paths) or, by default, every
    other ``*.toml`` in the main preset's folder (what /ferro/preset NAME may switch to)."""
    main = Path(main)
    others = [Path(p) for p in show] if show is not None else sorted(main.parent.glob("*.toml"))
    out = [main]
    for p in others:
        if p.resolve() != main.resolve() and p.resolve() not in [q.resolve() for q in out]:
            out.append(p)
    return out


class Show:
    """Every preset of a show, prepared once (built, kernels compiled by a warm-up frame).

    Presets of the same shape (``Pipeline.shape``) share one Pipeline: a switch between them is
    a reset in place with the other scene's values. A switch or a reload therefore costs a
    reset (ms), never a build, for any scene prepared here. A scene of a new shape (a reload
    that changed the particle count, the container, the frame size or the grid) is the one
    case that builds: ``prepare`` runs on the loop's thread (Taichi compiles and allocates only
    on the main thread) and is counted in ``builds``. ``before_build(scene, why)`` is called as
    it starts ("new shape: ..."): the loop says "building" in its stats, the outputs (another
    process: the build holds this one's GIL) repeat the last frame meanwhile.
    """

    def __init__(self, build, before_build=None):
        self._build = build  # scene -> Pipeline (not warmed up)
        self._before_build = before_build  # (scene, why) -> None: called when a build starts
        self.pipes: list = []
        self.scenes: dict[str, tuple] = {}  # preset name -> (path, scene)
        self.builds = 0
        self.build_seconds: list[float] = []

    def pipeline_for(self, scene, prefer=None):
        """A prepared Pipeline that fits ``scene`` (``prefer`` first), else a new one."""
        for pipe in ([prefer] if prefer is not None else []) + self.pipes:
            if pipe is not None and pipe.compatible(scene):
                return pipe
        if self._before_build is not None:
            self._before_build(scene, self.why_new(scene, prefer))
        t0 = time.perf_counter()
        pipe = self._build(scene)
        pipe.warm_up()
        self.pipes.append(pipe)
        self.builds += 1
        self.build_seconds.append(time.perf_counter() - t0)
        return pipe

    def why_new(self, scene, pipe=None) -> str:
        """Why ``scene`` needs a Pipeline of its own: "new shape: ..." against ``pipe`` (or the
        first prepared one)."""
        pipe = pipe if pipe is not None else (self.pipes[0] if self.pipes else None)
        if pipe is None:
            return "the first pipeline"
        a, b = pipe.shape(), pipe.shape(scene)
        if a != b:
            return "new shape: " + ", ".join(f"{k}: {va!r} -> {vb!r}" for (k, va), (_, vb) in zip(a, b) if va != vb)
        from ..engine.simulation import count_fluid_particles

        return f"new shape: {count_fluid_particles(scene)} fluid particles > capacity {pipe.sim.capacity}"

    def add(self, path: Path, scene) -> None:
        self.scenes[Path(path).stem] = (Path(path), scene)
        self.pipeline_for(scene)

    def names(self) -> list[str]:
        return list(self.scenes)


class LiveLoop:
    def __init__(self, preset_path, arch="auto", fps=None, osc=None, preview=None, stream=None, size=None,
                 frames=None, seconds=None, stats_file=None, render_scale=None, show=None,
                 audio_in=None, audio_rate=48000, audio_channels=1, stop_event=None, oscquery=None,
                 profile=False, serve=True):
        """``serve`` False: prepare the show (every pipeline built and warmed up, in the order a show
        with these arguments builds them) and start nothing else: no outputs, no OSC, no sound in
        (``ferro-art warm``: fills Taichi's kernel cache ahead of the show, run_warm)."""
        self.preset_path = Path(preset_path)
        self.profile = bool(profile)  # per-stage times (ti.sync at every stage): --profile only
        self._clock_t0 = None  # the wall clock's start (monotonic): the first frame after a play or reset
        self.clock_time = 0.0  # what the last frame's time-driven parts were given (s, of self.clock)
        self._dt_limits = collections.Counter()  # the limit that set each step, over the stats window
        self.scene = load_preset(self.preset_path)
        self.arch = arch
        self.size = size
        render_cfg = self.scene.render or section_defaults("render")  # no [render]: the schema's
        self.render_scale = float(render_scale if render_scale is not None else render_cfg.live_scale)
        self.fps = float(fps or render_cfg.fps)
        self.max_frames = frames if frames is not None else (int(seconds * self.fps) if seconds else None)
        self.controls = Controls()
        self.stop_event = stop_event or threading.Event()
        self.stats_file = stats_file
        self.frame = 0
        self.state = "compiling"
        self._building_name = None
        # resets, switches, reloads: counts and worst ms per kind, and the last few (bounded: a show
        # of thousands of resets keeps flat memory)
        self.events = collections.deque(maxlen=32)
        self.event_counts = {"reset": 0, "switch": 0, "reload": 0}
        self.event_max_ms = {"reset": None, "switch": None, "reload": None}
        self.osc = None
        self._osc_arg = osc
        self.oscquery = None
        self._control_page = None  # (dispatch OscServer, handler, preset names) once /control is served
        # the playing preset's controls (issue 22.5): swapped with it at a switch or reload
        self.controls_info = {"version": 0, "preset": self.preset_path.stem, "magnets": len(self.scene.magnets)}
        self.audio_in = None
        self.audio = None
        self._audio_cache: dict = {}
        self.pipe = None
        self.health = None  # engine.health.HealthMonitor of the preset that plays (a show goes on: it only warns)
        self.outputs = None  # io.outputs.OutputProcess: the stream(s) and the preview, with their own clock
        self.preview = None  # the same object where there is a preview (its url, its control page)
        self.out_size = self._out_size(self.scene)
        self.stats: dict = self._stats_skeleton()
        if serve and (preview or stream):
            # first: /stats.json answers (state "compiling") while the show is prepared. In a process
            # of its own: a build holds this one's GIL for seconds (io/outputs.py), the outputs go on
            from ..io.outputs import OutputProcess

            self.outputs = OutputProcess(self.fps, *self.out_size, streams=[stream] if stream else [],
                                         preview=parse_hostport(preview) if preview else None)
            if preview:
                self.preview = self.outputs
                log.warning("preview on %s", self.preview.url)
        self._publish(quiet=True)
        if serve:
            self._start_osc()  # input that arrives while compiling is kept: its last values apply at frame 0
        if self.preview is not None:
            self._start_control_page(show)
        if oscquery is not None and self.osc is not None:
            from ..io.oscquery import OscQueryServer

            host, port = parse_hostport(oscquery)
            self.oscquery = OscQueryServer(self.osc.port, self.osc.ranges, host=host, port=port).start()
            self.oscquery.set_values(self._magnets(), self.controls.paused)
        if serve and audio_in is not None:
            from ..io.audio_in import LiveAudioInput

            self.audio_in = LiveAudioInput.from_scene(self.scene, audio_in, rate=audio_rate, channels=audio_channels,
                                                         fps=self.fps)
            self.audio_in.start()
        self.show = Show(self._new_pipeline, before_build=self._building)
        self.show_paths = show_presets(self.preset_path, show)
        self._prepare_show()
        self.watcher = PresetWatcher(self.preset_path)
        self.state = "running"
        self.stats.update(show=self.show.names(), events=self._events())
        self._publish(quiet=True)

    # ---- assembly --------------------------------------------------------------------
    def _out_size(self, scene):
        if self.size:
            return tuple(self.size)
        cfg = scene.render or section_defaults("render")
        return cfg.width, cfg.height

    def _new_pipeline(self, scene):
        cfg_w, cfg_h = self._out_size(scene)
        # internal render size may be lower and upscaled (render_scale < 1), even sizes for H.264
        iw = max(16, int(cfg_w * self.render_scale) // 2 * 2)
        ih = max(16, int(cfg_h * self.render_scale) // 2 * 2)
        pipe = Pipeline(scene, arch=self.arch, render=True, width=iw, height=ih, fps=self.fps)
        pipe.sim.profile = self.profile
        pipe.renderer.profile = self.profile
        pipe.step_hooks.append(self._count_step)
        return pipe

    def _count_step(self, sim):
        """After every step: which limit set its dt (a dict increment: no synchronisation)."""
        self._dt_limits[sim.stats.dt_limit_free] += 1  # what bounds the step; a frame's end only splits it evenly

    # ---- the clock of the time-driven parts ---------------------------------------------------
    @property
    def clock(self) -> str:
        """The playing preset's live.clock: "wall" or "simulation"."""
        return self.scene.live.clock

    def _restart_clock(self):
        """A play (start, switch, reload) or a reset: the wall clock starts again at the next frame
        (the simulation's clock is back at 0 with the pipeline's reset)."""
        self._clock_t0 = None

    def _clock_now(self, now: float) -> float:
        """The time of the time-driven parts (the track's envelope) at monotonic time ``now``."""
        if self.clock == "simulation":
            return float(self.pipe.sim.time)
        if self._clock_t0 is None:
            self._clock_t0 = now
        return now - self._clock_t0

    def _prepare_show(self):
        for k, path in enumerate(self.show_paths):
            if k > 0 and self.stop_event.is_set():
                break  # SIGINT/SIGTERM while preparing: stop with what is ready
            if k == 0:
                scene = self.scene
            else:
                try:
                    scene = load_preset(path)
                except PresetError as e:  # a broken preset in the folder is left out of the show, loudly
                    log.error("show: %s left out: %s", path.name, e)
                    continue
            if self._out_size(scene) != self.out_size:
                log.error("show: %s left out: its frame size %dx%d differs from the show's %dx%d (the "
                          "streams keep one size; pass --size)", path.name, *self._out_size(scene), *self.out_size)
                continue
            t0 = time.perf_counter()
            self.stats["preparing"] = path.name
            self._publish(quiet=True)
            builds = self.show.builds
            try:
                self._audio_driver(scene)  # the track decoded now, not at the switch
            except Exception as e:  # noqa: BLE001 - a preset whose track can not be had is left out
                log.error("show: %s left out: %s", path.name, e)
                if k == 0:
                    raise
                continue
            self.show.add(path, scene)
            log.warning("show: %s ready (%s, %.1f s)", path.name,
                        "built" if self.show.builds > builds else "shares a prepared pipeline", time.perf_counter() - t0)
        self.stats.pop("preparing", None)
        self._play(self.preset_path.stem, self.scene, reason=None)

    def _building(self, scene, why):
        """A build starts (the one case: a new shape): say so in the stats before it takes the
        loop's thread. The outputs (their own process) repeat the last frame meanwhile."""
        if self.state == "compiling":  # the show's first preparation: "preparing" says what
            return
        self.state = "building"
        self.stats["state"] = "building"
        self.stats["building"] = {"preset": self._building_name or getattr(scene, "name", "?"), "why": why}
        log.warning("building %s (%s): the outputs repeat the last frame meanwhile",
                    self.stats["building"]["preset"], why)
        self._publish(quiet=True)

    def _built(self):
        if self.stats.pop("building", None) is not None:
            self.state = "paused" if self.controls.paused else "running"
            self.stats.update(events=self._events())
            self._publish(quiet=True)

    def _play(self, name, scene, reason, path=None):
        """Make ``scene`` the one that plays, from t = 0, on a prepared pipeline (reset in place)."""
        t0 = time.perf_counter()
        audio = self._audio_driver(scene)  # first: if the track can not be had, nothing has changed
        self._building_name = name
        try:
            pipe = self.show.pipeline_for(scene, prefer=self.pipe)
        finally:
            self._built()
        pipe.reset(scene)
        self.pipe, self.scene = pipe, scene
        if self.health is None:
            from ..engine.health import HealthMonitor

            self.health = HealthMonitor(scene, n_particles=pipe.sim.n, on_warning=lambda w: log.warning("health: %s", w))
        else:
            self.health.reset(scene, n_particles=pipe.sim.n)
        if path is not None:  # a switch: from now on the new preset's file is the one hot-reloaded
            self.preset_path = Path(path)
            self.watcher = PresetWatcher(path)
        self.audio = audio
        self._restart_clock()  # the track (and the wall clock's spikes) from 0 with the new preset
        if self.audio_in is not None:
            self.audio_in.set_mapping_from_scene(scene)
        self._swap_controls(name, scene, reason)
        ms = (time.perf_counter() - t0) * 1e3
        if reason is not None:
            self._event(reason, name, ms)
            log.info("%s: %s in %.1f ms", reason, name, ms)

    def _swap_controls(self, name, scene, reason):
        """A switch brings its own controls (issue 22.5), at the frame boundary where ``scene``
        starts: the OSC server's magnet ranges (a normalised fader maps into the playing preset's
        range; a magnet it lacks is counted and ignored), OSCQuery's tree and the control page
        (re-rendered; an open one reloads when ``controls.version`` in /stats.json moves on).
        A switch also drops the magnet overrides (values mapped for the old preset): the new one
        plays its own keyframes until a control moves. A reload keeps them, less those of magnets
        the new version lacks; the first play (reason None) keeps what arrived while compiling."""
        n = len(scene.magnets)
        info = {"version": self.controls_info["version"] + 1, "preset": name, "magnets": n}
        self.controls_info = info
        self.stats["controls"] = dict(info)
        dispatch = self._control_page[0] if self._control_page is not None else None
        ranges = None
        if self.osc is not None or dispatch is not None:  # else nothing maps (and io.osc is not imported)
            from ..io.osc import ranges_from_scene

            ranges = ranges_from_scene(scene)
            for srv in {id(x): x for x in (self.osc, dispatch) if x is not None}.values():
                srv.set_ranges(ranges)  # first: what arrives from now on maps for the new preset
        if reason == "switch":  # then the old preset's values go
            self.controls.clear_magnet()
        elif reason == "reload":
            for i in [i for i in self.controls.snapshot() if i >= n]:
                self.controls.clear_magnet(i)
        if ranges is None:
            return
        # the new preset's magnets at t = 0 with the controls kept (the simulation gets them next frame)
        mags = self._magnets(magnet_states(scene.magnets, 0.0,
                                           resolve_overrides(scene.magnets, 0.0, self.controls.snapshot())))
        if self.oscquery is not None:
            self.oscquery.set_ranges(ranges, name)
            self.oscquery.set_values(mags, self.controls.paused)
        if self._control_page is not None:
            from ..io import control_page

            _, handle, names = self._control_page
            self.preview.set_control(control_page.page(ranges, self.show.names() or names, mags,
                                                       version=info["version"], preset=name), handle)
            if reason is not None:  # /stats.json's controls say so now: an open control page reloads
                self._publish(quiet=True)  # (the rest of the stats as of the last window, as before)

    def _audio_driver(self, scene):
        """The decoded track of ``scene``'s [inputs.audio] (None without one, or with --audio-in);
        decoded once per track and setting and kept for the show, so a switch does not decode."""
        if scene.inputs is None or scene.inputs.audio is None or self.audio_in is not None:
            return None
        key = scene.inputs.audio
        if key not in self._audio_cache:
            from ..io.audio import AudioDriver

            if len(self._audio_cache) >= 16:  # bounded: many reloads with new settings keep flat memory
                self._audio_cache.pop(next(iter(self._audio_cache)))
            self._audio_cache[key] = AudioDriver(scene.inputs.audio, self.fps)
        return self._audio_cache[key]

    def _start_osc(self):
        spec = self._osc_arg
        cfg = self.scene.inputs.osc if self.scene.inputs is not None else None
        if spec is None and cfg is None:
            return  # the scene asks for no OSC: no server, no thread, no socket
        from ..io.osc import OscServer, ranges_from_scene

        cfg = cfg or section_defaults("inputs.osc")  # --osc without [inputs.osc]: its status keys' defaults
        host, port = parse_hostport(spec) if spec else (cfg.host, cfg.port)
        self.osc = OscServer(self.controls, ranges_from_scene(self.scene), host=host, port=port,
                             status_host=cfg.status_host, status_port=cfg.status_port).start()
        log.warning("OSC on %s:%d", *self.osc.address)

    def _start_control_page(self, show):
        """/control on the preview server: its posts go through the OSC server's parser (the one
        running, or one without a socket where the scene has no OSC input)."""
        from ..io import control_page
        from ..io.osc import OscServer, ranges_from_scene

        dispatch = self.osc if self.osc is not None else OscServer(self.controls, ranges_from_scene(self.scene))

        def handle(address, args):
            if dispatch.handle_datagram(control_page.datagram(address, args)):
                return True, ""
            return False, dispatch.last_reject or "rejected"

        names = [Path(p).stem for p in show_presets(self.preset_path, show)]
        self._control_page = (dispatch, handle, names)  # rendered again at each switch (_swap_controls)
        self.preview.set_control(control_page.page(dispatch.ranges, names, self._magnets(),
                                                   version=self.controls_info["version"],
                                                   preset=self.preset_path.stem), handle)

    # ---- the loop ----------------------------------------------------------------------
    def _overrides(self, t):
        """The overrides for the simulation: the controls, and the track's envelope at ``t`` (the
        clock's time, :meth:`_clock_now`) or the live sound input's value now."""
        overrides = [self.controls.snapshot()]
        if self.audio_in is not None:
            overrides.append(dict([self.audio_in.override_now()]))
        elif self.audio is not None:
            i, ov = self.audio.override_at_time(t)
            overrides.append({i: ov})
        return resolve_overrides(self.scene.magnets, self.pipe.sim.time, *overrides)

    def _apply_requests(self):
        """Preset switch, reset and hot reload, at a frame boundary."""
        name = self.controls.consume_preset()
        if name:
            self._switch_preset(name)
        if self.controls.consume_reset():
            t0 = time.perf_counter()
            self.pipe.reset()
            self.health.reset()
            self._restart_clock()  # what the clock drives (the track, the spikes) starts over too
            self._event("reset", self.preset_path.stem, (time.perf_counter() - t0) * 1e3)
        scene = self.watcher.poll()
        if scene is not None:
            try:
                self._play(self.preset_path.stem, scene, "reload")
            except Exception as e:  # noqa: BLE001 - keep playing the last good scene
                log.error("preset reload failed at build: %s", e)

    def _switch_preset(self, name):
        """/ferro/preset NAME: a preset of the show, or from the main preset's folder, by name only
        (never an arbitrary path)."""
        safe = Path(name).name
        stem = safe[:-5] if safe.endswith(".toml") else safe
        if safe != name:  # a path component
            log.error("preset %r not found in %s", name, self.preset_path.parent)
            return
        if stem in self.show.scenes:
            path, scene = self.show.scenes[stem]
        else:
            path = self.show_paths[0].parent / (stem + ".toml")
            if not path.is_file():
                log.error("preset %r is not in the show (%s)", name, ", ".join(self.show.names()))
                return
            try:
                scene = load_preset(path)
            except PresetError as e:
                log.error("preset %r rejected: %s", name, e)
                return
            self.show.scenes[stem] = (path, scene)  # prepared now (a build, counted), reused later
        if self._out_size(scene) != self.out_size:
            log.error("preset %r has another frame size; the streams keep one size", name)
            return
        try:
            self._play(stem, scene, "switch", path=path)
        except Exception as e:  # noqa: BLE001 - a preset that can not play must not end the show
            log.error("preset %r could not play, keeping %s: %s", name, self.preset_path.stem, e)

    def _upscale(self, img):
        w, h = self.out_size
        if img.shape[1] == w and img.shape[0] == h:
            return img
        import cv2

        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)

    def _new_window(self) -> dict:
        self._dt_limits = collections.Counter()
        return {"frames": 0, "t0": time.monotonic(), "slow": 0, "steps": 0, "simulated": 0.0}

    def run(self) -> int:
        period = 1.0 / self.fps
        next_t = time.monotonic()
        window = self._new_window()
        lat = {"seq": self.controls.last_change()[0], "last_ms": None}
        stage_ms: dict = {}
        dropped = 0
        other_s = 0.5 * period  # running mean of a frame's non-simulation time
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
            self._apply_requests()
            seq_before, t_change = self.controls.last_change()
            pipe = self.pipe
            if self.profile:
                pipe.sim.timings, pipe.renderer.timings = {}, {}
            paused = self.controls.paused
            self.state = "paused" if paused else "running"

            def refresh(p, t_now=now):
                # input arrived during the steps: refresh the field the spikes see before rendering,
                # so the picture answers within this frame (input-to-frame latency)
                nonlocal seq_before, t_change
                if self.controls.last_change()[0] != seq_before and p.sim.magnetics is not None:
                    seq_before, t_change = self.controls.last_change()
                    p.sim.set_overrides(self._overrides(self._clock_now(time.monotonic())))
                    p.sim.magnetics.update_field(p.sim.magnet_states())

            # what this frame already spent (a reset, a switch, a reload) comes off the sim's share
            spent = time.perf_counter() - frame_t0
            budget = max(SIM_SHARE * period, (1.0 - FRAME_MARGIN) * period - other_s) - spent
            # the spikes grow by the frame period (wall clock) or by the simulated seconds of this
            # frame (simulation clock: None), the track's envelope is read at the clock's time
            self.clock_time = self._clock_now(now)
            img, info = pipe.frame(self._overrides(self.clock_time), 0.0 if paused else period,
                                   period if self.clock == "wall" else None, budget_s=budget, before_render=refresh)
            self.health.check(pipe.sim)  # once a frame: speed, energy, magnetization against the preset's bounds
            window["steps"] += info.steps
            window["slow"] += 0 if info.complete else 1
            window["simulated"] += info.simulated
            img = self._upscale(img)
            if self.outputs is not None:
                self.outputs.write(img)
            if self.oscquery is not None:  # VALUE as of this frame (a few magnets: cheap)
                self.oscquery.set_values(self._magnets(), paused)
            if seq_before != lat["seq"]:  # the first frame that reflects a control change
                lat["seq"] = seq_before
                lat["last_ms"] = (time.monotonic() - t_change) * 1e3
            if self.profile:  # per stage (synchronised): --profile
                for k, v in pipe.timings_ms().items():
                    stage_ms[k] = stage_ms.get(k, 0.0) + v
            frame_s = time.perf_counter() - frame_t0
            # always, without a sync: the whole frame, its simulation (steps, the field refresh) and
            # its render (which ends with the image's read-back, so its kernels are done)
            stage_ms["frame"] = stage_ms.get("frame", 0.0) + frame_s * 1e3
            stage_ms["sim"] = stage_ms.get("sim", 0.0) + info.sim_ms
            stage_ms["render"] = stage_ms.get("render", 0.0) + info.render_ms
            # the budget check runs after a step, so the sim overruns it by up to one step: that
            # overrun is left out of "other" (it is the sim's), the rest is what render & co. need
            other_s += 0.2 * (max(0.0, frame_s - info.sim_ms * 1e-3) - other_s)
            self.frame += 1
            window["frames"] += 1
            el = time.monotonic() - window["t0"]
            if el >= 1.0 or (self.max_frames is not None and self.frame >= self.max_frames):
                nfr = max(window["frames"], 1)
                self.stats = self._stats(window["frames"] / el, {k: v / nfr for k, v in stage_ms.items()},
                                         dropped, lat["last_ms"], window, el)
                self._publish()
                window = self._new_window()
                stage_ms = {}
        return 0

    def _magnets(self, states=None):
        if states is None:
            states = self.pipe.sim.magnet_states() if self.pipe is not None else magnet_states(self.scene.magnets, 0.0)
        return [
            {"position": [float(c) for c in m.position], "strength": float(m.strength), "on": bool(m.on),
             "type": m.type, "direction": [float(c) for c in m.direction]}
            for m in states
        ]

    def _stats_skeleton(self) -> dict:
        """Every key of the stats, valid before the first frame (state "compiling")."""
        from ..engine import backend

        return {
            "state": self.state,
            "arch": backend.current() or self.arch,  # the arch Taichi runs on, and its device
            "device": backend.device(),
            "frame": 0,
            "fps": 0.0,
            "target_fps": self.fps,
            "dropped": 0,
            "realtime": 0.0,
            "sim_time": 0.0,
            "sim_steps_per_frame": 0.0,
            "slow_motion_frames": 0,
            "paused": False,
            "latency_ms": None,
            "dt_ms": 0.0,
            "dt_limit": "",
            "dt_limits": {},
            "clock": self.scene.live.clock,
            "clock_time": 0.0,
            "clamped": 0,
            "health": None,
            "ms": {},
            "osc": self._osc_stats(),
            "magnets": self._magnets(),
            "magnetization": None if not self.scene.magnets else {
                "method": self.scene.magnetization.method, "iterations": 0, "converged": True,
                "unconverged_solves": 0, "reason": ""},
            "preset": str(self.preset_path),
            "show": [],
            "events": {"resets": 0, "switches": 0, "reloads": 0, "builds": 0, "last": None},
            "audio_in": None,
            "sinks": [],
            "controls": dict(self.controls_info),  # the playing preset's controls: version, preset, magnets
        }

    def _event(self, kind, name, ms):
        self.events.append({"kind": kind, "preset": name, "frame": self.frame, "ms": round(ms, 2)})
        self.event_counts[kind] += 1
        worst = self.event_max_ms[kind]
        self.event_max_ms[kind] = round(ms, 2) if worst is None else max(worst, round(ms, 2))

    def _events(self):
        c = self.event_counts
        return {"resets": c["reset"], "switches": c["switch"], "reloads": c["reload"], "max_ms": dict(self.event_max_ms),
                "builds": self.show.builds, "build_seconds": [round(b, 2) for b in self.show.build_seconds],
                "last": self.events[-1] if self.events else None}

    def _osc_stats(self):
        if self.osc is None:
            return {"received": 0, "accepted": 0, "rejected": 0, "kernel_drops": None}
        return self.osc.counters()

    def _stats(self, fps, stage_ms, dropped, latency_ms, window, elapsed):
        sinks = self.outputs.sink_stats() if self.outputs is not None else []
        sink_drops = sum(s["drops"] for s in sinks)
        mag = self.pipe.sim.magnetics
        st = self._stats_skeleton()
        st.update({
            "frame": self.frame,
            "fps": round(fps, 2),
            "dropped": int(dropped + sink_drops),
            # simulated seconds per wall second over the window: 1.0 is real time, less is slow motion
            "realtime": round(window["simulated"] / max(elapsed, 1e-9), 3),
            "sim_time": round(self.pipe.sim.time, 4),
            "sim_steps_per_frame": round(window["steps"] / max(window["frames"], 1), 2),
            "slow_motion_frames": window["slow"],
            "paused": self.controls.paused,
            "latency_ms": None if latency_ms is None else round(latency_ms, 1),
            "ms": {k: round(v, 2) for k, v in stage_ms.items()},
            "magnetization": None if mag is None else {
                "method": self.scene.magnetization.method,
                "iterations": self.pipe.sim.stats.magnetization_iterations,
                "converged": self.pipe.sim.stats.magnetization_converged,
                "unconverged_solves": mag.unconverged,
                "reason": mag.last_info.get("reason", ""),
            },
            "dt_ms": round(float(self.pipe.sim.stats.dt) * 1e3, 3),
            "dt_limit": self.pipe.sim.stats.dt_limit_free,
            # the limit that set each step of the window (max_dt, cfl, acceleration, frame, ...): counts
            "dt_limits": dict(self._dt_limits.most_common()),
            "clock": self.clock,
            "clock_time": round(self.clock_time, 4),
            "clamped": int(self.pipe.sim.stats.clamped),
            "health": self.health.stats(),
            "show": self.show.names(),
            "events": self._events(),
            "audio_in": None if self.audio_in is None else self.audio_in.stats(),
            "sinks": sinks,
        })
        return st

    def _publish(self, quiet=False):
        # numpy scalars (a float32 dt from a kernel's reduction) become plain numbers: the stats are
        # JSON for every reader, and a stats line must never stop the show
        self.stats = st = _plain(self.stats)
        st["state"] = self.state
        if not quiet:
            ms = st["ms"]
            print(
                f"live [{st['arch']}]: frame {st['frame']} {st['fps']:.1f} fps (target {st['target_fps']:g}) dropped {st['dropped']} "
                f"realtime {st['realtime']:.2f} "
                f"frame {ms.get('frame', 0):.0f} ms (sim {ms.get('sim', 0):.0f}, render {ms.get('render', 0):.0f}) "
                f"osc {st['osc'].get('received', 0)}/{st['osc'].get('rejected', 0)} rejected "
                f"latency {st['latency_ms']} ms",
                file=sys.stderr,
                flush=True,
            )
        if self.outputs is not None:
            self.outputs.set_stats(st)
        if self.osc is not None and not quiet:
            self.osc.send_status({"fps": st["fps"], "frame": st["frame"], "dropped": st["dropped"]})
        if self.stats_file:
            tmp = f"{self.stats_file}.tmp"
            with open(tmp, "w") as f:
                json.dump(st, f)
            os.replace(tmp, self.stats_file)

    def close(self):
        if self.oscquery is not None:
            self.oscquery.stop()
        if self.osc is not None:
            self.osc.stop()
        if self.audio_in is not None:
            self.audio_in.close()
        if self.outputs is not None:
            self.outputs.close()


def run_live(args) -> int:
    stop_event = threading.Event()

    def stop(signum, frame):
        stop_event.set()

    # installed before the show is prepared (that can take a while): a stop then ends it cleanly
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    loop = None
    try:
        loop = LiveLoop(args.preset, arch=args.arch, fps=args.fps, osc=args.osc, preview=args.preview,
                        stream=args.stream, size=args.size, frames=args.frames, seconds=args.seconds,
                        stats_file=args.stats_file, render_scale=args.render_scale,
                        show=getattr(args, "show", None), audio_in=getattr(args, "audio_in", None),
                        audio_rate=getattr(args, "audio_rate", 48000),
                        audio_channels=getattr(args, "audio_channels", 1), stop_event=stop_event,
                        oscquery=getattr(args, "oscquery", None), profile=getattr(args, "profile", False))
        return loop.run()
    finally:
        if loop is not None:
            loop.close()
        for s, h in old.items():
            signal.signal(s, h)


def run_warm(args) -> int:
    """``ferro-art warm PRESET``: prepare the show that ``live PRESET`` with the same --show, --size,
    --render-scale, --fps and --arch would prepare, then exit: Taichi's offline cache then holds
    every kernel it compiles, and the show starts from the cache.

    Why the same arguments: Taichi keys a cached kernel by the fields it touches, and those are
    numbered in the order a process allocates them, so a cache entry fits the process that builds
    the same pipelines in the same order (a show's first preset, then the others, by name)."""
    import taichi as ti

    t0 = time.perf_counter()
    loop = LiveLoop(args.preset, arch=args.arch, fps=args.fps, size=args.size, render_scale=args.render_scale,
                    show=getattr(args, "show", None), serve=False)
    try:
        cache = ti.lang.impl.current_cfg().offline_cache_file_path
        print(f"warm: {len(loop.show.names())} preset(s) of {loop.preset_path.name}'s show prepared "
              f"({loop.show.builds} pipeline(s) built) in {time.perf_counter() - t0:.1f} s; "
              f"kernel cache: {cache}", file=sys.stderr)
    finally:
        loop.close()
    return 0
