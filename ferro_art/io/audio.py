"""Audio-reactive input: decode a track, reduce it to one number per video frame, drive a magnet.

Decoding: WAV (integer PCM) with the stdlib ``wave`` module; anything else (and float or
extensible WAV, which ``wave`` refuses) through the ffmpeg binary of imageio-ffmpeg, decoded
to mono float32 PCM on a pipe. Channels are averaged to mono.

The building blocks below (:func:`mix_to_mono`, :func:`spectrum_setup`, :func:`spectral_features`,
:func:`reference_level`, :func:`scale_feature`, :func:`follower_coefficients`,
:class:`AudioMapping`) are shared with the live, incremental version in
:mod:`ferro_art.io.audio_in`, so that both compute the same numbers.

Features (:func:`audio_features`), all causal and frame-exact: frame ``k`` sees the samples
before ``n_k = round(k * rate / fps)``, i.e. the audio up to time ``k / fps``; frame 0 sees
nothing and reads 0.

- ``rms``      RMS over the last frame period ``[n_{k-1}, n_k)``.
- ``envelope`` ``rms`` through the attack/release follower.
- ``low`` ``mid`` ``high``  band amplitudes: sqrt of the Hann-windowed FFT energy over the last
  ``W`` samples (``W`` = the power of two >= one frame period) in 20-250 Hz, 250-2000 Hz and
  2000-16000 Hz (capped at Nyquist); smoothed by the follower.
- ``onset``    positive spectral flux ``sum max(0, |X_k| - |X_{k-1}|)``, smoothed by the follower.

Normalisation: each raw feature is divided by its 99th percentile over the whole track (if
that is below a tenth of the maximum, as in a track that is mostly silence, by the maximum
instead), times ``gain``, clipped to 0..1; values below ``threshold`` read 0; then the
follower (all features but ``rms``). So a track's loud passages reach 1 whatever its level.

Follower: one pole per video frame, ``y += a (x - y)`` with ``a = 1 - exp(-dt / tau)``,
``dt = 1/fps``, ``tau = attack`` while ``x > y``, else ``release``. Its step response is the
sampled ``1 - exp(-t / attack)`` (reaches 1 - 1/e at t = attack) and the fall ``exp(-t /
release)`` (1/e at t = release). Times below one frame period act as (nearly) instant.
"""
from __future__ import annotations

import math
import re
import subprocess
import time
import wave
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ferro_art.io import ffmpeg_exe
from ferro_art.scene import section_defaults

# [inputs.audio] without a key takes the schema's value; every default below is read from here
AUDIO_DEFAULTS = section_defaults("inputs.audio")

BANDS = {"low": (20.0, 250.0), "mid": (250.0, 2000.0), "high": (2000.0, 16000.0)}
FEATURES = ("rms", "envelope", "low", "mid", "high", "onset")


class AudioError(ValueError):
    """An audio file that can not be used; the message names the file."""


# ---------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------
def decode_audio(path) -> tuple[np.ndarray, int]:
    """Mono float32 samples in -1..1 and the sample rate of an audio file."""
    p = Path(path)
    if not p.is_file():
        raise AudioError(f"audio file not found: {str(p)!r}")
    if p.suffix.lower() in (".wav", ".wave"):
        try:
            return _decode_wav(p)
        except (wave.Error, EOFError):
            pass  # float / extensible / odd WAV: let ffmpeg try
    return _decode_ffmpeg(p)


def _decode_wav(p: Path):
    with wave.open(str(p), "rb") as w:
        ch, width, rate, n = w.getnchannels(), w.getsampwidth(), w.getframerate(), w.getnframes()
        raw = w.readframes(n)
    if width == 1:  # unsigned 8 bit
        x = (np.frombuffer(raw, np.uint8).astype(np.float32) - 128.0) / 128.0
    elif width == 2:
        x = s16le_to_float(raw)
    elif width == 3:  # 24 bit: widen to int32 by putting the 3 bytes in the top
        b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
        i32 = (b[:, 0].astype(np.int32) << 8) | (b[:, 1].astype(np.int32) << 16) | (b[:, 2].astype(np.int32) << 24)
        x = i32.astype(np.float32) / 2.0**31
    elif width == 4:
        x = (np.frombuffer(raw, "<i4").astype(np.float64) / 2.0**31).astype(np.float32)
    else:
        raise wave.Error(f"unsupported sample width {width}")
    x = mix_to_mono(x, ch)
    if len(x) == 0:
        raise AudioError(f"audio file {str(p)!r} holds no samples")
    return np.ascontiguousarray(x, np.float32), int(rate)


def mix_to_mono(x: np.ndarray, channels: int) -> np.ndarray:
    """Interleaved float32 samples of ``channels`` channels -> their mean (a partial last frame is dropped)."""
    x = np.asarray(x, np.float32)
    if channels == 1:
        return x
    return x[: (len(x) // channels) * channels].reshape(-1, channels).mean(axis=1, dtype=np.float32)


def s16le_to_float(raw) -> np.ndarray:
    """Signed 16-bit little-endian PCM bytes -> float32 in -1..1 (x / 32768, as for a 16-bit WAV)."""
    return np.frombuffer(raw, "<i2").astype(np.float32) / 32768.0


def _decode_ffmpeg(p: Path):
    cmd = [ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(p), "-vn", "-ac", "1",
           "-c:a", "pcm_f32le", "-f", "f32le", "pipe:1"]
    try:
        r = subprocess.run(cmd, capture_output=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise AudioError(f"can not decode audio file {str(p)!r}: {e}") from None
    err = r.stderr.decode("utf-8", "replace")
    tail = " | ".join(line.strip() for line in err.strip().splitlines()[-3:])
    if r.returncode != 0:
        raise AudioError(f"can not decode audio file {str(p)!r} (ffmpeg: {tail})")
    out = err[err.find("Output #0"):] if "Output #0" in err else ""
    m = re.search(r"Audio: pcm_f32le[^\n]*?(\d+) Hz", out)
    x = np.frombuffer(r.stdout[: len(r.stdout) // 4 * 4], "<f4")
    if m is None or len(x) == 0:
        raise AudioError(f"audio file {str(p)!r} has no audio stream (ffmpeg: {tail})")
    return x.copy(), int(m.group(1))


# ---------------------------------------------------------------------------------------
# Features
# ---------------------------------------------------------------------------------------
def frame_sample_index(n_frames: int, rate: int, fps: float) -> np.ndarray:
    """``n_k = round(k rate / fps)``: frame k sees samples [0, n_k)."""
    return np.rint(np.arange(n_frames) * (rate / fps)).astype(np.int64)


def n_frames_for(n_samples: int, rate: int, fps: float) -> int:
    """Frames 0..K with K / fps <= duration."""
    return int(math.floor(n_samples / rate * fps + 1e-9)) + 1


def follower_coefficients(fps: float, attack: float, release: float) -> tuple[float, float]:
    """``(a_attack, a_release)`` of the one-pole follower, ``a = 1 - exp(-dt / tau)`` (1 for tau 0)."""
    dt = 1.0 / fps
    a_att = 1.0 - math.exp(-dt / attack) if attack > 0 else 1.0
    a_rel = 1.0 - math.exp(-dt / release) if release > 0 else 1.0
    return a_att, a_rel


def follower(x: np.ndarray, fps: float, attack: float, release: float) -> np.ndarray:
    """One-pole attack/release envelope follower per frame (see the module docstring)."""
    a_att, a_rel = follower_coefficients(fps, attack, release)
    y = np.empty(len(x), np.float64)
    s = 0.0
    for k, v in enumerate(np.asarray(x, np.float64)):
        s += (a_att if v > s else a_rel) * (v - s)
        y[k] = s
    return y


def reference_level(raw: np.ndarray) -> float:
    """The level that reads 1 before gain: the 99th percentile of ``raw``, or its maximum when
    that percentile is below a tenth of it (a mostly silent track); 0 when ``raw`` is all 0."""
    raw = np.asarray(raw, np.float64)
    top = float(raw.max()) if raw.size else 0.0
    if top <= 0.0:
        return 0.0
    ref = float(np.percentile(raw, 99.0))
    if ref < 0.1 * top:
        ref = top
    return ref


def scale_feature(raw, ref: float, gain: float = 1.0, threshold: float = 0.0) -> np.ndarray:
    """raw / ref * gain, clipped to 0..1, below threshold -> 0 (all 0 when ref <= 0)."""
    raw = np.asarray(raw, np.float64)
    if not ref > 0.0:
        return np.zeros_like(raw)
    v = np.clip(raw / ref * gain, 0.0, 1.0)
    v[v < threshold] = 0.0
    return v


def normalise(raw: np.ndarray, gain: float = 1.0, threshold: float = 0.0) -> np.ndarray:
    """raw / (99th percentile, or max for sparse tracks) * gain, clipped to 0..1, below threshold -> 0."""
    return scale_feature(raw, reference_level(raw), gain, threshold)


def spectrum_setup(rate: int, fps: float):
    """``(W, window, masks)``: the FFT size (the power of two >= one frame period, at least 64),
    its float32 Hann window and the rfft-bin masks of :data:`BANDS` (capped at Nyquist)."""
    W = 1 << max(6, int(math.ceil(math.log2(max(rate / fps, 1.0)))))
    win = np.hanning(W).astype(np.float32)
    freqs = np.fft.rfftfreq(W, 1.0 / rate)
    masks = {b: (freqs >= lo) & (freqs < min(hi, rate / 2)) for b, (lo, hi) in BANDS.items()}
    return W, win, masks


def spectral_features(frames: np.ndarray, win: np.ndarray, masks: dict, last: np.ndarray):
    """Band amplitudes and positive spectral flux of consecutive analysis windows.

    ``frames``: (F, W) float32, the last W samples of each frame, oldest first; ``last``: the
    float32 magnitude spectrum of the frame before the first (zeros at the start).
    Returns ``(bands, flux, last)``: name -> (F,) float64, (F,) float64, the new ``last``.
    """
    mag = np.abs(np.fft.rfft(frames * win, axis=1)).astype(np.float32)
    bands = {b: np.sqrt((mag[:, m].astype(np.float64) ** 2).sum(axis=1)) for b, m in masks.items()}
    d = np.diff(np.vstack((last[None, :], mag)), axis=0)
    flux = np.maximum(d, 0.0).sum(axis=1).astype(np.float64)
    return bands, flux, mag[-1]


def raw_features(samples: np.ndarray, rate: int, fps: float) -> dict[str, np.ndarray]:
    """Un-normalised per-frame rms, band amplitudes and spectral flux."""
    x = np.asarray(samples, np.float32)
    K = n_frames_for(len(x), rate, fps)
    n = frame_sample_index(K, rate, fps)
    c = np.concatenate(([0.0], np.cumsum(x.astype(np.float64) ** 2)))
    prev = np.concatenate(([0], n[:-1]))
    cnt = n - prev
    rms = np.zeros(K)
    ok = cnt > 0
    rms[ok] = np.sqrt(np.maximum(c[n[ok]] - c[prev[ok]], 0.0) / cnt[ok])

    W, win, masks = spectrum_setup(rate, fps)
    padded = np.concatenate((np.zeros(W, np.float32), x))  # frame k's window: padded[n_k : n_k + W]
    bands = {b: np.zeros(K) for b in BANDS}
    flux = np.zeros(K)
    last = np.zeros(W // 2 + 1, np.float32)
    for k0 in range(0, K, 512):  # chunks keep the frame matrix small
        ks = np.arange(k0, min(K, k0 + 512))
        frames = padded[n[ks][:, None] + np.arange(W)[None, :]]
        b_ks, flux[ks], last = spectral_features(frames, win, masks, last)
        for b, v in b_ks.items():
            bands[b][ks] = v
    return {"rms": rms, **bands, "onset": flux}


def audio_features(samples, rate, fps, attack=AUDIO_DEFAULTS.attack, release=AUDIO_DEFAULTS.release,
                   gain=AUDIO_DEFAULTS.gain, threshold=AUDIO_DEFAULTS.threshold) -> dict[str, np.ndarray]:
    """Per-frame features, name -> (n_frames,) float64 array in 0..1 (see the module docstring)."""
    if not (fps > 0 and rate > 0):
        raise ValueError(f"rate and fps must be positive, got rate={rate}, fps={fps}")
    raw = raw_features(samples, rate, fps)
    out = {}
    for name, r in raw.items():
        v = normalise(r, gain, threshold)
        if name == "rms":
            out["rms"] = v
            name = "envelope"
        out[name] = follower(v, fps, attack, release)
    return {k: out[k] for k in FEATURES}


# ---------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------
def _cfg_get(cfg, key):
    try:
        v = cfg[key]
    except (KeyError, TypeError):
        v = getattr(cfg, key, None)
    return AUDIO_DEFAULTS[key] if v is None else v


@dataclass(frozen=True)
class AudioMapping:
    """Every key of [inputs.audio] but ``file``: which feature, how it is shaped, where it goes.

    ``cfg`` may be a dict, a loaded-preset record or ``None``; absent keys take the schema defaults
    (:meth:`from_cfg`: this record has none of its own).
    """

    feature: str
    magnet: int
    target: str
    lo: float
    hi: float
    attack: float
    release: float
    gain: float
    threshold: float

    @classmethod
    def from_cfg(cls, cfg) -> "AudioMapping":
        feature = _cfg_get(cfg, "feature")
        if feature not in FEATURES:
            raise AudioError(f"inputs.audio.feature {feature!r} is not one of {', '.join(FEATURES)}")
        magnet = int(_cfg_get(cfg, "magnet"))
        target = _cfg_get(cfg, "target")
        if target not in ("strength", "height"):
            raise AudioError(f"inputs.audio.target {target!r} is not 'strength' or 'height'")
        return cls(feature=feature, magnet=magnet, target=target,
                   lo=float(_cfg_get(cfg, "min")), hi=float(_cfg_get(cfg, "max")),
                   attack=float(_cfg_get(cfg, "attack")), release=float(_cfg_get(cfg, "release")),
                   gain=float(_cfg_get(cfg, "gain")), threshold=float(_cfg_get(cfg, "threshold")))

    @property
    def override_key(self) -> str:
        return "strength" if self.target == "strength" else "position_z"

    def value(self, f: float) -> float:
        """min + f * (max - min) for a 0..1 feature value f."""
        return self.lo + f * (self.hi - self.lo)


class AudioDriver:
    """A magnet driven by one feature of a track; ``audio_cfg`` has the keys of [inputs.audio]."""

    def __init__(self, audio_cfg, fps: float):
        f = _cfg_get(audio_cfg, "file")
        if not f:
            raise AudioError("inputs.audio.file is required to play a track (or run `ferro-art live ... --audio-in -|DEVICE`)")
        self.file = str(f)
        self.cfg = audio_cfg  # what it was made from (a reset to a scene with the same section keeps it)
        self.mapping = m = AudioMapping.from_cfg(audio_cfg)
        self.feature, self.magnet, self.target, self.lo, self.hi = m.feature, m.magnet, m.target, m.lo, m.hi
        self.fps = float(fps)
        samples, self.rate = decode_audio(self.file)
        self.duration = len(samples) / self.rate
        feats = audio_features(samples, self.rate, self.fps, attack=m.attack, release=m.release,
                               gain=m.gain, threshold=m.threshold)
        self.values = feats[self.feature]  # 0..1 per frame
        self._t0: float | None = None

    @property
    def n_frames(self) -> int:
        return len(self.values)

    def feature_at_frame(self, k: int) -> float:
        """The 0..1 feature at frame k; 0 (silence) outside the track."""
        return float(self.values[k]) if 0 <= k < len(self.values) else 0.0

    def value_at_frame(self, k: int) -> float:
        """min + feature * (max - min): a strength, or a z position for target 'height'."""
        return self.lo + self.feature_at_frame(k) * (self.hi - self.lo)

    @property
    def override_key(self) -> str:
        return "strength" if self.target == "strength" else "position_z"

    def override_at_frame(self, k: int) -> tuple[int, dict]:
        """(magnet index, {"strength": v}) or (magnet index, {"position_z": z}); fold position_z
        into a position with ferro_art.controls.resolve_overrides before magnet_states."""
        return self.magnet, {self.override_key: self.value_at_frame(k)}

    def value_at_time(self, t: float) -> float:
        """Live: the value at t seconds into the track, linear between frames; min outside it."""
        u = t * self.fps
        k = math.floor(u)
        w = u - k
        f = (1.0 - w) * self.feature_at_frame(k) + w * self.feature_at_frame(k + 1)
        return self.lo + f * (self.hi - self.lo)

    def restart(self) -> None:
        """A reset: the track from 0. Its features are computed once over the whole track from its
        start (the followers from silence), so frame 0 reads them as at the first start; the live
        wall clock of :meth:`value_now` starts again at its next read."""
        self._t0 = None

    def start_clock(self, t0: float | None = None) -> None:
        """Live: the track starts now (``time.monotonic()``) or at ``t0``."""
        self._t0 = time.monotonic() if t0 is None else float(t0)

    def value_now(self) -> float:
        """Live: :meth:`value_at_time` against the wall clock set by :meth:`start_clock`."""
        if self._t0 is None:
            self.start_clock()
        return self.value_at_time(time.monotonic() - self._t0)

    def override_at_time(self, t: float) -> tuple[int, dict]:
        return self.magnet, {self.override_key: self.value_at_time(t)}
