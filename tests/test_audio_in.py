"""Live sound input (ferro_art/io/audio_in.py): the offline features computed incrementally, from
blocks, pipes (ffmpeg at real-time pace), a faked and a real PortAudio device, and the live CLI."""
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import types
import wave
from pathlib import Path

import numpy as np
import pytest

from ferro_art.io.audio import (
    AudioError,
    audio_features,
    decode_audio,
    ffmpeg_exe,
    follower,
    raw_features,
    reference_level,
    scale_feature,
)
from ferro_art.io.audio_in import RAW_FEATURES, AudioInputError, LiveAudioInput, StreamFeatures

ROOT = Path(__file__).resolve().parents[1]
RATE = 48000


def beats(total, period=0.5, on=0.15, freq=110.0, amp=0.7, rate=RATE, decay=None):
    """A tone burst at the start of every period: loud for ``on`` s, then silence."""
    t = np.arange(int(round(total * rate))) / rate
    ph = t % period
    env = np.where(ph < on, 1.0, 0.0) if decay is None else np.where(ph < on, np.exp(-ph / decay), 0.0)
    return (amp * env * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def music_like(seconds, rate=RATE, seed=0):
    """Kick-like decaying bursts, a hi-hat of noise that comes and goes, a quiet held tone."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    x = beats(seconds, period=0.5, on=0.12, freq=70.0, amp=0.6, rate=rate, decay=0.05).astype(np.float64)
    x += 0.06 * rng.standard_normal(len(t)) * (np.sin(2 * np.pi * 0.35 * t) > 0)
    x += 0.1 * np.sin(2 * np.pi * 660.0 * t) * (t > seconds / 3)
    return np.clip(x, -1, 1).astype(np.float32)


def write_wav(path, x, rate=RATE, channels=1):
    pcm = np.clip(np.round(np.asarray(x) * 32767), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())
    return pcm


def push_in_blocks(sf, x, sizes):
    frames, i, j = [], 0, 0
    while i < len(x):
        n = sizes[j % len(sizes)]
        frames += sf.push(x[i:i + n])
        i, j = i + n, j + 1
    return frames


# ---------------------------------------------------------------------------------------
# The features: incremental == offline
# ---------------------------------------------------------------------------------------
# Tolerance: the raw features agree to ~1e-13 (measured); what differs is float64 round-off
# only: offline takes a frame's RMS as a difference of running sums over the whole track
# (cancellation ~ 1e-16 * that sum), live sums the frame itself; the FFT is the same float32
# code on the same windows (rows batched differently). 1e-9 on the 0..1 values, and a relative
# 1e-9 (plus 1e-9 of the feature's peak, for near-silent frames) on the raw ones, is far above
# that round-off and far below anything audible or visible.
@pytest.mark.parametrize("rate,fps,sizes", [(48000, 30.0, [333]), (44100, 25.0, [333, 1, 4097, 50]),
                                            (22050, 59.94, [1000, 17])])
def test_incremental_features_match_offline(rate, fps, sizes):
    x = music_like(4.0, rate)
    kw = dict(attack=0.01, release=0.2, gain=1.3, threshold=0.05)
    off = audio_features(x, rate, fps, **kw)
    raw = raw_features(x, rate, fps)
    # the offline references (99th percentiles over the whole track) given as fixed levels
    sf = StreamFeatures(rate, fps, **kw, reference={k: reference_level(raw[k]) for k in RAW_FEATURES})
    frames = push_in_blocks(sf, x, sizes)
    assert [f.k for f in frames] == list(range(len(off["rms"])))  # one frame per offline frame, in order
    for name in RAW_FEATURES:
        got = np.array([f.raw[name] for f in frames])
        np.testing.assert_allclose(got, raw[name], rtol=1e-9, atol=1e-9 * raw[name].max(), err_msg=name)
    for name, want in off.items():
        got = np.array([f.values[name] for f in frames])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=name)
        assert want.max() > 0.5  # the comparison is not vacuous


def test_pcm_bytes_in_odd_chunks_match_offline_decode(tmp_path):
    """Stereo s16le bytes cut at odd places (mid-sample, mid-frame) == the same WAV decoded offline."""
    fps = 30.0
    left, right = music_like(3.0, seed=1), beats(3.0, freq=300.0, amp=0.4)
    inter = np.stack([left, right], axis=1).ravel()
    pcm = write_wav(tmp_path / "st.wav", inter, channels=2)
    samples, rate = decode_audio(tmp_path / "st.wav")
    off = audio_features(samples, rate, fps)
    raw = raw_features(samples, rate, fps)
    a = LiveAudioInput(None, fps, source="-", rate=RATE, channels=2, start=False,
                       reference={k: reference_level(raw[k]) for k in RAW_FEATURES})
    data = pcm.tobytes()
    frames, i, j, sizes = [], 0, 0, [333, 1, 2, 3, 4095]  # awkward byte counts, in turn
    while i < len(data):
        n = sizes[j % len(sizes)]
        frames += a.feed_pcm(data[i:i + n])
        i, j = i + n, j + 1
    assert a.samples == len(samples) and [f.k for f in frames] == list(range(1, len(off["envelope"])))
    got = np.array([0.0] + [f.values["envelope"] for f in frames])  # frame 0 was made at start
    np.testing.assert_allclose(got, off["envelope"], rtol=0, atol=1e-9)


def test_running_normalisation_is_the_offline_rule_over_the_past():
    rate, fps = 22050, 30.0
    x = music_like(5.0, rate, seed=2)
    raw = raw_features(x, rate, fps)
    K = len(raw["rms"])
    for window in (None, 1.5):
        sf = StreamFeatures(rate, fps, attack=0.0, release=0.1, norm_window=window, floor_db=None)
        frames = push_in_blocks(sf, x, [333])
        w = K if window is None else int(round(window * fps))
        for name in ("rms", "onset"):
            # frame k: the offline reference rule over frames max(0, k-w+1)..k, nothing later
            want = np.array([scale_feature(raw[name][k:k + 1], reference_level(raw[name][max(0, k - w + 1):k + 1]))[0]
                             for k in range(K)])
            want = want if name == "rms" else follower(want, fps, 0.0, 0.1)
            got = np.array([f.values[name] for f in frames])
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=f"{name} window={window}")


def test_floor_keeps_the_noise_before_the_music_low():
    rate, fps = 48000, 30.0
    rng = np.random.default_rng(3)
    noise = (10 ** (-70 / 20) * rng.standard_normal(2 * rate)).astype(np.float32)  # -70 dBFS hiss
    x = np.concatenate((noise, beats(1.0, amp=0.5) + noise[:rate]))
    floored = push_in_blocks(StreamFeatures(rate, fps, attack=0.0, release=0.05), x, [480])
    bare = push_in_blocks(StreamFeatures(rate, fps, attack=0.0, release=0.05, floor_db=None), x, [480])
    quiet = slice(5, 55)  # frames of hiss only
    # the floor is 40 dB under a full-scale sine (rms 0.0071); hiss 30 dB under that reads ~0.045
    assert max(f.values["rms"] for f in floored[quiet]) < 0.06
    assert min(f.values["rms"] for f in bare[quiet]) > 0.3  # without the floor, hiss reads loud
    assert max(f.values["rms"] for f in floored[60:]) > 0.9  # the music still reaches 1


# ---------------------------------------------------------------------------------------
# The [inputs.audio] mapping and the frame-loop side
# ---------------------------------------------------------------------------------------
def test_mapping_from_the_preset_record_without_the_file():
    from ferro_art.scene import load_preset
    from ferro_art.scene.load import Frozen

    fps = 30.0
    scene = load_preset(ROOT / "tests" / "data" / "audio_live.toml")
    a = LiveAudioInput(scene.inputs.audio, fps, start=False)  # the file is never read
    assert (a.magnet, a.feature, a.target, a.override_key) == (0, "envelope", "strength", "strength")
    assert a.override_now() == (0, {"strength": 0.05})  # before any sound: min
    a.feed(beats(0.4, period=1.0, on=0.5, amp=0.5))  # 0.4 s of tone
    i, ov = a.override_now()
    assert i == 0 and ov["strength"] == pytest.approx(0.05 + a.read().feature * 0.55) and ov["strength"] > 0.5
    h = LiveAudioInput(Frozen({"feature": "rms", "magnet": 2, "target": "height", "min": -0.05, "max": -0.01}),
                       fps, start=False, reference={k: 1.0 for k in RAW_FEATURES})
    h.feed(np.full(1600, 0.5, np.float32))  # one frame of constant 0.5: rms 0.5
    assert h.override_now() == (2, {"position_z": pytest.approx(-0.05 + 0.5 * 0.04)})
    d = LiveAudioInput(None, fps, start=False)  # no [inputs.audio]: the schema defaults
    assert (d.magnet, d.feature, d.target, d.mapping.lo, d.mapping.hi) == (0, "envelope", "strength", 0.0, 1.0)
    d.configure({"magnet": 1, "min": 2.0, "max": 3.0, "release": 0.5})  # hot reload
    assert d.override_now() == (1, {"strength": 2.0})
    with pytest.raises(AudioError, match="feature"):
        LiveAudioInput({"feature": "loudness"}, fps, start=False)
    for bad in (dict(rate=0), dict(rate=44100.0), dict(channels=0), dict(source="")):
        with pytest.raises(AudioInputError):
            LiveAudioInput(None, fps, start=False, **bad)


def test_reads_never_block_and_stalls_and_backlogs_are_counted():
    fps = 30.0
    r_fd, w_fd = os.pipe()
    reader, writer = os.fdopen(r_fd, "rb", buffering=0), os.fdopen(w_fd, "wb", buffering=0)
    pcm = np.round(beats(1.0) * 32767).astype("<i2").tobytes()
    writer.write(pcm[: RATE])  # 0.5 s already waiting when the reader starts: a backlog
    a = LiveAudioInput(None, fps, source=reader)
    try:
        t0 = time.perf_counter()
        for _ in range(1000):
            a.override_now()
        assert (time.perf_counter() - t0) / 1000 < 1e-3  # no lock, no I/O: microseconds
        deadline = time.monotonic() + 5
        while a.samples < RATE // 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert a.samples == RATE // 2 and a.stats()["overruns"] == 1
        assert a.stats()["backlog_ms_max"] >= 400
        writer.write(pcm[RATE: RATE + 960])  # a 10 ms block: the pace the stall is judged by
        time.sleep(0.3)  # then nothing: a stall (> 2 blocks + 2 frame periods + 20 ms)
        assert a.read().stale and a.stats()["underruns"] == 1
        assert a.read().stale and a.stats()["underruns"] == 1  # one stall, counted once
        writer.write(pcm[RATE + 960: RATE + 1920])
        deadline = time.monotonic() + 5
        while a.read().stale and time.monotonic() < deadline:  # the next block ends the stall
            time.sleep(0.005)
        assert not a.read().stale and a.stats()["underruns"] == 1
        writer.close()
        deadline = time.monotonic() + 5
        while not a.eof and time.monotonic() < deadline:
            time.sleep(0.01)
        r = a.read()
        st = a.stats()
        assert r.eof and st["eof"] and st["error"] is None and st["samples"] == RATE // 2 + 960
        assert r.value == 0.0  # after the end: silence (min), as outside the track offline
    finally:
        a.close()
        reader.close()


def test_regular_file_is_played_at_real_time_pace(tmp_path):
    p = tmp_path / "take.s16"
    p.write_bytes(np.round(beats(0.6) * 32767).astype("<i2").tobytes())
    with open(p, "rb") as f:
        t0 = time.monotonic()
        a = LiveAudioInput(None, 30.0, source=f)
        while not a.eof and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        took = time.monotonic() - t0
        a.close()
    assert a.samples == int(0.6 * RATE) and 0.5 < took < 3.0, took


def test_stdin_in_a_subprocess():
    code = ("import json, time\n"
            "from ferro_art.io.audio_in import LiveAudioInput\n"
            "a = LiveAudioInput(None, 30.0, '-', rate=16000, channels=2)\n"
            "t0 = time.monotonic()\n"
            "while not a.eof and time.monotonic() - t0 < 20: time.sleep(0.01)\n"
            "print(json.dumps(a.stats()))\n")
    pcm = (np.ones((16000, 2)) * [8000, -8000]).astype("<i2").tobytes()  # 1 s; the channels cancel
    r = subprocess.run([sys.executable, "-c", code], input=pcm, capture_output=True, timeout=60,
                       cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    st = json.loads(r.stdout)
    assert st["source"] == "stdin" and st["samples"] == 16000 and st["frames"] == 31 and st["eof"]
    assert st["error"] is None


# ---------------------------------------------------------------------------------------
# A real pipe: ffmpeg decoding a WAV at real-time pace
# ---------------------------------------------------------------------------------------
def test_piped_ffmpeg_beats_at_real_time(tmp_path):
    """The value is high on every beat and low between them, read at ~30 Hz while the PCM comes
    through a pipe at real-time pace; latency_ms stays small.

    Why < 100 ms: a value is made every 1/30 s of audio (<= 33 ms old when the next is made),
    ffmpeg writes 256-sample packets here (5.3 ms; -max_size 512, its WAV demuxer's default is
    4096 samples, 85 ms, a block latency this side can not remove), plus thread wake-ups on a
    busy 2-core machine. Measured here: median ~20 ms, max ~36 ms.
    """
    fps, period, on = 30.0, 0.5, 0.15
    write_wav(tmp_path / "beats.wav", beats(4.0, period=period, on=on))
    ff = subprocess.Popen([ffmpeg_exe(), "-v", "error", "-nostdin", "-re", "-max_size", "512",
                           "-i", str(tmp_path / "beats.wav"), "-f", "s16le", "-ac", "1", "-ar", "48000", "-"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    a = LiveAudioInput({"feature": "envelope", "attack": 0.005, "release": 0.04}, fps, source=ff.stdout)
    rows = []
    try:
        t0 = time.monotonic()
        while not a.eof and time.monotonic() - t0 < 30:
            r = a.read()
            if r.latency_ms is not None:
                rows.append((r.t_stream, r.value, r.latency_ms))
            time.sleep(1 / fps)
    finally:
        a.close()
        ff.wait(timeout=30)
    assert ff.returncode == 0, ff.stderr.read().decode()[-1000:]
    st = a.stats()
    assert st["samples"] == 4 * RATE and st["eof"] and st["error"] is None
    t, v, lat = (np.array(c) for c in zip(*rows))
    ph = t % period
    on_beat, between = (ph > 0.04) & (ph <= on), ph > on + 0.2  # settled: 8 attack / 5 release times in
    assert on_beat.sum() >= 10 and between.sum() >= 10, (on_beat.sum(), between.sum())
    assert v[on_beat].min() > 0.8 and v[between].max() < 0.1, (v[on_beat].min(), v[between].max())
    # every beat seen but the first: ffmpeg -re bursts its first 0.5 s before pacing
    assert {int(x // period) for x in t[on_beat]} >= set(range(1, 8))
    assert np.all(np.isfinite(lat)) and np.all(lat >= 0) and lat.max() < 100, np.percentile(lat, [50, 95, 100])
    assert st["latency_ms_max"] < 100


# ---------------------------------------------------------------------------------------
# PortAudio devices: a fake sounddevice (always), a real one (when there is one)
# ---------------------------------------------------------------------------------------
def test_missing_sounddevice_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "sounddevice", None)  # import sounddevice -> ImportError
    with pytest.raises(AudioInputError, match=r"pip install ferro-art\[audio-in\]"):
        LiveAudioInput(None, 30.0, source="USB Audio")


def fake_sounddevice(blocks, channels, rate, block, adc_delay=0.004):
    """A sounddevice stand-in: one input device whose stream calls back with ``blocks``."""

    class PortAudioError(Exception):
        pass

    class Stream:
        def __init__(self, device, channels, samplerate, dtype, blocksize, latency, callback, finished_callback):
            assert dtype == "float32" and blocksize == block and samplerate == rate
            self.cb, self.fin, self.stop = callback, finished_callback, threading.Event()
            self.th = threading.Thread(target=self.run, daemon=True)

        def run(self):
            for i, b in enumerate(blocks):
                if self.stop.wait(block / rate):
                    return
                cur = time.monotonic() + 1000.0  # PortAudio's clock has another origin
                ti = types.SimpleNamespace(currentTime=cur, inputBufferAdcTime=cur - block / rate - adc_delay)
                st = types.SimpleNamespace(input_overflow=(i == 3), input_underflow=False)
                self.cb(b, block, ti, st)
            self.fin()

        def start(self):
            self.th.start()

        def abort(self):
            self.stop.set()

        def close(self):
            self.th.join(1)

    def query_devices(device=None, kind=None):
        dev = {"name": "Fake Mic", "max_input_channels": 2}
        if device is None:
            return [dev]
        if device not in (0, "Fake Mic", "Fake"):
            raise ValueError(f"No input device matching {device!r}")
        return dev

    def check_input_settings(device, channels, samplerate, dtype):
        if channels > 2:
            raise PortAudioError("Invalid number of channels")

    return types.SimpleNamespace(PortAudioError=PortAudioError, InputStream=Stream, query_devices=query_devices,
                                 check_input_settings=check_input_settings)


def test_device_path_with_a_fake_portaudio(monkeypatch):
    rate, fps, block, ch = RATE, 30.0, 256, 2
    left = music_like(1.0, rate)
    x = np.stack([left, 0.5 * left], axis=1).astype(np.float32)
    blocks = [x[i:i + block] for i in range(0, len(x) - block + 1, block)]
    monkeypatch.setitem(sys.modules, "sounddevice", fake_sounddevice(blocks, ch, rate, block))
    with pytest.raises(AudioInputError, match="Fake Mic"):  # the message lists the inputs there are
        LiveAudioInput(None, fps, source="Nope", channels=ch)
    with pytest.raises(AudioInputError, match="channels"):
        LiveAudioInput(None, fps, source="0", channels=3)
    mono = np.concatenate(blocks).mean(axis=1, dtype=np.float32)
    raw = raw_features(mono, rate, fps)
    a = LiveAudioInput(None, fps, source="Fake", channels=ch, block=block,
                       reference={k: reference_level(raw[k]) for k in RAW_FEATURES})
    lats = []
    try:
        t0 = time.monotonic()
        while not a.eof and time.monotonic() - t0 < 10:
            r = a.read()
            if r.latency_ms is not None:
                lats.append(r.latency_ms)
            time.sleep(1 / fps)
    finally:
        a.close()
    last = a.read()
    st = a.stats()
    assert st["source"] == "device:Fake Mic" and st["clock"] == "adc" and st["eof"] and st["error"] is None
    assert st["samples"] == len(mono) and st["blocks"] == len(blocks) and st["overruns"] == 1
    want = audio_features(mono, rate, fps)["envelope"]
    assert last.k == len(want) - 1 and last.features["envelope"] == pytest.approx(want[-1], abs=1e-9)
    # the ADC clock puts capture 4 ms before the callback: each read is at least that old
    assert lats and min(lats) >= 4.0 and max(lats) < 100


def _real_input_device():
    try:
        import sounddevice as sd
    except ImportError:
        return None, "sounddevice is not installed (pip install ferro-art[audio-in])"
    except OSError as e:
        return None, f"sounddevice is installed but PortAudio is not: {e}"
    try:
        i = sd.default.device[0]
        if i is None or i < 0:
            ins = [k for k, d in enumerate(sd.query_devices()) if d["max_input_channels"] > 0]
            if not ins:
                return None, "PortAudio lists no input device on this machine"
            i = ins[0]
        return i, ""
    except Exception as e:  # noqa: BLE001
        return None, f"PortAudio has no usable input device: {e}"


def test_real_sound_device_opens_briefly():
    dev, why = _real_input_device()
    if dev is None:
        pytest.skip(why)
    a = LiveAudioInput(None, 30.0, source=str(dev))
    try:
        t0 = time.monotonic()
        while a.read().k < 3 and time.monotonic() - t0 < 3:  # three frames of audio (0.1 s)
            time.sleep(0.05)
        r = a.read()
    finally:
        a.close()
    st = a.stats()
    assert r.k >= 3 and st["blocks"] >= 3 and st["samples"] > 0 and st["error"] is None, st
    assert r.latency_ms is not None and math.isfinite(r.latency_ms)


# ---------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------
def test_live_flags_parse():
    from ferro_art.cli import build_parser

    p = build_parser()
    a = p.parse_args(["live", "x.toml", "--audio-in", "-", "--audio-rate", "44100", "--audio-channels", "2"])
    assert (a.audio_in, a.audio_rate, a.audio_channels) == ("-", 44100, 2)
    d = p.parse_args(["live", "x.toml"])
    assert (d.audio_in, d.audio_rate, d.audio_channels) == (None, 48000, 1)
    assert p.parse_args(["live", "x.toml", "--audio-in", "3"]).audio_in == "3"


def test_live_process_follows_piped_beats(tmp_path):
    """End to end: `ferro-art live ... --audio-in -` with ffmpeg's real-time PCM on stdin; the
    stats file's magnets[0].strength (and its audio_in block) follows the beats."""
    period, on, total = 3.5, 1.5, 21.0  # long beats: the stats file is written once a second
    lo, hi = 0.05, 0.6  # tests/data/audio_live.toml [inputs.audio] min, max
    write_wav(tmp_path / "beats.wav", beats(total, period=period, on=on))
    stats = tmp_path / "stats.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
    live = subprocess.Popen([sys.executable, "-m", "ferro_art.cli", "live", str(ROOT / "tests" / "data" / "audio_live.toml"),
                             "--audio-in", "-", "--seconds", "600", "--stats-file", str(stats),
                             "--size", "128x72", "--arch", "cpu",
                             "--show", str(ROOT / "tests" / "data" / "audio_live.toml")],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT, env=env)
    ff = None
    seen = {}
    try:
        def read_stats():
            try:
                return json.loads(stats.read_text())
            except (OSError, ValueError):  # not there yet
                return {}

        t0 = time.monotonic()
        while read_stats().get("frame", 0) < 1:  # the first frame's stats (Taichi compiles first)
            assert live.poll() is None, live.stderr.read().decode()[-3000:]
            assert time.monotonic() - t0 < 240, "no stats of a first frame"
            time.sleep(0.2)
        ff = subprocess.Popen([ffmpeg_exe(), "-v", "error", "-nostdin", "-re", "-max_size", "512",
                               "-i", str(tmp_path / "beats.wav"), "-f", "s16le", "-ac", "1", "-ar", "48000", "-"],
                              stdout=live.stdin)
        live.stdin.close()  # ffmpeg holds the pipe now; its exit is the end of stream
        t1 = time.monotonic()
        while time.monotonic() - t1 < total + 15:
            assert live.poll() is None, live.stderr.read().decode()[-3000:]
            st = read_stats()
            if not st:
                continue
            au = st.get("audio_in")
            assert au is not None, "the stats need an audio_in block (LiveAudioInput.stats())"
            seen[st["frame"]] = (au["t_stream"], au["value"], st["magnets"][0]["strength"], au["latency_ms"])
            if au["eof"]:
                break
            time.sleep(0.1)
    finally:
        if ff is not None:
            ff.kill()
            ff.wait()
        live.send_signal(signal.SIGTERM)
        try:
            live.wait(timeout=60)
        except subprocess.TimeoutExpired:
            live.kill()
    assert live.returncode == 0, live.stderr.read().decode()[-3000:]
    rows = [r for r in seen.values() if r[0] is not None and r[1] is not None and 0 < r[0] < total]
    assert len(rows) >= 10, rows
    for t, value, strength, _ in rows:
        assert strength == pytest.approx(value, abs=1e-9) and lo - 1e-9 <= strength <= hi + 1e-9
    ph = [(t % period, s) for t, _, s, _ in rows]
    print("phase, strength, latency_ms:", [(round(p, 2), round(s, 3), r[3]) for (p, s), r in zip(ph, rows)])
    high = [s for p, s in ph if 0.2 <= p <= on]
    low = [s for p, s in ph if p >= on + 0.8]  # release 0.15 s: under 1 % of the swing after 0.8 s
    assert len(high) >= 2 and len(low) >= 2, ph
    assert min(high) > lo + 0.9 * (hi - lo) and max(low) < lo + 0.1 * (hi - lo), ph
    lats = [r[3] for r in rows if r[3] is not None]
    assert lats and all(math.isfinite(x) and x >= 0 for x in lats)
