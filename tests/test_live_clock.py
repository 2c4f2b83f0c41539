"""live.clock: what the live loop's time-driven parts follow when the CPU can not keep up.

In-process, on presets/test_small.toml with its steps slowed down (a sleep in every step), so
that a frame advances far less simulated time than its wall time. The track's envelope is a
stand-in that records the time it is asked for, and the render records the dt the spikes grow by:

* "wall" (the default): the envelope is read at the wall time since the preset started playing,
  the spikes grow by the frame period; both far ahead of the simulation;
* "simulation": the envelope is read at the simulation's time and the spikes grow by the
  simulated seconds of each frame, so both stay with the fluid;
* /ferro/reset starts the chosen clock over (the track from 0), in both modes.

Also: without --profile the stats have the frame's, the simulation's and the render's ms, no
per-stage keys (those need a sync per stage), and dt_limits counts the limit of every step.
"""
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FPS = 20.0
STEP_SLEEP = 0.04  # s per step: a frame's budget (>= 15 % of 50 ms) fits one step of <= 2 ms simulated


class RecordingTrack:
    """Stands in for io.audio.AudioDriver: records (clock time asked, sim time, monotonic)."""

    def __init__(self, loop):
        self.loop = loop
        self.calls = []

    def override_at_time(self, t):
        self.calls.append((t, self.loop.pipe.sim.time, time.monotonic()))
        return 0, {"strength": 0.0}  # magnet 0: the small scene has none, magnet_states ignores it


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    from ferro_art.run.live import LiveLoop

    d = tmp_path_factory.mktemp("clock")
    text = (ROOT / "presets" / "test_small.toml").read_text()
    (d / "wall.toml").write_text(text)  # live.clock absent: "wall"
    (d / "sim.toml").write_text(text + '\n[live]\nclock = "simulation"\n')
    lp = LiveLoop(d / "wall.toml", arch="cpu", fps=FPS, size=(64, 48), frames=0, show=[d / "sim.toml"])
    assert lp.show.builds == 1  # one shape: the two presets share one pipeline
    pipe = lp.pipe
    step = pipe.sim.step

    def slow_step(max_dt=None):
        time.sleep(STEP_SLEEP)
        return step(max_dt=max_dt)

    pipe.sim.step = slow_step
    lp.renders = []  # (dt the spikes grew by, sim time at the render)
    render = pipe.render

    def recording_render(dt):
        lp.renders.append((dt, pipe.sim.time))
        return render(dt)

    pipe.render = recording_render
    lp.track = RecordingTrack(lp)
    lp._audio_driver = lambda scene: lp.track  # every preset plays the recording "track"
    lp.audio = lp.track
    try:
        yield lp
    finally:
        lp.close()


def frames(lp, n):
    """Run n more frames; the track's calls and the renders of those frames."""
    c0, r0 = len(lp.track.calls), len(lp.renders)
    lp.max_frames = lp.frame + n
    lp.run()
    return lp.track.calls[c0:], lp.renders[r0:]


def test_wall_clock_runs_ahead_of_a_slow_simulation_and_restarts_on_reset(loop):
    assert loop.clock == "wall"
    calls, renders = frames(loop, 8)
    assert len(calls) == 8 and len(renders) == 8
    t = [c[0] for c in calls]
    mono = [c[2] for c in calls]
    assert t[0] == 0.0  # the clock starts at the first frame the preset plays
    for ti, mi in zip(t, mono):  # the wall time since that frame (what today's show did)
        assert abs(ti - (mi - mono[0])) < 0.05, (t, mono)
    assert t[-1] > 7 * STEP_SLEEP
    sim_time = loop.pipe.sim.time
    assert sim_time < 0.25 * t[-1], "the simulation was meant to fall behind the wall clock"
    assert all(dt == pytest.approx(1.0 / FPS) for dt, _ in renders)  # the spikes grow by the frame period

    loop.controls.request_reset()
    calls, _ = frames(loop, 3)
    assert calls[0][0] == 0.0 and calls[0][1] == 0.0  # the reset restarted the track with the fluid
    assert calls[-1][0] > 0.0

    st = loop.stats
    assert st["clock"] == "wall"
    assert {"frame", "sim", "render"} <= set(st["ms"]), st["ms"]
    assert not [k for k in st["ms"] if "." in k], "per-stage ms (a sync per stage) without --profile"
    assert not loop.pipe.sim.profile and not loop.pipe.renderer.profile
    lim = st["dt_limits"]
    assert lim and sum(lim.values()) >= 3 and set(lim) <= {"max_dt", "cfl", "acceleration", "viscosity", "capillary",
                                                          "sound", "frame"}, lim


def test_simulation_clock_follows_the_simulation_and_restarts_on_reset(loop):
    loop.controls.request_preset("sim")
    calls, renders = frames(loop, 8)
    assert loop.clock == "simulation" and loop.preset_path.name == "sim.toml"
    assert len(calls) == 8 and len(renders) == 8
    for t, sim_t, _ in calls:
        assert t == sim_t  # the track is read at the simulation's time, not the wall's
    wall = calls[-1][2] - calls[0][2]
    assert calls[-1][0] < 0.25 * wall, "the simulation was meant to fall behind the wall clock"
    # the spikes grew by exactly the simulated time: their time is the fluid's
    assert sum(dt for dt, _ in renders) == pytest.approx(renders[-1][1], abs=1e-9)
    assert all(dt < 0.5 / FPS for dt, _ in renders)

    loop.controls.request_reset()
    calls, renders = frames(loop, 3)
    assert calls[0][0] == 0.0
    assert sum(dt for dt, _ in renders) == pytest.approx(renders[-1][1], abs=1e-9)  # from 0 again
    assert loop.stats["clock"] == "simulation"
    assert loop.stats["clock_time"] == pytest.approx(calls[-1][0], abs=1e-4)

    # a pause holds the simulation's clock: no time passes for the spikes either
    loop.controls.set_paused(True)
    try:
        calls, renders = frames(loop, 2)
    finally:
        loop.controls.set_paused(False)
    assert all(dt == 0.0 for dt, _ in renders) and calls[0][0] == calls[-1][0]


def test_live_profile_flag_reaches_the_loop():
    from ferro_art.cli import build_parser

    p = build_parser()
    assert p.parse_args(["live", "x.toml", "--profile"]).profile is True
    assert p.parse_args(["live", "x.toml"]).profile is False


def test_live_clock_is_validated():
    from ferro_art import PresetError, load_preset

    import tomllib

    text = (ROOT / "presets" / "test_small.toml").read_text()
    assert load_preset(ROOT / "presets" / "test_small.toml").live.clock == "wall"
    d = tomllib.loads(text)
    d["live"] = {"clock": "simulation"}
    assert load_preset(d).live.clock == "simulation"
    d["live"] = {"clock": "audio"}
    with pytest.raises(PresetError) as e:
        load_preset(d)
    assert e.value.key_path == "live.clock" and "'simulation'" in str(e.value)
