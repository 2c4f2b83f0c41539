"""Writes media/beat.wav: the 12 s self-made track of presets/showcase_audio.toml (numpy only).

    python media/make_beat.py [OUT.wav]

A quiet pad throughout; kicks on the beat at 120 BPM from 2 s, a one-bar break at 8 s, kicks on every
half beat from 9 s, a last long hit at 11 s. Kicks are sine sweeps 150 -> 45 Hz with an exponential
decay (what the low band and the envelope follow), hats short bursts of seeded noise. Deterministic:
the same bytes every run. 22.05 kHz mono 16-bit PCM.
"""
import sys
import wave

import numpy as np

RATE = 22050
SECONDS = 12.0


def kick(t, length=0.35):
    """A kick starting at t = 0 (t in s, an array)."""
    on = (t >= 0) & (t < length)
    tt = np.where(on, t, 0.0)
    f = 45.0 + 105.0 * np.exp(-tt / 0.03)  # pitch sweep
    phase = 2 * np.pi * np.cumsum(f) / RATE
    return np.where(on, np.sin(phase) * np.exp(-tt / 0.12), 0.0)


def track():
    t = np.arange(int(RATE * SECONDS)) / RATE
    out = 0.05 * np.sin(2 * np.pi * 110.0 * t) * (0.6 + 0.4 * np.sin(2 * np.pi * 0.25 * t))  # pad
    beats = [2.0 + 0.5 * i for i in range(12)] + [9.0 + 0.25 * i for i in range(8)]
    for b in beats:
        i0 = int(b * RATE)
        seg = slice(i0, min(len(t), i0 + int(0.35 * RATE)))
        out[seg] += 0.8 * kick(t[seg] - b)
    out[int(11.0 * RATE):] += 0.9 * kick(t[int(11.0 * RATE):] - 11.0, length=1.0)
    rng = np.random.default_rng(7)
    for b in [2.25 + 0.5 * i for i in range(12)]:  # off-beat hats
        i0 = int(b * RATE)
        n = int(0.04 * RATE)
        out[i0:i0 + n] += 0.12 * rng.standard_normal(n) * np.exp(-np.arange(n) / (0.01 * RATE))
    fade = np.clip((SECONDS - t) / 0.3, 0.0, 1.0)
    return np.clip(out * fade, -1.0, 1.0)


def main(path="media/beat.wav"):
    pcm = (track() * 32000).astype("<i2")
    with wave.open(path, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(RATE)
        w.writeframes(pcm.tobytes())
    print(f"wrote {path}: {len(pcm) / RATE:.1f} s")


if __name__ == "__main__":
    main(*sys.argv[1:])
