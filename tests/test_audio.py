"""Audio decoding and per-frame features on generated tone bursts (WAV written here, FLAC by ffmpeg)."""
import math
import subprocess
import wave

import numpy as np
import pytest

from ferro_art.io.audio import (
    AudioDriver,
    AudioError,
    audio_features,
    decode_audio,
    ffmpeg_exe,
    follower,
    frame_sample_index,
    raw_features,
)

RATE = 22050


def tone(freq, seconds, amp=0.5, rate=RATE):
    t = np.arange(int(round(seconds * rate))) / rate
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def bursts(spans, total, freq=440.0, amp=0.5, rate=RATE, fade=0.0):
    """Silence with tone bursts over the (start, end) spans, in seconds; ``fade``: a linear
    fade-out that long at each end (a hard cut is a click, i.e. a genuine broadband onset)."""
    x = np.zeros(int(total * rate), np.float32)
    for a, b in spans:
        i, j = int(round(a * rate)), int(round(b * rate))
        x[i:j] = tone(freq, (j - i) / rate, amp, rate)[: j - i]
        n = int(fade * rate)
        if n:
            x[j - n : j] *= np.linspace(1.0, 0.0, n, dtype=np.float32)
    return x


def write_wav(path, x, rate=RATE, channels=1):
    pcm = np.clip(np.round(np.asarray(x) * 32767), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())


def ffmpeg_convert(src, dst, *args):
    subprocess.run([ffmpeg_exe(), "-v", "error", "-y", "-i", str(src), *args, str(dst)], check=True, timeout=60)


def crossing_time(t, y, level, start, falling=False):
    """First time after ``start`` where y crosses ``level``, linear between frames."""
    idx = np.nonzero(t >= start)[0]
    for k in idx[1:]:
        a, b = y[k - 1], y[k]
        if (a < level <= b) if not falling else (a > level >= b):
            return t[k - 1] + (level - a) / (b - a) * (t[k] - t[k - 1])
    raise AssertionError("no crossing")


def test_follower_is_the_sampled_exponential():
    fps, att, rel = 50.0, 0.1, 0.3
    x = np.r_[np.zeros(5), np.ones(60), np.zeros(80)]
    y = follower(x, fps, att, rel)
    n = np.arange(1, 61)
    # closed form of a one-pole step response, exact up to round-off
    np.testing.assert_allclose(y[5:65], 1 - np.exp(-n / fps / att), atol=1e-12)
    np.testing.assert_allclose(y[65:], y[64] * np.exp(-np.arange(1, 81) / fps / rel), atol=1e-12)
    assert np.all(follower(x, fps, 0.0, 0.0) == x)  # zero times: no smoothing


@pytest.mark.parametrize("fps,attack,release", [(50.0, 0.1, 0.3), (30.0, 0.25, 0.6)])
def test_envelope_attack_and_release_times_match(tmp_path, fps, attack, release):
    t_on, t_off = 0.513, 2.237  # not on frame boundaries on purpose
    x = bursts([(t_on, t_off)], 4.5)
    p = tmp_path / "burst.wav"
    write_wav(p, x)
    s, rate = decode_audio(p)
    assert rate == RATE and len(s) == len(x)
    env = audio_features(s, rate, fps, attack=attack, release=release)["envelope"]
    t = np.arange(len(env)) / fps
    plateau = env[int(t_off * fps)]  # ~7 attack constants in: settled
    assert plateau == pytest.approx(1.0, abs=0.02)
    t_a = crossing_time(t, env, (1 - 1 / math.e) * plateau, t_on)
    t_r = crossing_time(t, env, plateau / math.e, t_off, falling=True)
    # Tolerance one frame: a burst edge inside a frame feeds that frame a partial level.
    assert abs((t_a - t_on) - attack) < 1 / fps, (t_a - t_on, attack)
    assert abs((t_r - t_off) - release) < 1 / fps, (t_r - t_off, release)
    assert env[0] == 0.0 and np.all((env >= 0) & (env <= 1))


def test_rms_bands_and_onsets_on_known_signals():
    fps = 25.0
    # rms of a sine of amplitude A over whole frames is A / sqrt(2); the window of 882 samples is
    # not a whole number of periods, which bounds the ripple by 1 / (2 omega L) < 0.5 %.
    raw = raw_features(tone(440.0, 2.0, amp=0.6), RATE, fps)
    np.testing.assert_allclose(raw["rms"][1:-1], 0.6 / math.sqrt(2), rtol=5e-3)
    for freq, band in ((100.0, "low"), (1000.0, "mid"), (5000.0, "high")):
        r = raw_features(tone(freq, 1.0), RATE, fps)
        k = slice(5, 20)  # frames whose FFT window is all tone
        others = [b for b in ("low", "mid", "high") if b != band]
        for o in others:
            assert r[band][k].min() > 30 * r[o][k].max(), (freq, band, o)
    # onsets: the accent peaks at each burst start (within 2 frames) and not in between
    starts = [0.5, 1.3, 2.1]
    x = bursts([(a, a + 0.4) for a in starts], 3.0, freq=880.0, fade=0.03)
    f = audio_features(x, RATE, fps, attack=0.0, release=0.05)
    peaks = [k for k in range(1, len(f["onset"]) - 1) if f["onset"][k] > 0.5 and f["onset"][k] >= f["onset"][k - 1]
             and f["onset"][k] >= f["onset"][k + 1]]
    assert len(peaks) == len(starts)
    for k, a in zip(peaks, starts):
        assert 0 <= k / fps - a <= 2 / fps
    mid_burst = [int((a + 0.25) * fps) for a in starts]
    assert max(f["onset"][k] for k in mid_burst) < 0.1


def test_features_are_causal_and_frame_exact():
    fps = 30.0
    x = bursts([(0.2, 0.9)], 2.0)
    y = x.copy()
    k = 30
    n_k = frame_sample_index(k + 1, RATE, fps)[k]
    y[n_k:] = np.random.default_rng(1).uniform(-1, 1, len(y) - n_k)  # change only the future
    a, b = raw_features(x, RATE, fps), raw_features(y, RATE, fps)
    for name in a:
        np.testing.assert_array_equal(a[name][: k + 1], b[name][: k + 1])
        assert not np.array_equal(a[name][k + 1 :], b[name][k + 1 :])


def test_gain_threshold_and_range():
    x = bursts([(0.2, 0.6)], 1.0, amp=0.2) + bursts([(0.6, 1.0)], 1.0, amp=0.8)
    f = audio_features(x, RATE, 20.0, gain=1.0, threshold=0.0)["rms"]
    g = audio_features(x, RATE, 20.0, gain=2.0, threshold=0.4)["rms"]
    # the quiet part is 1/4 of the loud one (p99 = the loud rms); gain 2 -> 1/2; threshold 0.4 keeps it
    assert np.median(f[6:11]) == pytest.approx(0.25, rel=0.02)
    assert np.median(g[6:11]) == pytest.approx(0.5, rel=0.02)
    assert np.all(g[14:19] == 1.0)  # clipped
    h = audio_features(x, RATE, 20.0, gain=1.0, threshold=0.3)["rms"]
    assert np.all(h[6:11] == 0.0) and np.all(h[14:19] > 0.9)


def test_flac_and_float_wav_decode_via_ffmpeg(tmp_path):
    x = bursts([(0.1, 0.5)], 0.8)
    wav = tmp_path / "a.wav"
    write_wav(wav, x)
    ref, _ = decode_audio(wav)
    flac = tmp_path / "a.flac"
    ffmpeg_convert(wav, flac)
    s, rate = decode_audio(flac)
    assert rate == RATE and len(s) == len(ref)
    np.testing.assert_allclose(s, ref, atol=1.5 / 32768)  # FLAC is lossless; f32 output of s16 input
    fwav = tmp_path / "f.wav"  # float WAV: the wave module refuses it, ffmpeg takes over
    ffmpeg_convert(wav, fwav, "-c:a", "pcm_f32le", "-ac", "2")
    s2, rate2 = decode_audio(fwav)
    assert rate2 == RATE and len(s2) == len(ref)
    np.testing.assert_allclose(s2, ref, atol=1.5 / 32768)


def test_stereo_wav_is_averaged(tmp_path):
    left = tone(440.0, 0.2, amp=0.5)
    st = np.stack([left, np.zeros_like(left)], axis=1).ravel()
    p = tmp_path / "st.wav"
    write_wav(p, st, channels=2)
    s, _ = decode_audio(p)
    np.testing.assert_allclose(s, left / 2, atol=1.0 / 32768)


def test_bad_files_raise_errors_naming_the_file(tmp_path):
    with pytest.raises(AudioError, match="nope.wav"):
        decode_audio(tmp_path / "nope.wav")
    junk = tmp_path / "junk.mp3"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(AudioError, match="junk.mp3"):
        decode_audio(junk)
    badwav = tmp_path / "bad.wav"
    badwav.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunkjunk")
    with pytest.raises(AudioError, match="bad.wav"):
        decode_audio(badwav)


def test_driver_strength_and_height(tmp_path):
    from ferro_art.scene.load import Frozen

    fps = 25.0
    x = bursts([(0.4, 1.2)], 2.0)
    p = tmp_path / "d.wav"
    write_wav(p, x)
    feats = audio_features(decode_audio(p)[0], RATE, fps, attack=0.05, release=0.2, gain=1.5, threshold=0.1)
    d = AudioDriver({"file": str(p), "feature": "envelope", "gain": 1.5, "threshold": 0.1, "attack": 0.05,
                     "release": 0.2, "magnet": 1, "target": "height", "min": -0.05, "max": -0.01}, fps)
    assert d.n_frames == len(feats["envelope"]) == 51
    for k in (0, 12, 20, 35):
        v = -0.05 + feats["envelope"][k] * 0.04
        assert d.value_at_frame(k) == pytest.approx(v)
        assert d.override_at_frame(k) == (1, {"position_z": pytest.approx(v)})
        assert d.value_at_time(k / fps) == pytest.approx(v)
    mid = d.value_at_time(20.5 / fps)
    assert mid == pytest.approx((d.value_at_frame(20) + d.value_at_frame(21)) / 2)
    assert d.value_at_frame(10_000) == -0.05 and d.value_at_time(-1.0) == -0.05  # outside: silence
    # a loaded-preset record works as the config; absent keys take the schema defaults
    s = AudioDriver(Frozen({"file": str(p), "feature": "rms", "magnet": 0, "target": "strength"}), fps)
    assert s.override_at_frame(25)[0] == 0 and set(s.override_at_frame(25)[1]) == {"strength"}
    assert s.value_at_frame(25) == pytest.approx(1.0, abs=0.02)  # schema defaults min 0, max 1, gain 1
