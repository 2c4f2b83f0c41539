"""Live sound input: the audio-reactive features of :mod:`ferro_art.io.audio`, from a live stream.

``ferro-art live PRESET --audio-in -|DEVICE [--audio-rate HZ] [--audio-channels N]``: the magnet
named by the preset's ``[inputs.audio]`` (feature, gain, threshold, attack, release, magnet,
target, min, max; the schema defaults when the section is absent) follows the sound coming in,
and ``--audio-in`` takes the place of ``inputs.audio.file``.

Sources
-------
``-`` (standard input) or any binary file object: raw PCM, signed 16-bit little-endian,
interleaved, ``rate`` Hz (48000) and ``channels`` channels (1), averaged to mono. Anything that
writes raw PCM to a pipe can feed it; ask the producer for small blocks, they are latency::

    arecord -q -f S16_LE -r 48000 -c 1 -t raw --period-size=256 --buffer-size=1024 | ferro-art live P --audio-in -
    ffmpeg -f pulse -fragment_size 1024 -i default -f s16le -ac 1 -ar 48000 - | ferro-art live P --audio-in -
    ffmpeg -f jack -i ferro -f s16le -ac 1 -ar 48000 - | ...      (then connect the JACK port "ferro")
    pw-record --format s16 --rate 48000 --channels 1 - | ...
    ffmpeg -re -max_size 512 -i track.wav -f s16le -ac 1 -ar 48000 - | ...   (rehearse with a file)

A regular file on standard input (``< take.s16``) is read at real-time pace. A pipe fed faster
than real time (``cat take.s16 |``) is not: it plays through in moments (counted as overruns).

``DEVICE``: a PortAudio input through the optional ``sounddevice`` package
(``pip install ferro-art[audio-in]``): an index or (part of) a name, as ``python -m sounddevice``
lists them.

Features: the same numbers as offline
-------------------------------------
Frame ``k`` ends at sample ``n_k = round(k rate / fps)`` of the stream (frame 0 at its first
sample). As soon as sample ``n_k - 1`` has arrived, the reader thread computes frame ``k``
with the very code of :func:`ferro_art.io.audio.raw_features`: RMS over ``[n_{k-1}, n_k)``,
the Hann-windowed FFT of the last ``W`` samples (the power of two >= one frame period) for the
three bands and the positive spectral flux, then the gain / threshold and the one-pole
attack/release follower, stepped once per frame of audio (so its times are audio seconds
whatever the frame loop does). Block boundaries do not matter: the stream is one sequence.

The one thing a live stream can not do like a file is normalise by the 99th percentile of the
*whole* track. Live, each raw feature is divided by a reference level known at that frame:
``reference={name: level}`` (fixed levels, e.g. measured at a sound check; with the offline
levels the features are the offline ones), or by default the offline rule over the frames seen
so far (the 99th percentile, or the maximum when the percentile is below a tenth of it) over the
last ``norm_window`` seconds (300; ``None``: since the start), never below ``floor_db`` dB
under the level of a full-scale sine (-40 dB; ``None``: no floor), so that the noise floor
before the music starts does not read as loud.

Reading, latency and counters
-----------------------------
The reader runs in its own thread (a PortAudio callback feeds a second one); the frame loop
never waits for it: :meth:`LiveAudioInput.read` / :meth:`override_now` take the newest frame
computed (no lock, no I/O). :meth:`override_now` returns ``(magnet, {"strength": v})`` or
``(magnet, {"position_z": z})`` exactly like :meth:`ferro_art.io.audio.AudioDriver.override_at_time`.
Before the first sample and after end of stream the feature reads 0 (silence: ``min``), as
outside the track offline.

:meth:`latency_ms` is the capture-to-frame latency of the last read: ``time.monotonic()`` at the
read minus the capture time of the newest sample that the value used (``n_k - 1``). That
capture time is, for a PortAudio device, the ADC time PortAudio reports for its block (so it
includes the sound card's and driver's buffering); for a pipe, the time the read that delivered
the sample returned, minus the duration of the samples after it in that read, i.e. the sample's
age since its block arrived plus its place in the block (at most the block's duration). It so
includes: the wait for the block to fill and arrive, the feature computation, and the wait of the
value for the frame loop (at most one frame period, since a value is made every 1/fps of audio).
It does not include what a pipe's producer buffers before writing (arecord's period, ffmpeg's
packet: ask for small ones), nor the render and sinks after the read.

:meth:`stats` counts samples, blocks and frames, and: ``overruns`` (PortAudio input overflows,
audio lost; for a pipe, reads that found more than ``max_backlog`` seconds waiting: the reader
fell behind or the source runs faster than real time; nothing is lost, the backlog is played
through at once), ``underruns`` (PortAudio input underflows; and times the input stalled: no
block for longer than twice the last block plus two frame periods, while not at end of stream;
the value holds meanwhile), ``eof``, ``error`` and the latency (last, mean, max of recent reads).
"""
from __future__ import annotations

import bisect
import collections
import logging
import math
import os
import queue
import select
import stat as _stat
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..scene import section_defaults
from .audio import (
    AUDIO_DEFAULTS,
    BANDS,
    FEATURES,
    AudioError,
    AudioMapping,
    follower_coefficients,
    mix_to_mono,
    s16le_to_float,
    spectral_features,
    spectrum_setup,
)

log = logging.getLogger("ferro_art.audio_in")

RAW_FEATURES = ("rms", "low", "mid", "high", "onset")  # what is normalised; envelope follows rms
INSTALL_HINT = "pip install ferro-art[audio-in]"


class AudioInputError(AudioError):
    """A live audio source that can not be used (bad device, rate, channels, missing package)."""


# ---------------------------------------------------------------------------------------
# The incremental features (no threads, no I/O)
# ---------------------------------------------------------------------------------------
class _RunningReference:
    """The offline reference rule (:func:`ferro_art.io.audio.reference_level`) over the values
    seen so far, or the last ``window`` of them: a sorted list, O(window) per value."""

    def __init__(self, window: int | None):
        self.window = window
        self.sorted: list[float] = []
        self.order: collections.deque = collections.deque()

    def add(self, v: float) -> float:
        bisect.insort(self.sorted, v)
        if self.window is not None:
            self.order.append(v)
            if len(self.order) > self.window:
                old = self.order.popleft()
                del self.sorted[bisect.bisect_left(self.sorted, old)]
        a = self.sorted
        top = a[-1]
        if top <= 0.0:
            return 0.0
        pos = 0.99 * (len(a) - 1)  # numpy's default ("linear") percentile
        i = int(math.floor(pos))
        ref = a[i] if i + 1 >= len(a) else a[i] + (a[i + 1] - a[i]) * (pos - i)
        return top if ref < 0.1 * top else ref


def full_scale_levels(rate: int, fps: float) -> dict[str, float]:
    """Each raw feature for a full-scale sine: rms 1/sqrt(2); a band, the sine at its geometric
    centre (capped below Nyquist) filling the FFT window; onset, a 1 kHz-ish (the mid centre)
    sine starting from silence. The reference floor is ``floor_db`` under these."""
    W, win, masks = spectrum_setup(rate, fps)
    t = np.arange(W) / rate
    out = {"rms": 1.0 / math.sqrt(2.0)}
    zeros = np.zeros(W // 2 + 1, np.float32)
    for b, (lo, hi) in BANDS.items():
        f = math.sqrt(lo * min(hi, 0.45 * rate)) if lo < 0.45 * rate else lo
        frame = np.sin(2 * np.pi * f * t).astype(np.float32)[None, :]
        bands, flux, _ = spectral_features(frame, win, masks, zeros)
        out[b] = float(bands[b][0])
        if b == "mid":
            out["onset"] = float(flux[0])
    return out


@dataclass
class FeatureFrame:
    """One frame of features: ``k``, its end sample ``n`` (frame k saw samples [0, n)), the raw
    values and the 0..1 features (the six of :data:`ferro_art.io.audio.FEATURES`)."""

    k: int
    n: int
    raw: dict
    values: dict
    t_capture: float | None = None  # time.monotonic() at which sample n - 1 was captured (estimate)


class StreamFeatures:
    """:func:`ferro_art.io.audio.audio_features`, incrementally: :meth:`push` mono float32
    samples in blocks of any size and get the frames they complete (see the module docstring)."""

    def __init__(self, rate: int, fps: float, attack=AUDIO_DEFAULTS.attack, release=AUDIO_DEFAULTS.release,
                 gain=AUDIO_DEFAULTS.gain, threshold=AUDIO_DEFAULTS.threshold,
                 norm_window: float | None = 300.0, floor_db: float | None = -40.0, reference: dict | None = None):
        if not (fps > 0 and rate > 0):
            raise ValueError(f"rate and fps must be positive, got rate={rate}, fps={fps}")
        self.rate, self.fps = int(rate), float(fps)
        self.W, self.win, self.masks = spectrum_setup(self.rate, self.fps)
        self._step = self.rate / self.fps  # the float64 product of frame_sample_index
        self._buf = np.zeros(self.W, np.float32)  # the stream padded with W zeros in front
        self._off = 0  # padded index of _buf[0]
        self.n_in = 0  # samples pushed
        self.k_next = 0  # next frame to compute
        self._last = np.zeros(self.W // 2 + 1, np.float32)
        self._state = {name: 0.0 for name in FEATURES if name != "rms"}
        self.set_params(attack, release, gain, threshold)
        self.reference = None if reference is None else {k: float(reference[k]) for k in RAW_FEATURES}
        win = None if norm_window is None else max(1, int(round(norm_window * self.fps)))
        self._running = {name: _RunningReference(win) for name in RAW_FEATURES}
        fs = full_scale_levels(self.rate, self.fps)
        self.floor = {k: (0.0 if floor_db is None else fs[k] * 10.0 ** (floor_db / 20.0)) for k in RAW_FEATURES}

    def set_params(self, attack, release, gain, threshold) -> None:
        """New follower times / gain / threshold, from the next frame on (thread-safe: one swap)."""
        a_att, a_rel = follower_coefficients(self.fps, float(attack), float(release))
        self._params = (a_att, a_rel, float(gain), float(threshold))

    def n_at(self, k: int) -> int:
        return int(np.rint(k * self._step))

    def push(self, x) -> list[FeatureFrame]:
        """Append samples; the frames whose last sample has now arrived, oldest first."""
        x = np.asarray(x, np.float32).ravel()
        if x.size:
            self._buf = np.concatenate((self._buf, x))
            self.n_in += x.size
        ks, ns = [], []
        while True:
            n = self.n_at(self.k_next)
            if n > self.n_in:
                break
            ks.append(self.k_next)
            ns.append(n)
            self.k_next += 1
        if not ks:
            return []
        W, off, buf = self.W, self._off, self._buf
        nprev = [self.n_at(k - 1) if k > 0 else 0 for k in ks]
        frames = np.stack([buf[n - off: n - off + W] for n in ns])  # padded[n_k : n_k + W]
        bands, flux, self._last = spectral_features(frames, self.win, self.masks, self._last)
        out = []
        for j, (k, n, p) in enumerate(zip(ks, ns, nprev)):
            seg = buf[p + W - off: n + W - off].astype(np.float64)
            rms = math.sqrt(max(float(np.dot(seg, seg)), 0.0) / seg.size) if seg.size else 0.0
            raw = {"rms": rms, "low": float(bands["low"][j]), "mid": float(bands["mid"][j]),
                   "high": float(bands["high"][j]), "onset": float(flux[j])}
            out.append(FeatureFrame(k, n, raw, self._shape(raw)))
        keep = self.n_at(self.k_next) - off  # the next frame's window starts at padded n_{k_next}
        self._buf = buf[keep:].copy()
        self._off += keep
        return out

    def _shape(self, raw: dict) -> dict:
        a_att, a_rel, gain, threshold = self._params
        vals = {}
        for name in RAW_FEATURES:
            r = raw[name]
            if self.reference is not None:
                ref = self.reference[name]
            else:
                ref = max(self._running[name].add(r), self.floor[name])
            v = 0.0 if not ref > 0.0 else min(max(r / ref * gain, 0.0), 1.0)
            if v < threshold:
                v = 0.0
            key = "envelope" if name == "rms" else name
            if name == "rms":
                vals["rms"] = v
            s = self._state[key]
            s += (a_att if v > s else a_rel) * (v - s)
            self._state[key] = s
            vals[key] = s
        return {k: vals[k] for k in FEATURES}


# ---------------------------------------------------------------------------------------
# The live input: a source, a reader thread, the [inputs.audio] mapping
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AudioReading:
    """What :meth:`LiveAudioInput.read` returns: the newest frame ``k`` (-1: none yet), the
    source time of its end ``t_stream`` (s), the 0..1 ``feature``, the mapped ``value``, its
    ``latency_ms`` (None before audio), ``eof`` and ``stale`` (the input stalled)."""

    k: int
    t_stream: float
    feature: float
    value: float
    latency_ms: float | None
    eof: bool
    stale: bool
    features: dict = field(default_factory=dict)


def _fionread(fd) -> int | None:
    try:
        import fcntl
        import termios

        buf = fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0")
        return int.from_bytes(buf, sys.byteorder, signed=True)
    except (ImportError, OSError, AttributeError):
        return None


def _scene_audio(scene):
    inputs = getattr(scene, "inputs", None)
    return None if inputs is None else getattr(inputs, "audio", None)


class LiveAudioInput:
    """A magnet driven by one feature of live sound (see the module docstring).

    ``audio_cfg``: the scene's ``[inputs.audio]`` record, a dict or ``None`` (schema defaults);
    its ``file`` is ignored. ``fps``: the frame loop's rate (the features' frame rate).
    ``source``: ``"-"`` (stdin), a binary file object, or a PortAudio device (index or name).
    ``start``: open the source and start the reader now (else call :meth:`start`, or only
    :meth:`feed` samples yourself).
    """

    def __init__(self, audio_cfg, fps: float, source="-", rate: int = 48000, channels: int = 1, *,
                 block: int = 256, norm_window: float | None = 300.0, floor_db: float | None = -40.0,
                 reference: dict | None = None, max_backlog: float = 0.25, start: bool = True):
        if isinstance(rate, bool) or not isinstance(rate, (int, np.integer)) or not 1000 <= rate <= 768000:
            raise AudioInputError(f"--audio-rate must be a whole number of Hz in 1000..768000, got {rate!r}")
        if isinstance(channels, bool) or not isinstance(channels, (int, np.integer)) or not 1 <= channels <= 64:
            raise AudioInputError(f"--audio-channels must be 1..64, got {channels!r}")
        if not fps > 0:
            raise AudioInputError(f"fps must be positive, got {fps!r}")
        self.mapping = AudioMapping.from_cfg(audio_cfg)
        self.fps, self.rate, self.channels = float(fps), int(rate), int(channels)
        self.block = max(16, int(block))
        self.max_backlog = float(max_backlog)
        m = self.mapping
        self.features = StreamFeatures(self.rate, self.fps, m.attack, m.release, m.gain, m.threshold,
                                       norm_window=norm_window, floor_db=floor_db, reference=reference)
        self.source = source
        self._stream = None
        self._device = None
        if isinstance(source, str) and source == "-":
            self.source_name = "stdin"
        elif hasattr(source, "read"):
            self._stream, self.source_name = source, f"stream:{getattr(source, 'name', type(source).__name__)}"
        elif isinstance(source, (int, str)) and not isinstance(source, bool) and str(source).strip():
            s = str(source).strip()
            self._device = int(s) if s.isdigit() else s
            self.source_name = f"device:{s}"
        else:
            raise AudioInputError(f"--audio-in: expected '-' (stdin) or a device name or index, got {source!r}")
        # reader-side state (written by the reader thread only)
        self._partial = b""
        self._frame_bytes = 2 * self.channels
        self.samples = 0  # mono samples read
        self.blocks = 0
        self.bytes = 0
        self.overruns = 0  # written by the reader side only
        self.dropped = 0  # samples dropped to catch up (PortAudio path only)
        self._underflows = 0  # PortAudio's, written by its callback
        self._stalls = 0  # written by read() (the frame loop)
        self.backlog_ms_max = 0.0
        self._block_s = 0.0  # duration of the last block
        self._block_s_sum = 0.0
        self.eof = False
        self.error: str | None = None
        self.clock = "arrival"
        self._t_block = None  # monotonic arrival of the last block
        first = self.features.push(np.zeros(0, np.float32))  # frame 0: silence, before any sample
        self._latest = first[-1]
        # frame-loop-side state
        self._stale = False
        self._last_read: AudioReading | None = None
        self._lat = collections.deque(maxlen=64)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sd_stream = None
        self._queue: queue.SimpleQueue | None = None
        self._started = False
        if start:
            self.start()

    @classmethod
    def from_scene(cls, scene, source="-", rate: int = 48000, channels: int = 1, fps: float | None = None,
                   **kw) -> "LiveAudioInput":
        """From a loaded scene: its ``[inputs.audio]`` mapping (schema defaults without one),
        ``fps`` (default: render.fps, the schema's without [render]; pass the loop's own when it
        differs). Not started: call :meth:`start`."""
        fps = fps or (getattr(scene, "render", None) or section_defaults("render")).fps
        kw.setdefault("start", False)
        return cls(_scene_audio(scene), fps, source, rate, channels, **kw)

    def set_mapping_from_scene(self, scene) -> None:
        """:meth:`configure` from a (re)loaded or switched-to scene's ``[inputs.audio]``."""
        self.configure(_scene_audio(scene))

    # ---- mapping ------------------------------------------------------------------------
    @property
    def magnet(self) -> int:
        return self.mapping.magnet

    @property
    def feature(self) -> str:
        return self.mapping.feature

    @property
    def target(self) -> str:
        return self.mapping.target

    @property
    def override_key(self) -> str:
        return self.mapping.override_key

    def configure(self, audio_cfg) -> None:
        """A reloaded preset's ``[inputs.audio]`` (or None): new mapping now, new follower /
        gain / threshold from the next audio frame on; the stream and its history carry on."""
        m = AudioMapping.from_cfg(audio_cfg)
        self.features.set_params(m.attack, m.release, m.gain, m.threshold)
        self.mapping = m

    # ---- feeding (the reader thread, or a caller without a source) ----------------------
    def feed(self, samples, t_capture: float | None = None) -> list[FeatureFrame]:
        """Mono float32 samples; ``t_capture``: time.monotonic() at which the last one was
        captured (default: now). Returns the frames completed, and publishes the newest."""
        x = np.asarray(samples, np.float32).ravel()
        t = time.monotonic() if t_capture is None else float(t_capture)
        frames = self.features.push(x)
        n_end = self.features.n_in
        for f in frames:
            f.t_capture = t - (n_end - f.n) / self.rate
        self.samples += x.size
        if frames:
            self._latest = frames[-1]  # one reference swap: the frame loop reads it without a lock
        return frames

    def feed_pcm(self, data: bytes, t_arrival: float | None = None) -> list[FeatureFrame]:
        """Raw s16le interleaved bytes of any length (a partial sample frame waits for the rest)."""
        t = time.monotonic() if t_arrival is None else float(t_arrival)
        buf = self._partial + data if self._partial else data
        fb = self._frame_bytes
        nfr = len(buf) // fb
        self._partial = bytes(buf[nfr * fb:])
        self.bytes += len(data)
        if nfr == 0:
            return []
        dur = nfr / self.rate
        self.blocks += 1
        self._block_s = dur
        self._block_s_sum += dur
        self._t_block = t
        x = mix_to_mono(s16le_to_float(buf[: nfr * fb]), self.channels)
        return self.feed(x, t)

    # ---- sources ------------------------------------------------------------------------
    def start(self) -> "LiveAudioInput":
        if self._started:
            return self
        self._started = True
        if self._device is not None:
            self._start_device()
        else:
            stream = self._stream if self._stream is not None else self._stdin()
            th = threading.Thread(target=self._run_guarded, args=(self._pipe_loop, stream),
                                  name="ferro-audio-in", daemon=True)
            self._threads.append(th)
            th.start()
        return self

    @staticmethod
    def _stdin():
        stdin = getattr(sys.stdin, "buffer", None)
        if stdin is None:
            raise AudioInputError("--audio-in -: there is no standard input to read PCM from")
        try:
            tty = os.isatty(stdin.fileno())
        except (OSError, ValueError, AttributeError):
            tty = False
        if tty:
            raise AudioInputError("--audio-in - reads raw s16le PCM from standard input, which is a terminal here: "
                                  "pipe the sound in, e.g. arecord -q -f S16_LE -r 48000 -c 1 -t raw | ferro-art live ...")
        return stdin

    def _run_guarded(self, fn, *args):
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - the frame loop must go on; the error is in stats()
            self.error = f"{type(e).__name__}: {e}"
            log.error("audio input %s stopped: %s", self.source_name, self.error)
        finally:
            self.eof = True

    def _pipe_loop(self, stream):
        try:
            fd = stream.fileno()
        except (AttributeError, OSError, ValueError):
            fd = None
        fb = self._frame_bytes
        blk = self.block * fb
        if fd is None:  # a file object without a descriptor: plain blocking reads
            read = getattr(stream, "read1", None) or stream.read
            while not self._stop.is_set():
                data = read(blk)
                if not data:
                    return
                self.feed_pcm(data)
            return
        if _stat.S_ISREG(os.fstat(fd).st_mode):  # a file on stdin: play it at real-time pace
            t0 = time.monotonic()
            while not self._stop.is_set():
                ahead = t0 + self.bytes / fb / self.rate - time.monotonic()
                if ahead > 0:
                    self._stop.wait(ahead)
                    continue
                data = os.read(fd, blk)
                if not data:
                    return
                self.feed_pcm(data)
            return
        cap = max(self.rate * fb, blk)  # one second: a read takes everything waiting
        backlog = self.max_backlog * self.rate * fb
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.1)
            except (OSError, ValueError):
                ready = [fd]
            if not ready:
                continue
            avail = _fionread(fd)
            data = os.read(fd, min(max(avail or 0, blk), cap))
            if not data:
                return
            if avail is not None and avail > backlog:
                self.overruns += 1
            if avail:
                self.backlog_ms_max = max(self.backlog_ms_max, avail / fb / self.rate * 1e3)
            self.feed_pcm(data)

    def _start_device(self):
        try:
            import sounddevice as sd
        except ImportError:
            raise AudioInputError(f"--audio-in {self._device!r}: a sound device needs the sounddevice package: "
                                  f"{INSTALL_HINT} (or pipe raw PCM with --audio-in -)") from None
        except OSError as e:  # sounddevice is there but the PortAudio library is not
            raise AudioInputError(f"--audio-in {self._device!r}: PortAudio is missing ({e}); install it "
                                  f"(e.g. apt-get install libportaudio2) or pipe raw PCM with --audio-in -") from None
        dev = self._device
        try:
            info = sd.query_devices(dev, "input")
            sd.check_input_settings(device=dev, channels=self.channels, samplerate=self.rate, dtype="float32")
        except (ValueError, sd.PortAudioError) as e:
            raise AudioInputError(f"--audio-in {dev!r}: {e}; input devices: {self._list_inputs(sd)}") from None
        self.source_name = f"device:{info['name']}"
        self._queue = queue.SimpleQueue()
        th = threading.Thread(target=self._run_guarded, args=(self._device_loop,), name="ferro-audio-in", daemon=True)
        self._threads.append(th)
        th.start()
        try:
            self._sd_stream = sd.InputStream(device=dev, channels=self.channels, samplerate=self.rate,
                                             dtype="float32", blocksize=self.block, latency="low",
                                             callback=self._sd_callback, finished_callback=self._sd_finished)
            self._sd_stream.start()
        except Exception as e:  # noqa: BLE001 - sounddevice raises PortAudioError and others
            self._stop.set()
            raise AudioInputError(f"--audio-in {dev!r}: can not open the input: {e}") from None

    @staticmethod
    def _list_inputs(sd) -> str:
        try:
            devs = [f"{i}: {d['name']}" for i, d in enumerate(sd.query_devices()) if d.get("max_input_channels", 0) > 0]
        except Exception:  # noqa: BLE001
            return "(can not list them)"
        return ", ".join(devs) if devs else "none"

    def _sd_callback(self, indata, frames, time_info, status):
        t = time.monotonic()
        if status:
            self.overruns += int(bool(getattr(status, "input_overflow", False)))
            self._underflows += int(bool(getattr(status, "input_underflow", False)))
        t_last = t
        try:
            adc, cur = float(time_info.inputBufferAdcTime), float(time_info.currentTime)
            if adc > 0 and 0.0 <= cur - adc < 1.0:
                t_last = min(t - (cur - adc) + (frames - 1) / self.rate, t)  # captured, not yet to come
                self.clock = "adc"
        except (AttributeError, TypeError, ValueError):
            pass
        x = np.asarray(indata, np.float32)
        mono = x.mean(axis=1, dtype=np.float32) if x.ndim == 2 and x.shape[1] > 1 else x.reshape(-1).copy()
        if not np.all(np.abs(mono) <= 1.0):  # NaN, Inf or out of range: never let it reach a magnet
            mono = np.clip(np.nan_to_num(mono, nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)
        self._queue.put((mono, t_last, t))

    def _sd_finished(self):
        self._queue.put(None)

    def _device_loop(self):
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is None:
                return
            if self._queue.qsize() * self.block / self.rate > self.max_backlog:
                # the callbacks outran this thread: drop the backlog, keep the newest block
                self.overruns += 1
                while self._queue.qsize() > 1:
                    old = self._queue.get_nowait()
                    if old is None:
                        return
                    self.dropped += len(old[0])
                item = self._queue.get_nowait()
                if item is None:
                    return
            mono, t_last, t_arr = item
            self.blocks += 1
            self._block_s = len(mono) / self.rate
            self._block_s_sum += self._block_s
            self._t_block = t_arr
            self.feed(mono, t_last)

    # ---- the frame loop's side ----------------------------------------------------------
    def read(self) -> AudioReading:
        """The newest value; never blocks (see the module docstring)."""
        now = time.monotonic()
        f = self._latest
        m = self.mapping
        eof = self.eof
        stale = False
        if not eof and self._t_block is not None:
            stale = now - self._t_block > 2 * self._block_s + 2 / self.fps + 0.02
            if stale and not self._stale:
                self._stalls += 1
        self._stale = stale
        feat = 0.0 if eof else float(f.values[m.feature])
        lat = None if f.t_capture is None else (now - f.t_capture) * 1e3
        if lat is not None and not eof:
            self._lat.append(lat)
        r = AudioReading(k=f.k, t_stream=f.n / self.rate, feature=feat, value=m.value(feat),
                         latency_ms=lat, eof=eof, stale=stale, features=dict(f.values))
        self._last_read = r
        return r

    @property
    def underruns(self) -> int:
        return self._underflows + self._stalls

    def override_now(self) -> tuple[int, dict]:
        """(magnet index, {"strength": v}) or (magnet index, {"position_z": z}), from :meth:`read`."""
        r = self.read()
        return self.mapping.magnet, {self.mapping.override_key: r.value}

    def value_now(self) -> float:
        return self.read().value

    def latency_ms(self) -> float | None:
        """Capture-to-frame latency of the last :meth:`read` (None before any audio)."""
        r = self._last_read
        return None if r is None else r.latency_ms

    def stats(self) -> dict:
        lat = list(self._lat)
        r = self._last_read
        fr = self.features.k_next
        return {
            "source": self.source_name, "rate": self.rate, "channels": self.channels, "fps": self.fps,
            "feature": self.mapping.feature, "magnet": self.mapping.magnet, "target": self.mapping.target,
            "samples": int(self.samples), "blocks": int(self.blocks), "frames": int(fr),
            "block_ms": round(self._block_s_sum / self.blocks * 1e3, 2) if self.blocks else None,
            "overruns": int(self.overruns), "underruns": int(self.underruns),
            "backlog_ms_max": round(self.backlog_ms_max, 1), "dropped": int(self.dropped),
            "eof": bool(self.eof), "stale": bool(self._stale), "error": self.error, "clock": self.clock,
            "latency_ms": None if r is None or r.latency_ms is None else round(r.latency_ms, 2),
            "latency_ms_mean": round(sum(lat) / len(lat), 2) if lat else None,
            "latency_ms_max": round(max(lat), 2) if lat else None,
            "k": None if r is None else r.k,
            "t_stream": None if r is None else round(r.t_stream, 4),
            "value": None if r is None else r.value,
        }

    def close(self) -> None:
        """Stop the reader (stdin is left open; a PortAudio stream is closed)."""
        self._stop.set()
        if self._sd_stream is not None:
            try:
                self._sd_stream.abort()
                self._sd_stream.close()
            except Exception:  # noqa: BLE001
                pass
            self._sd_stream = None
        for th in self._threads:
            th.join(timeout=1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
