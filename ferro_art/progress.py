"""A one-line progress bar on stderr: frames done, simulation rate, ETA; warnings on lines of their own."""
import sys
import time


class Progress:
    def __init__(self, total: int, label: str = "", stream=None, min_interval: float = 0.2, arch: str | None = None):
        """``arch``: "vulkan (llvmpipe ...)", by default what engine.backend.describe() says once Taichi
        runs: written once on a line of its own, its first word in the bar's label (which backend runs
        is the first thing to know of a slow render)."""
        self.total, self.label = max(total, 1), label
        self.stream = stream or sys.stderr
        if arch is None:
            from .engine import backend

            arch = backend.describe() if backend.current() else ""
        if arch:
            self.label = f"{label} on {arch.split()[0]}" if label else arch.split()[0]
            self.stream.write(f"{label or 'run'}: Taichi arch {arch}\n")
            self.stream.flush()
        self.t0 = time.monotonic()
        self.last = 0.0
        self.min_interval = min_interval
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, done: int, extra: str = "") -> None:
        now = time.monotonic()
        if done < self.total and now - self.last < self.min_interval:
            return
        self.last = now
        el = now - self.t0
        rate = done / el if el > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        w = 24
        fill = int(w * done / self.total)
        bar = "#" * fill + "-" * (w - fill)
        eta_s = f"{eta:5.0f}s" if eta != float("inf") else "    ?s"
        line = f"{self.label} [{bar}] {done}/{self.total} frames  {rate:5.2f} fps  ETA {eta_s} {extra}"
        if self.tty:
            self.stream.write("\r" + line)
        elif done == self.total or int(el) != int(el - self.min_interval):
            self.stream.write(line + "\n")
        self.stream.flush()

    def message(self, text: str) -> None:
        """A line of its own above the bar (a warning): printed once, the bar redrawn at the next update."""
        if self.tty:
            self.stream.write("\r\x1b[K" + text + "\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.last = 0.0

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
