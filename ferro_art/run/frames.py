"""The one frame driver of the offline commands: frame k of a preset, over :meth:`Pipeline.frame`.

``render``, ``simulate --out``, ``simulate --cache`` (and so ``render --workers``, which simulates
into a cache first) only schedule: they build a Pipeline (with a renderer, without one, or with a
renderer that keeps the surface and the spike state but never ray marches), hand it to a
:class:`FrameDriver` and write what each frame gives them. The driver owns the rest:

* the input of frame k: the preset's keyframes (the simulation evaluates them at every step) and
  its track ([inputs.audio]: the feature up to k / fps, frame-exact, io/audio.AudioDriver), folded
  into the magnets' overrides by controls.resolve_overrides;
* the advance to frame k's time k / fps (frame 0: none), through Pipeline.frame, which steps with
  Simulation.step_toward (no sliver steps) and renders (or only updates the spikes) by 1 / fps;
* the health monitor: after every step (Pipeline.step_hooks) and once per frame, ``strict``
  stopping the run (HealthError) before the frame is handed on;
* a reset: the fluid, the spikes and the track back at frame 0 (the track from 0, so its
  envelope followers start from silence again, as at the start).

So every command gets the same particles for a preset, bit for bit: the frames of ``simulate
--out`` are the positions ``render`` drew (tests/test_frame_driver.py). ``live`` keeps its own
scheduling (a wall clock, a step budget, controls arriving between frames) and calls
Pipeline.frame itself.
"""
from __future__ import annotations


def scene_track(scene, fps: float):
    """The scene's track (io/audio.AudioDriver at ``fps``) or None without [inputs.audio]. Nothing of
    io/ is imported for a scene without one."""
    if scene.inputs is None or scene.inputs.audio is None:
        return None
    from ..io.audio import AudioDriver

    return AudioDriver(scene.inputs.audio, fps)


class FrameDriver:
    """Drives ``pipe`` frame by frame: frame k at t = k / fps.

    ``track``: the AudioDriver that plays (default: the pipeline scene's [inputs.audio], None
    without); ``health``: a HealthMonitor fed after every step and checked once per frame (None:
    none); ``strict``: a new warning raises HealthError (engine/health.py) at that step or frame.
    """

    _DEFAULT = object()

    def __init__(self, pipe, fps: float, track=_DEFAULT, health=None, strict: bool = False):
        self.pipe = pipe
        self.fps = float(fps)
        self.track = scene_track(pipe.scene, self.fps) if track is self._DEFAULT else track
        self.health = health
        self.strict = bool(strict)
        self.next_frame = 0  # the frame run() continues with
        if health is not None:
            pipe.step_hooks.append(lambda sim: self._stop_if_strict(health.observe_step(sim)))

    def _stop_if_strict(self, new) -> None:
        if new and self.strict:
            from ..engine.health import HealthError

            raise HealthError(f"{new[0]} (--strict)")

    # ---- one frame --------------------------------------------------------------------------
    def time_of(self, k: int) -> float:
        return k / self.fps

    def overrides(self, k: int) -> dict:
        """The magnets' overrides of frame k: its track's value (none without a track); the
        keyframes the simulation evaluates itself. ``position_z`` (target "height") keeps x and y
        of the keyframed position at the time the frame starts from."""
        if self.track is None:
            return {}
        from ..controls import resolve_overrides

        i, ov = self.track.override_at_frame(k)
        return resolve_overrides(self.pipe.scene.magnets, self.pipe.sim.time, {i: ov})

    def frame(self, k: int):
        """Frame k: its input set, the pipeline advanced to k / fps (frame 0: not at all), rendered
        (the spikes grown by 1 / fps) when the pipeline has a renderer, the health checked.
        Returns (image or None, FrameInfo)."""
        pipe = self.pipe
        seconds = (self.time_of(k) - pipe.sim.time) if k > 0 else 0.0
        img, info = pipe.frame(self.overrides(k), seconds, 1.0 / self.fps)
        if self.health is not None:
            self._stop_if_strict(self.health.check(pipe.sim))
        self.next_frame = k + 1
        return img, info

    def run(self, frames: int, consume=None, start: int | None = None) -> int:
        """Frames ``start`` (default: where the last run stopped, 0 after a reset) .. frames - 1,
        each handed to ``consume(k, img, info)`` once it is complete. Returns the last frame + 1."""
        k0 = self.next_frame if start is None else int(start)
        for k in range(k0, int(frames)):
            img, info = self.frame(k)
            if consume is not None:
                consume(k, img, info)
        return max(k0, int(frames))

    # ---- life cycle -----------------------------------------------------------------------------
    def reset(self, scene=None) -> None:
        """Back to frame 0: the pipeline reset (``scene``: go on with this one, same shape), the
        health monitor started over, and the track from 0 (that of ``scene`` when it has another)."""
        self.pipe.reset(scene)
        if scene is not None:
            new = scene.inputs.audio if scene.inputs is not None else None
            old = None if self.track is None else getattr(self.track, "cfg", None)
            if new != old:
                self.track = scene_track(scene, self.fps)
        if self.track is not None:
            self.track.restart()
        if self.health is not None:
            self.health.reset(scene, n_particles=self.pipe.sim.n if scene is not None else None)
        self.next_frame = 0
